"""Training loops for the detector and the segmenter: seeded, checkpointed (resumable), with curves.

Each batch is drawn from ``np.random.default_rng([seed, iteration])``, so a run resumed from a checkpoint
draws exactly the batches the uninterrupted run would have. Weights are an exponential moving average of the
trained ones (steadier than the last step); the shipped file holds the average.

Data: simulated subjects (``pipeline.train.simdata``) and, where ``momot_dir`` is given, the real training
recordings (``pipeline.train.realdata``), mixed in each batch at ``real_fraction``. Validation: the held-out
simulated subjects (seeds 200-219) and the held-out real recordings, at the network size.
"""

from __future__ import annotations

import copy
import datetime as _dt
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pipeline.models.nets import DetectorNet, UNet
from pipeline.models.weights import save_weights
from pipeline.train.augment import NO_AUGMENT, AugmentConfig, Sample, augment
from pipeline.train.frames import FrameBank
from pipeline.train.losses import detector_loss, mask_loss

log = logging.getLogger(__name__)

TRAINING_VERSION = "1"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run. Defaults are those of the shipped weights (see docs/models.md)."""

    task: str  # "detector" or "segmenter"
    iterations: int = 2000
    batch: int = 24
    lr: float = 3e-3
    weight_decay: float = 5e-4
    warmup: int = 100
    size: int = 192
    """Network input size (square)."""
    width: int = 16
    """Detector width, or UNet base channels."""
    crop: int = 0
    """Segmenter only: train on random (crop x crop) windows of the size x size samples (0: whole samples)."""
    real_fraction: float = 0.5
    sim_subjects: int = 200
    sim_frames_per_subject: int = 20
    val_sim_subjects: int = 20
    seed: int = 0
    threads: int = 1
    eval_every: int = 250
    checkpoint_every: int = 100
    ema_decay: float = 0.998
    real_full_res: bool = False
    """Keep real frames at their own size (the zoomed views of the second pass need the detail)."""
    sim_store: tuple[int, int] = (384, 368)
    """(rows, cols) simulated frames are stored at. About their own size (500 x 475 by default) keeps zoomed
    simulated views as sharp as at inference, so that sharpness is no cue that tells them from real ones."""
    augment: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`AugmentConfig` fields."""
    sim_imt_mm: tuple[float, float] | None = None
    """Every simulated training and validation subject's wall drawn uniformly in (LO, HI) mm
    (``pipeline.train.simdata.wall_mm``; None: the subjects' own, 0.4-1.3 mm, as the shipped weights)."""

    def __post_init__(self) -> None:
        if self.task not in ("detector", "segmenter"):
            raise ValueError(f"task must be 'detector' or 'segmenter', got {self.task!r}")
        if self.iterations < 1 or self.batch < 1:
            raise ValueError("iterations and batch must be >= 1")
        stride = 32 if self.task == "detector" else 8
        if self.size % stride or self.size < 64:
            raise ValueError(f"size must be a multiple of {stride} and >= 64, got {self.size}")
        if self.crop and (self.crop % 8 or self.crop > self.size or self.task != "segmenter"):
            raise ValueError("crop is for the segmenter only, a multiple of 8 and at most size")
        if not 0.0 <= self.real_fraction <= 1.0:
            raise ValueError(f"real_fraction must be within 0..1, got {self.real_fraction}")
        if not 1 <= self.threads <= 64:
            raise ValueError(f"threads must be 1..64, got {self.threads}")
        if self.sim_imt_mm is not None and not (len(self.sim_imt_mm) == 2
                                                and 0.1 <= self.sim_imt_mm[0] < self.sim_imt_mm[1] <= 2.0):
            raise ValueError(f"sim_imt_mm must be (LO, HI) with 0.1 <= LO < HI <= 2 mm, got {self.sim_imt_mm}")
        try:  # before any data is loaded: a bad augmentation setting fails at once, not minutes in
            AugmentConfig(**self.augment)
        except TypeError as exc:
            raise ValueError(f"unknown augmentation setting in {sorted(self.augment)}: {exc}") from None


@dataclass
class TrainData:
    train_sim: FrameBank
    train_real: FrameBank
    val: dict[str, FrameBank]
    summary: dict[str, Any]


def load_data(cfg: TrainConfig, momot_dir: Path | None, progress: Callable[[str, int, int], None] | None = None
              ) -> TrainData:
    """Simulated training and validation subjects (rendered and cached on first use) and the real split."""
    from pipeline.train.frames import empty_bank
    from pipeline.train.realdata import CREDIT, VAL_RECORDINGS, load_momot, real_bank
    from pipeline.train.simdata import TRAIN_SEEDS, VAL_SEEDS, sim_bank, simulator_fingerprint

    def prog(label: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda d, t: progress(label, d, t))

    seeds = list(TRAIN_SEEDS)[: cfg.sim_subjects]
    vseeds = list(VAL_SEEDS)[: cfg.val_sim_subjects]
    shape = (int(cfg.sim_store[0]), int(cfg.sim_store[1]))
    walls = None if cfg.sim_imt_mm is None else (float(cfg.sim_imt_mm[0]), float(cfg.sim_imt_mm[1]))
    sim = sim_bank(seeds, cfg.sim_frames_per_subject, progress=prog("simulated training subjects"), shape=shape,
                   imt_mm=walls)
    val = {"sim": sim_bank(vseeds, cfg.sim_frames_per_subject, progress=prog("simulated validation subjects"),
                           shape=shape, imt_mm=walls)}
    summary: dict[str, Any] = {
        "simulated": {"train_seeds": [seeds[0], seeds[-1]] if seeds else [], "val_seeds": [vseeds[0], vseeds[-1]],
                      "frames_per_subject": cfg.sim_frames_per_subject, "frames": len(sim),
                      "simulator_fingerprint": simulator_fingerprint(), "walls_mm": list(walls) if walls else None},
    }
    real = empty_bank()
    if momot_dir is not None and cfg.real_fraction > 0:
        tr = load_momot(momot_dir, split="train")
        va = load_momot(momot_dir, split="val")
        real = real_bank(tr, full_res=cfg.real_full_res)
        val["real"] = real_bank(va, full_res=cfg.real_full_res)
        summary["real"] = {"dataset": CREDIT, "train_recordings": sorted(set(tr.recordings)),
                           "val_recordings": list(VAL_RECORDINGS), "train_frames": len(tr), "val_frames": len(va)}
    else:
        summary["real"] = None
    return TrainData(sim, real, val, summary)


def _real_weights(bank: FrameBank) -> np.ndarray:
    """Sampling weights 1/sqrt(frames of the recording): short recordings are not drowned by long ones."""
    _, inv, counts = np.unique(bank.group, return_inverse=True, return_counts=True)
    w = 1.0 / np.sqrt(counts[inv].astype(np.float64))
    return w / w.sum()


def draw_batch(data: TrainData, cfg: TrainConfig, it: int) -> list[Sample]:
    rng = np.random.default_rng([cfg.seed, it, 0xBA7C])
    aug_sim = AugmentConfig(**cfg.augment)
    aug_real = AugmentConfig(**{"negative_crop_p": 0.08, **cfg.augment})
    n_real = round(cfg.batch * cfg.real_fraction) if len(data.train_real) else 0
    picks: list[tuple[FrameBank, int, AugmentConfig]] = []
    if n_real:
        idx = rng.choice(len(data.train_real), size=n_real, p=_real_weights(data.train_real))
        picks += [(data.train_real, int(i), aug_real) for i in idx]
    if cfg.batch - n_real:
        if not len(data.train_sim):
            raise ValueError("no simulated training frames (sim_subjects is 0) and no real data")
        idx = rng.integers(0, len(data.train_sim), size=cfg.batch - n_real)
        picks += [(data.train_sim, int(i), aug_sim) for i in idx]
    out = []
    for bank, i, aug in picks:
        s = augment(bank.images[i], bank.mask(i), float(bank.full_area[i]), cfg.size, rng, aug)
        if cfg.crop:
            r0, c0 = (int(v) for v in rng.integers(0, cfg.size - cfg.crop + 1, size=2))
            win = (slice(r0, r0 + cfg.crop), slice(c0, c0 + cfg.crop))
            s = Sample(s.image[win], s.mask[win], None, s.visible)
        out.append(s)
    return out


def build_net(cfg: TrainConfig) -> nn.Module:
    return DetectorNet(width=cfg.width) if cfg.task == "detector" else UNet(base=cfg.width)


def _lr_at(cfg: TrainConfig, it: int) -> float:
    if it < cfg.warmup:
        return cfg.lr * (it + 1) / cfg.warmup
    p = (it - cfg.warmup) / max(cfg.iterations - cfg.warmup, 1)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(p, 1.0))))


def _ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    with torch.no_grad():
        for e, m in zip(ema.state_dict().values(), model.state_dict().values(), strict=True):
            if e.dtype.is_floating_point:
                e.mul_(decay).add_(m.detach(), alpha=1.0 - decay)
            else:
                e.copy_(m)


def _val_samples(bank: FrameBank, size: int) -> list[Sample]:
    rng = np.random.default_rng(0)
    return [augment(bank.images[i], bank.mask(i), float(bank.full_area[i]), size, rng, NO_AUGMENT)
            for i in range(len(bank))]


def _bank_boxes(bank: FrameBank) -> list[tuple[float, float, float, float] | None]:
    """True boxes of a bank's frames in its pixels (None where under a fifth of the lumen is in view)."""
    from pipeline.train.frames import VISIBLE_FRACTION

    out: list[tuple[float, float, float, float] | None] = []
    for i in range(len(bank)):
        m = bank.mask(i)
        if m.sum() == 0 or m.sum() < VISIBLE_FRACTION * bank.full_area[i]:
            out.append(None)
            continue
        rr, cc = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        out.append((float(cc[0]), float(rr[0]), float(cc[-1] + 1), float(rr[-1] + 1)))
    return out


def validate(net: nn.Module, cfg: TrainConfig, val: dict[str, Any]) -> dict[str, float]:
    """Quick validation: AP50 and mAP50:95 of the detector wrapper (both passes) on the validation frames at
    their stored size, or mean Dice and IoU of the UNet at the network size."""
    from pipeline.detect import Detector
    from pipeline.metrics_detect import average_precision, dice, iou, map50_95

    net.eval()
    out: dict[str, float] = {}
    with torch.inference_mode():
        for name, samples in val.items():
            if cfg.task == "detector":
                bank, truths = samples
                det = Detector(net, size=cfg.size, refine=float(cfg.augment.get("focus_p", 0.0)) > 0.0)  # type: ignore[arg-type]
                preds: list = []
                for k in range(0, len(bank), 32):
                    preds += [(d.score, d.box()) for d in det.raw(list(bank.images[k:k + 32]))]
                out[f"{name}_ap50"] = average_precision(preds, truths, 0.5)
                out[f"{name}_map50_95"] = map50_95(preds, truths)
            elif float(cfg.augment.get("focus_p", 0.0)) > 0.0:  # both passes, through the wrapper
                from pipeline.segment import Segmenter

                bank, truths = samples
                seg = Segmenter(net, size=cfg.size, refine=True)  # type: ignore[arg-type]
                keep = [i for i, t in enumerate(truths) if t is not None][:: 2 if name == "sim" else 1]
                preds = seg.predict_batch([bank.images[i] for i in keep])
                pairs = [(p, bank.mask(i)) for p, i in zip(preds, keep, strict=True)]
                out[f"{name}_dice"] = float(np.mean([dice(a, b) for a, b in pairs])) if pairs else float("nan")
                out[f"{name}_iou"] = float(np.mean([iou(a, b) for a, b in pairs])) if pairs else float("nan")
            else:
                x = torch.from_numpy(np.stack([s.image for s in samples]))[:, None]
                masks = []
                for k in range(0, len(x), 16):
                    masks += list((net(x[k:k + 16])[:, 0] > 0).numpy())
                vis = [(m, s.mask) for m, s in zip(masks, samples, strict=True) if s.visible]
                out[f"{name}_dice"] = float(np.mean([dice(a, b) for a, b in vis])) if vis else float("nan")
                out[f"{name}_iou"] = float(np.mean([iou(a, b) for a, b in vis])) if vis else float("nan")
    net.train()
    return out


def train(cfg: TrainConfig, out_dir: Path, *, momot_dir: Path | None, weights_path: Path | None = None,
          progress: Callable[[str, int, int], None] | None = None, resume: bool = True) -> dict[str, Any]:
    """Train one model; returns a summary (weights path, info, history). Resumes from ``out_dir`` when it holds
    a checkpoint of the same configuration.

    Writes ``out_dir/checkpoint.pt`` (every ``checkpoint_every`` iterations), ``out_dir/curves.png`` and the
    weights file (default ``out_dir/<task>.pt``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights_path = Path(weights_path) if weights_path is not None else out_dir / f"{cfg.task}.pt"
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    data = load_data(cfg, momot_dir, progress)
    if not len(data.train_sim) and not len(data.train_real):
        raise ValueError("no training data")
    whole = cfg.task == "detector" or float(cfg.augment.get("focus_p", 0.0)) > 0.0  # validate via the wrapper
    val: dict[str, Any] = {k: ((b, _bank_boxes(b)) if whole else _val_samples(b, cfg.size))
                           for k, b in data.val.items() if len(b)}

    # channels-last: oneDNN trains these convolutions 1.3-1.4 times faster on the CPU than in NCHW (measured).
    net = build_net(cfg).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    ema = copy.deepcopy(net).eval()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: dict[str, list[tuple[int, float]]] = {}
    start, cpu_before = 0, 0.0
    ckpt_path = out_dir / "checkpoint.pt"
    cfg_dict = asdict(cfg)
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if ck["config"] != cfg_dict:
            raise ValueError(f"{ckpt_path} is from a different configuration; use another --out folder or "
                             "delete the checkpoint to start over")
        net.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        opt.load_state_dict(ck["optimizer"])
        history = {k: [(int(a), float(b)) for a, b in v] for k, v in ck["history"].items()}
        start, cpu_before = int(ck["iteration"]), float(ck["cpu_s"])
        log.info("resumed %s training at iteration %d", cfg.task, start)

    def checkpoint(it: int, cpu_s: float) -> None:
        tmp = ckpt_path.with_name("checkpoint.pt.part")
        torch.save({"config": cfg_dict, "iteration": it, "cpu_s": cpu_s, "model": net.state_dict(),
                    "ema": ema.state_dict(), "optimizer": opt.state_dict(),
                    "history": {k: [list(p) for p in v] for k, v in history.items()}}, tmp)
        tmp.replace(ckpt_path)

    cpu0, wall0 = time.process_time(), time.perf_counter()
    net.train()
    running: dict[str, float] = {}
    for it in range(start, cfg.iterations):
        for g in opt.param_groups:
            g["lr"] = _lr_at(cfg, it)
        batch = draw_batch(data, cfg, it)
        x = torch.from_numpy(np.stack([s.image for s in batch]))[:, None].contiguous(memory_format=torch.channels_last)
        if cfg.task == "detector":
            loss, parts = detector_loss(net(x), [s.box for s in batch], DetectorNet.stride)
        else:
            y = torch.from_numpy(np.stack([s.mask for s in batch]).astype(np.float32))[:, None]
            loss, parts = mask_loss(net(x), y)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"the {cfg.task} loss became {float(loss)} at iteration {it}; lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        _ema_update(ema, net, min(cfg.ema_decay, (1.0 + it) / (10.0 + it)))
        for k, v in parts.items():
            running[k] = 0.95 * running.get(k, v) + 0.05 * v
        done = it + 1
        if done % 25 == 0 or done == cfg.iterations:
            for k, v in running.items():
                history.setdefault(f"train_{k}", []).append((done, v))
        if done % cfg.eval_every == 0 or done == cfg.iterations:
            for k, v in validate(ema, cfg, val).items():
                history.setdefault(k, []).append((done, v))
            log.info("%s it %d: %s", cfg.task, done, {k: round(v[-1][1], 4) for k, v in history.items()})
            save_curves_safe(out_dir / "curves.png", history, cfg.task)
        cpu_s = cpu_before + time.process_time() - cpu0
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations:
            checkpoint(done, cpu_s)
        if progress is not None:
            progress(f"training {cfg.task} (loss {running.get('loss', float('nan')):.3f})", done, cfg.iterations)
    cpu_s = cpu_before + time.process_time() - cpu0
    final = validate(ema, cfg, val) if start < cfg.iterations or not history else \
        {k: v[-1][1] for k, v in history.items() if not k.startswith("train_")}
    refine = float(cfg.augment.get("focus_p", 0.0)) > 0.0  # trained on zoomed views: run the second pass
    arch = ({"width": cfg.width, "size": cfg.size, "refine": refine} if cfg.task == "detector"
            else {"base": cfg.width, "size": cfg.size, "refine": refine})
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    info: dict[str, Any] = {
        "task": cfg.task, "training_version": TRAINING_VERSION, "trained_utc": stamp, "config": cfg_dict,
        "data": data.summary, "validation_at_network_size": final, "cpu_s": round(cpu_s, 1),
        "wall_s": round(time.perf_counter() - wall0, 1), "iterations": cfg.iterations,
    }
    if cfg.task == "detector":
        info["threshold"] = 0.5
    if data.summary.get("real"):
        info["credit"] = data.summary["real"]["dataset"]
    state = {k: v.detach().contiguous() for k, v in ema.state_dict().items()}  # plain NCHW tensors in the file
    info = save_weights(weights_path, kind=cfg.task, arch=arch, state=state, info=info)
    info["version"] = f"{cfg.task}-t{TRAINING_VERSION}-seed{cfg.seed}-{info['checksum'][:12]}"
    info = save_weights(weights_path, kind=cfg.task, arch=arch, state=state, info=info)
    save_curves_safe(out_dir / "curves.png", history, cfg.task)
    return {"weights": str(weights_path), "info": info, "history": history, "curves": str(out_dir / "curves.png")}


def save_curves_safe(path: Path, history: dict[str, list[tuple[int, float]]], title: str) -> None:
    from pipeline.train.curves import save_curves

    try:
        save_curves(path, history, title)
    except OSError as exc:  # curves are a convenience: never lose a training run over them
        log.warning("could not write training curves: %s", exc)
