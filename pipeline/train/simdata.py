"""Training and test frames from the simulated neck (``device.sim``), rendered once and cached.

This is the one place in ``pipeline`` that uses the simulator, and only for training and evaluation: the import
of ``device.sim`` is inside the functions, so ``pipeline`` at run time never needs ``device``.

Each subject seed gets its own scanner settings (gain, dynamic range, TGC, speckle reduction, depth and
width: domain randomisation) unless ``default_scanner`` is set (the product's default 500 x 475 frame, used for
the held-out test subjects), and each frame a random probe pose: scan position y in [-30, 30] mm, a lateral
offset that puts the CCA anywhere in the image and sometimes out of it, indentation 2-8 mm, tilts about all
three axes, a random time (heartbeat, breathing, swallowing), and now and then a probe lifted off the skin.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from device.frames import rotation_from_tilt_deg
from pipeline.train.frames import STORE_SHAPE, FrameBank, make_bank

log = logging.getLogger(__name__)

CACHE_VERSION = 1
TRAIN_SEEDS = range(0, 200)
VAL_SEEDS = range(200, 220)
TEST_SEEDS = range(2000, 2020)


def cache_dir() -> Path:
    """``$CAROTID_TRAIN_CACHE`` or ``<tmp>/carotid_train_cache``: outside the repository, never committed."""
    env = os.environ.get("CAROTID_TRAIN_CACHE")
    return Path(env) if env else Path(tempfile.gettempdir()) / "carotid_train_cache"


@dataclass(frozen=True)
class SimFrameSpec:
    """How one simulated frame is taken (all drawn from the subject seed and frame index)."""

    y_mm: float
    lateral_offset_mm: float
    indentation_mm: float
    tilt_deg: tuple[float, float, float]
    t_s: float


def draw_specs(subject: int, n: int) -> list[SimFrameSpec]:
    """Random probe poses for ``n`` frames of one subject (deterministic in the seed)."""
    rng = np.random.default_rng([CACHE_VERSION, int(subject), 0x5CA7])
    specs = []
    for _ in range(n):
        kind = rng.uniform()
        # Mostly the CCA in view, anywhere; else at or beyond the image edge: partly visible or absent.
        lateral = rng.uniform(-13.0, 13.0) if kind < 0.7 else float(rng.choice([-1.0, 1.0]) * rng.uniform(13.0, 32.0))
        indentation = rng.uniform(2.0, 8.0)
        if rng.uniform() < 0.06:  # probe lifted off the skin: no echoes (or only under a tilted edge)
            indentation = rng.uniform(-3.0, 0.5)
        tilt = (float(rng.uniform(-8, 8)), float(rng.uniform(-6, 6)), float(rng.uniform(-12, 12)))
        specs.append(SimFrameSpec(y_mm=float(rng.uniform(-30, 30)), lateral_offset_mm=float(lateral),
                                  indentation_mm=float(indentation), tilt_deg=tilt, t_s=float(rng.uniform(0, 120))))
    return specs


def scanner_settings(subject: int) -> dict[str, Any]:
    """Randomised scanner settings for one training subject (``ImageConfig`` keyword arguments)."""
    rng = np.random.default_rng([CACHE_VERSION, int(subject), 0x1CF6])
    return {
        "gain_db": float(rng.uniform(-26.0, -14.0)),
        "dynamic_range_db": float(rng.uniform(42.0, 60.0)),
        "tgc_fraction": float(rng.uniform(0.3, 0.8)),
        "speckle_reduction": float(rng.uniform(0.15, 0.7)),
        "depth_mm": float(rng.uniform(32.0, 46.0)),
        "width_mm": float(rng.uniform(32.0, 44.0)),
        "lateral_fwhm_mm": float(rng.uniform(0.6, 1.0)),
        "noise_db": float(rng.uniform(-50.0, -40.0)),
    }


def wall_mm(subject: int, imt_mm: tuple[float, float]) -> float:
    """A subject's far-wall IMT drawn uniformly in ``imt_mm`` (LO, HI), from its own stream: the subjects' own
    draw is 0.4-1.3 mm, so a training that should see thinner walls draws them here."""
    lo, hi = (float(v) for v in imt_mm)
    return float(np.random.default_rng([int(subject), 0x1417]).uniform(lo, hi))


def _neck(subject: int, default_scanner: bool, threads: int, imt_mm: tuple[float, float] | None = None) -> Any:
    import dataclasses

    from device.sim.bmode import ImageConfig  # lazily: pipeline never needs device at run time
    from device.sim.neck import NeckConfig, SimNeck

    image = ImageConfig() if default_scanner else ImageConfig(**scanner_settings(subject))
    neck = SimNeck(subject, NeckConfig(image=image, noise_seed=subject, render_threads=threads))
    if imt_mm is not None:
        neck.subject = dataclasses.replace(neck.subject, imt_mm=wall_mm(subject, imt_mm))
    return neck


def pose_for(neck: Any, spec: SimFrameSpec) -> np.ndarray:
    """``base_from_probe`` for a frame spec, with the probe centred over the CCA plus the lateral offset."""
    cx, _ = neck.subject.cca_centre(spec.y_mm)
    pose = neck.home_pose(0.0)
    rot = pose[:3, :3] @ rotation_from_tilt_deg(spec.tilt_deg)
    pose[:3, :3] = rot
    pose[:3, 3] += neck.base_from_patient[:3, :3] @ np.array([float(cx) + spec.lateral_offset_mm, spec.y_mm,
                                                               spec.indentation_mm])
    return pose


@dataclass
class SimFrames:
    """Full-size simulated frames with their truth (for evaluation at the frames' own size)."""

    images: list[np.ndarray]  # uint8 (rows, cols) each
    masks: list[np.ndarray]  # bool (rows, cols): lumen
    full_area_px: list[float]  # the whole lumen cross-section, px
    visible: list[bool]  # truth.visible: a box is expected
    boxes: list[tuple[int, int, int, int]]  # truth.box (pixel edges), -1 when none
    group: list[str]


def render_subject(subject: int, n: int, *, default_scanner: bool = False, threads: int = 2,
                   imt_mm: tuple[float, float] | None = None) -> SimFrames:
    """Render ``n`` frames of one subject at the scanner's own size, with truth (``imt_mm``: :func:`wall_mm`)."""
    neck = _neck(subject, default_scanner, threads, imt_mm)
    out = SimFrames([], [], [], [], [], [])
    for spec in draw_specs(subject, n):
        frame = neck.render(pose_for(neck, spec), spec.t_s)
        t = frame.truth
        out.images.append(frame.image)
        out.masks.append(t.lumen_mask)
        out.full_area_px.append(float(np.pi * (t.lumen_diameter_mm / 2.0) ** 2 / (neck.mm_per_row * neck.mm_per_col)))
        out.visible.append(bool(t.visible))
        x0, y0, x1, y1 = (int(v) for v in t.box)
        out.boxes.append((x0, y0, x1, y1))
        out.group.append(f"sim:{subject}")
    return out


@lru_cache(maxsize=1)
def simulator_fingerprint() -> str:
    """A short hash of the simulator's source (``device/sim/*.py``): cached frames of another simulator
    version are never reused, and the weights' info records which simulator made their training frames."""
    import device.sim  # lazily, as everywhere in this module

    h = hashlib.sha256()
    for path in sorted(Path(device.sim.__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:10]


def _subject_path(subject: int, n: int, default_scanner: bool, imt_mm: tuple[float, float] | None = None) -> Path:
    tag = "default" if default_scanner else "random"
    if imt_mm is not None:
        tag += f"_imt{float(imt_mm[0]):g}-{float(imt_mm[1]):g}"
    return (cache_dir() / f"sim_v{CACHE_VERSION}_{simulator_fingerprint()}_{tag}_{n}"
            / f"subject_{subject:05d}.npz")


def cached_subject(subject: int, n: int, *, default_scanner: bool = False, threads: int = 2,
                   imt_mm: tuple[float, float] | None = None) -> SimFrames:
    """:func:`render_subject`, cached as compressed .npz (full size) in :func:`cache_dir`."""
    path = _subject_path(subject, n, default_scanner, imt_mm)
    if path.exists():
        with np.load(path) as z:
            k = len(z["visible"])
            return SimFrames(list(z["images"]), list(z["masks"]), list(z["full_area_px"]), list(z["visible"]),
                             [tuple(b) for b in z["boxes"]], [f"sim:{subject}"] * k)
    frames = render_subject(subject, n, default_scanner=default_scanner, threads=threads, imt_mm=imt_mm)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A name of this process's own: two trainings started together render the same subjects, and a shared
    # temporary name let one rename the other's file away (FileNotFoundError in the second).
    tmp = path.with_name(f"{path.name}.{os.getpid()}.part.npz")
    np.savez_compressed(tmp, images=np.stack(frames.images), masks=np.stack(frames.masks),
                        full_area_px=np.asarray(frames.full_area_px), visible=np.asarray(frames.visible),
                        boxes=np.asarray(frames.boxes))
    tmp.replace(path)
    log.debug("rendered subject %d -> %s", subject, path)
    return frames


def sim_frames(seeds: Iterable[int], frames_per_subject: int, *, default_scanner: bool = False,
               threads: int = 2, progress: Callable[[int, int], None] | None = None) -> SimFrames:
    """Full-size frames of many subjects (cached)."""
    seeds = list(seeds)
    out = SimFrames([], [], [], [], [], [])
    for k, s in enumerate(seeds):
        f = cached_subject(s, frames_per_subject, default_scanner=default_scanner, threads=threads)
        for name in ("images", "masks", "full_area_px", "visible", "boxes", "group"):
            getattr(out, name).extend(getattr(f, name))
        if progress is not None:
            progress(k + 1, len(seeds))
    return out


def sim_bank(seeds: Iterable[int], frames_per_subject: int, *, default_scanner: bool = False, threads: int = 2,
             progress: Callable[[int, int], None] | None = None, shape: tuple[int, int] | None = None,
             imt_mm: tuple[float, float] | None = None) -> FrameBank:
    """Frames of many subjects at the storage size (rendered once per subject and cached; ``imt_mm``: each
    subject's wall drawn there, :func:`wall_mm`)."""
    seeds = list(seeds)
    banks = []
    for k, s in enumerate(seeds):
        f = cached_subject(s, frames_per_subject, default_scanner=default_scanner, threads=threads, imt_mm=imt_mm)
        banks.append(make_bank(f.images, f.masks, f.full_area_px, f.group, "sim", shape or STORE_SHAPE))
        if progress is not None:
            progress(k + 1, len(seeds))
    return FrameBank.concat(banks)
