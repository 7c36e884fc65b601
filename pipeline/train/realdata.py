"""The real transverse CCA images with expert lumen masks (``../shared/data/momot``), split by recording.

Momot, A. (2022) "Common Carotid Artery Ultrasound Images", Mendeley Data, doi:10.17632/d4xt63mgjm.1, CC BY 4.0.

The recording id is the part of the file name before ``_slice``. Neighbouring frames of one sweep are nearly
identical, so frames are never split, only recordings. The validation recordings were chosen as one whole
acquisition session (18:14 and 18:15 on 2022-01-12, very likely one volunteer), so no subject seen in training
is in validation: the closest proxy here for "recordings not in momot".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.train.frames import FrameBank, make_bank

log = logging.getLogger(__name__)

CREDIT = ('Momot, A. (2022) "Common Carotid Artery Ultrasound Images", Mendeley Data, '
          "doi:10.17632/d4xt63mgjm.1, CC BY 4.0")
VAL_RECORDINGS = ("202201121814260031VAS", "202201121815070032VAS")


def recording_id(name: str) -> str:
    """The recording a momot file belongs to: the part of its name before ``_slice``."""
    stem = Path(name).stem
    if "_slice" not in stem:
        raise ValueError(f"{name!r} is not a momot file name (expected <recording>_slice_<n>.png)")
    return stem.split("_slice")[0]


@dataclass
class RealFrames:
    """Full-size real frames: images, masks (bool), file names and recording ids."""

    images: list[np.ndarray]
    masks: list[np.ndarray]
    names: list[str]
    recordings: list[str]

    def __len__(self) -> int:
        return len(self.images)

    def boxes(self) -> list[tuple[int, int, int, int]]:
        """Bounding box of each mask, pixel edges (x0, y0, x1, y1)."""
        out = []
        for m in self.masks:
            rr, cc = np.nonzero(m)
            out.append((int(cc.min()), int(rr.min()), int(cc.max()) + 1, int(rr.max()) + 1))
        return out


def load_momot(momot_dir: Path, *, split: str = "all") -> RealFrames:
    """Load momot images and masks; ``split`` is "train", "val" or "all" (by recording, ``VAL_RECORDINGS``)."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    img_dir, mask_dir = Path(momot_dir) / "images", Path(momot_dir) / "masks"
    if not img_dir.is_dir() or not mask_dir.is_dir():
        raise FileNotFoundError(f"{momot_dir} must hold images/ and masks/ (the momot data set)")
    out = RealFrames([], [], [], [])
    for path in sorted(img_dir.glob("*.png")):
        rec = recording_id(path.name)
        if (split == "val") != (rec in VAL_RECORDINGS) and split != "all":
            continue
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        mask = cv2.imread(str(mask_dir / path.name), cv2.IMREAD_GRAYSCALE)
        if img is None or mask is None:
            raise OSError(f"cannot read {path.name} or its mask in {mask_dir}")
        m = mask > 127
        if not m.any():
            log.warning("empty mask for %s: skipped", path.name)
            continue
        out.images.append(img)
        out.masks.append(m)
        out.names.append(path.name)
        out.recordings.append(rec)
    return out


def real_bank(frames: RealFrames, *, full_res: bool = False) -> FrameBank:
    """Real frames at the storage size, or at their own size (``full_res``: for the detector's zoomed views);
    the whole lumen is in view, so its full area is the mask's."""
    areas = [float(m.sum()) for m in frames.masks]
    groups = [f"real:{r}" for r in frames.recordings]
    if not full_res or not frames.images:
        return make_bank(frames.images, frames.masks, areas, groups, "real")
    shapes = {im.shape for im in frames.images}
    if len(shapes) != 1:
        raise ValueError(f"full-resolution real frames must share one size, got {sorted(shapes)}")
    return FrameBank(np.stack(frames.images), np.stack([np.packbits(m.ravel()) for m in frames.masks]),
                     np.asarray(areas, np.float32), np.asarray(groups), np.asarray(["real"] * len(frames)))
