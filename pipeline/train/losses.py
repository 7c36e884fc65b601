"""Training losses: the detector's grid (objectness + box, FCOS/YOLO-style assignment) and the UNet's mask."""

from __future__ import annotations

import torch
from torch.nn import functional as F  # noqa: N812 (torch's own conventional alias)

from pipeline.models.boxes import cell_centres, decode_grid, pairwise_iou


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of boxes (..., 4), x0 y0 x1 y1."""
    iou = pairwise_iou(a, b)
    cw = torch.maximum(a[..., 2], b[..., 2]) - torch.minimum(a[..., 0], b[..., 0])
    ch = torch.maximum(a[..., 3], b[..., 3]) - torch.minimum(a[..., 1], b[..., 1])
    c = (cw * ch).clamp(min=1e-6)
    iw = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    ih = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = iw * ih
    union = ((a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1]) + (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
             - inter).clamp(min=1e-6)
    return iou - (c - union) / c


def positive_cells(box: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, stride: int) -> torch.Tensor:
    """Cells responsible for a box: centres inside the box and within its central region (a fifth of the box
    either side of its centre, at least 0.75 strides), and always the cell nearest the centre."""
    x0, y0, x1, y1 = box.tolist()
    gx, gy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    rx, ry = max(0.2 * (x1 - x0), 0.75 * stride), max(0.2 * (y1 - y0), 0.75 * stride)
    pos = ((cx - gx).abs() <= rx) & ((cy - gy).abs() <= ry) & (cx > x0) & (cx < x1) & (cy > y0) & (cy < y1)
    pos[torch.argmin((cx - gx) ** 2 + (cy - gy) ** 2)] = True
    return pos


def detector_loss(out: torch.Tensor, boxes: list[tuple[float, float, float, float] | None], stride: int
                  ) -> tuple[torch.Tensor, dict[str, float]]:
    """Objectness BCE over all cells (target: the positive cells' current IoU, so that the score ranks box
    quality, as in YOLOv5) plus GIoU and log-distance L1 on the positive cells."""
    n, _, gh, gw = out.shape
    logits, pred = decode_grid(out, stride)
    cx, cy = cell_centres(gh, gw, stride)
    target = torch.zeros_like(logits)
    box_terms = []
    n_pos = 0
    for i, b in enumerate(boxes):
        if b is None:
            continue
        tb = torch.tensor(b, dtype=torch.float32)
        pos = positive_cells(tb, cx, cy, stride)
        pb = pred[i, pos]
        g = giou(pb, tb[None].expand_as(pb))
        dist = torch.stack([cx[pos] - tb[0], cy[pos] - tb[1], tb[2] - cx[pos], tb[3] - cy[pos]], -1)
        log_t = torch.log((dist / stride).clamp(min=0.05))
        log_p = out[i, 1:5].reshape(4, -1)[:, pos].T
        box_terms.append((1.0 - g).sum() + 0.5 * F.smooth_l1_loss(log_p, log_t, reduction="sum", beta=0.1))
        with torch.no_grad():
            target[i, pos] = pairwise_iou(pb, tb[None].expand_as(pb)).clamp(min=0.3)
        n_pos += int(pos.sum())
    norm = max(n_pos, n)
    obj = F.binary_cross_entropy_with_logits(logits, target, reduction="sum") / norm
    box = torch.stack(box_terms).sum() / max(n_pos, 1) if box_terms else logits.sum() * 0.0
    total = obj + 2.0 * box
    return total, {"loss": total.item(), "obj": obj.item(), "box": box.item()}


def mask_loss(logits: torch.Tensor, masks: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """BCE plus soft Dice over the whole batch (a per-image Dice would punish every faint pixel of a frame
    without a CCA as hard as a missed artery, and shrink the masks)."""
    bce = F.binary_cross_entropy_with_logits(logits, masks)
    p = torch.sigmoid(logits)
    d = 1.0 - (2.0 * (p * masks).sum() + 1.0) / (p.sum() + masks.sum() + 1.0)
    total = bce + d
    return total, {"loss": total.item(), "bce": bce.item(), "dice_loss": d.item()}
