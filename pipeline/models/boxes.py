"""Decoding the detector's grid into one box per image (there is at most one CCA in a transverse image)."""

from __future__ import annotations

import torch

MAX_LOG_DIST = 6.0
"""Clamp on predicted log distances (units of the stride) so that an untrained net cannot overflow exp."""


def cell_centres(gh: int, gw: int, stride: int, device: torch.device | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (x, y) in network pixels of a (gh, gw) grid, flattened row-major, each (gh * gw,)."""
    ys = (torch.arange(gh, device=device, dtype=torch.float32) + 0.5) * stride
    xs = (torch.arange(gw, device=device, dtype=torch.float32) + 0.5) * stride
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return xx.reshape(-1), yy.reshape(-1)


def decode_grid(out: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Network output (N, 5, gh, gw) -> objectness logits (N, G) and boxes (N, G, 4) x0 y0 x1 y1 in net px."""
    n, _, gh, gw = out.shape
    cx, cy = cell_centres(gh, gw, stride, out.device)
    flat = out.reshape(n, 5, gh * gw)
    d = torch.exp(flat[:, 1:5].clamp(-MAX_LOG_DIST, MAX_LOG_DIST)) * stride
    boxes = torch.stack([cx - d[:, 0], cy - d[:, 1], cx + d[:, 2], cy + d[:, 3]], dim=-1)
    return flat[:, 0], boxes


def pairwise_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes a (..., 4) and b (..., 4), broadcast; boxes as x0 y0 x1 y1."""
    iw = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    ih = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    return inter / (area_a + area_b - inter).clamp(min=1e-6)


def best_boxes(logits: torch.Tensor, boxes: torch.Tensor, *, top_k: int = 6, min_iou: float = 0.6
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """One box per image: the top cell's box fused (score-weighted mean) with the next ``top_k - 1`` cells'
    boxes that overlap it by ``min_iou`` (a one-object weighted box fusion; steadier than the argmax alone).

    Returns scores (N,) in 0..1 and boxes (N, 4) in network pixels.
    """
    scores = torch.sigmoid(logits)
    k = min(top_k, scores.shape[1])
    s, idx = scores.topk(k, dim=1)  # (N, k)
    cand = torch.gather(boxes, 1, idx[..., None].expand(-1, -1, 4))  # (N, k, 4)
    keep = pairwise_iou(cand, cand[:, :1]) >= min_iou
    w = s * keep
    fused = (cand * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp(min=1e-9)
    return s[:, 0], fused
