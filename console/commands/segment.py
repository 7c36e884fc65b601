"""``carotid segment IMAGE_OR_DIR --out DIR``: CCA lumen masks and detections for images on disk.

For every image (PNG, JPEG, BMP or TIFF; grey or colour; any size) writes ``DIR/<name>.png``, the lumen mask
(0/255, the input's size; a PNG input keeps its file name), and one row of ``DIR/detections.csv``:
``name,x0,y0,x1,y1,score`` with the detector's box in the input's pixels (pixel edges), or empty fields where
no CCA is found. Where the detector finds no CCA the mask is empty too (the two outputs never disagree on
whether there is an artery; ``--no-gate`` writes the segmenter's mask regardless).
"""

from __future__ import annotations

import argparse
import csv
import errno
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from console.progress import Progress

HELP = "segment the CCA lumen and detect the CCA in images (masks + detections.csv)"

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DICOM_SUFFIXES = (".dcm", ".dicom", ".dic")


class _DicomFrame:
    """Frame ``index`` of a DICOM file, standing in for an image path: ``stem`` names its mask
    (``loop_0001.png``), ``name`` its row of detections.csv (``loop.dcm#1``)."""

    def __init__(self, path: Path, index: int, count: int) -> None:
        self.path, self.index = path, index
        self.stem = path.stem if count == 1 else f"{path.stem}_{index + 1:04d}"
        self.name = path.name if count == 1 else f"{path.name}#{index + 1}"


def _dicom_frames(path: Path) -> list[_DicomFrame]:
    from pipeline.dicom import read_dicom

    n = len(read_dicom(path).frames)
    return [_DicomFrame(path, k, n) for k in range(n)]


_dicom_cache: dict[Path, np.ndarray] = {}


def _read_dicom_frame(ref: _DicomFrame) -> np.ndarray:
    from pipeline.dicom import read_dicom

    if ref.path not in _dicom_cache:
        _dicom_cache.clear()  # one file's frames at a time
        _dicom_cache[ref.path] = read_dicom(ref.path).frames
    return _dicom_cache[ref.path][ref.index]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="an image file, or a folder of images")
    parser.add_argument("--out", type=Path, required=True, help="output folder for masks and detections.csv")
    parser.add_argument("--detector", type=Path, default=None, help="detector weights (default: shipped)")
    parser.add_argument("--segmenter", type=Path, default=None, help="segmenter weights (default: shipped)")
    parser.add_argument("--batch", type=int, default=4, help="images per forward pass (default 4)")
    parser.add_argument("--overwrite", action="store_true", help="write into a folder that holds files already")
    parser.add_argument("--no-gate", action="store_true",
                        help="write the segmenter's mask even where the detector finds no CCA")


def _inputs(path: Path) -> list[Any]:
    from pipeline.dicom import is_dicom

    if path.is_file():
        if is_dicom(path):
            return _dicom_frames(path)
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise ValueError(f"{path} is not an image this command reads ({', '.join(IMAGE_SUFFIXES)} or DICOM)")
        return [path]
    if path.is_dir():
        found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES + DICOM_SUFFIXES)
        files: list[Any] = []
        for p in found:
            files.extend(_dicom_frames(p) if p.suffix.lower() in DICOM_SUFFIXES else [p])
        if not files:
            raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)} or DICOM) in {path}")
        return files
    raise FileNotFoundError(f"{path} does not exist: give an image file or a folder of images")


def _read(path: Path | _DicomFrame) -> np.ndarray:
    if isinstance(path, _DicomFrame):
        return _read_dicom_frame(path)  # grey, or RGB as below
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"cannot read {path}: not an image, or damaged")
    if img.dtype != np.uint8:
        raise ValueError(f"{path} has {img.dtype} pixels; this command reads 8-bit images (convert it first)")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def run(args: argparse.Namespace) -> int:
    from pipeline.detect import Detector
    from pipeline.segment import Segmenter

    if args.batch < 1:
        raise ValueError(f"--batch must be >= 1, got {args.batch}")
    files = _inputs(args.input)
    names = [f.stem + ".png" for f in files]
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise ValueError(f"several inputs would write the same mask {sorted(dupes)[0]}: rename one of them")
    from pipeline.atomic import holds_outputs, staged_outputs

    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if holds_outputs(out) and not args.overwrite:
        raise ValueError(f"{out} is not empty: choose another --out or pass --overwrite")
    det = Detector.load(args.detector)
    seg = Segmenter.load(args.segmenter)
    progress = Progress(len(files), "segmenting")
    found = 0
    # Masks and detections.csv appear together when every image is done (pipeline.atomic): an image that
    # cannot be read leaves neither some masks nor a short detections.csv behind.
    with staged_outputs(out, last=("detections.csv",)) as stage, \
            open(stage / "detections.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["name", "x0", "y0", "x1", "y1", "score"])
        for i in range(0, len(files), args.batch):
            chunk = files[i:i + args.batch]
            images = [_read(f) for f in chunk]
            dets = det.detect_batch(images)
            # The detector's box says where the CCA is: the segmenter's zoomed pass runs there alone
            # (Segmenter.predict_in_boxes). With --no-gate, an image without a detection gets both passes and
            # the largest dark region.
            masks = seg.predict_in_boxes(images, [None if d is None else d.box() for d in dets])
            if args.no_gate:
                missed = [k for k, d in enumerate(dets) if d is None]
                for k, m in zip(missed, seg.predict_batch([images[k] for k in missed]), strict=True):
                    masks[k] = m
            for f, name, mask, d in zip(chunk, names[i:i + args.batch], masks, dets, strict=True):
                if not cv2.imwrite(str(stage / name), mask.astype(np.uint8) * np.uint8(255)):
                    raise OSError(errno.EIO, "cannot write the mask", str(out / name))
                if d is None:
                    writer.writerow([f.name, "", "", "", "", ""])
                else:
                    found += 1
                    writer.writerow([f.name, f"{d.x0:.1f}", f"{d.y0:.1f}", f"{d.x1:.1f}", f"{d.y1:.1f}",
                                     f"{d.score:.3f}"])
            progress.update(min(i + args.batch, len(files)))
    print(f"segmented {len(files)} image(s) into {out}: CCA found in {found}, masks and detections.csv written")
    return 0
