"""``carotid imt``: intima-media thickness of the far wall on B-mode images of the common carotid artery.

``--view longitudinal`` (the clinical standard view): the far wall's lumen-intima and media-adventitia
interfaces are traced (burned-in text and calipers are ignored) and IMT is reported as the mean and the
maximum over the measured segment; ``--out DIR`` writes the two contours as point lists (``NAME-LI.txt``,
``NAME-MA.txt``: one ``x y`` pair per line, pixels, the format of public IMT benchmarks) and an overlay PNG.
``--view transverse``: the CCA is segmented (the shipped segmenter, or ``--mask``) and the far-wall
intima-media measured as in ``carotid analyze``.

IMAGE may be a PNG/JPG/TIFF/BMP (then ``--pixel-mm`` is required) or a 2-D MetaImage/NRRD (``.mha``,
``.nrrd``...; its spacing is used unless ``--pixel-mm`` is given), e.g. a longitudinal view resliced by
``carotid analyze``.

Example::

    carotid imt scan_long.png --pixel-mm 0.06 --view longitudinal --out imt/
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

HELP = "measure IMT on longitudinal (or transverse) B-mode images; contours as x y point lists"

log = logging.getLogger(__name__)

VOLUME_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", type=Path, metavar="IMAGE", help="B-mode image(s)")
    parser.add_argument("--pixel-mm", type=float, help="pixel spacing, mm (square pixels)")
    parser.add_argument("--view", choices=("longitudinal", "transverse"), default="longitudinal")
    parser.add_argument("--segment-mm", type=float, default=10.0,
                        help="longitudinal: measure the clearest SEGMENT mm of far wall, as clinicians do (default "
                             "10; 0: all of the wall found)")
    parser.add_argument("--mask", type=Path, help="transverse: CCA lumen mask PNG (default: the shipped segmenter); "
                        "the lumen-intima interface is found on the image near its boundary")
    parser.add_argument("--out", type=Path, help="write contours (NAME-LI.txt, NAME-MA.txt) and NAME_imt.png here")
    parser.add_argument("--json", action="store_true", help="print results (with contours) as JSON")


def read_image(path: Path, pixel_mm: float | None) -> tuple[np.ndarray, float, float]:
    """An image and its (row, column) pixel spacing in mm; raises ValueError naming the problem."""
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    from pipeline.dicom import is_dicom, read_dicom

    if is_dicom(path):
        dcm = read_dicom(path)
        if len(dcm.frames) != 1:
            raise ValueError(f"{path} is a cine loop of {len(dcm.frames)} frames; carotid imt measures one image "
                             "(carotid analyze reads cine loops)")
        frame = dcm.frames[0]
        img = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR) if frame.ndim == 3 else frame
        if pixel_mm is not None:
            if not pixel_mm > 0:
                raise ValueError(f"--pixel-mm must be > 0, got {pixel_mm}")
            return img, pixel_mm, pixel_mm
        if dcm.mm_per_row is None or dcm.mm_per_col is None:
            raise ValueError(f"{path} gives no pixel spacing (PixelSpacing or SequenceOfUltrasoundRegions): pass "
                             "--pixel-mm")
        return img, dcm.mm_per_row, dcm.mm_per_col
    if path.suffix.lower() in VOLUME_SUFFIXES:
        from pipeline.volumes import read_volume

        vol = read_volume(path)
        data = vol.data
        if vol.ndim == 3:
            if data.shape[0] != 1:
                raise ValueError(f"{path} is a 3-D volume ({vol.size}); give a 2-D image (one slice)")
            data = data[0]
        if vol.components > 1:
            data = data[..., :3]
        img = np.clip(data, 0, 255).astype(np.uint8) if data.dtype != np.uint8 else data
        mm_col, mm_row = float(vol.spacing_mm[0]), float(vol.spacing_mm[1])
        if pixel_mm is not None:
            mm_row = mm_col = pixel_mm
        return img, mm_row, mm_col
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path} is not a readable image")
    if img.dtype == np.uint16:
        img = (img / 257.0).astype(np.uint8)
    if pixel_mm is None:
        raise ValueError(f"{path}: --pixel-mm is required for {path.suffix} images (they carry no spacing)")
    if not pixel_mm > 0:
        raise ValueError(f"--pixel-mm must be > 0, got {pixel_mm}")
    return img, pixel_mm, pixel_mm


def overlay(image: np.ndarray, res: Any) -> np.ndarray:
    """BGR image with the LI (red) and MA (green) contours and the coarse far wall (blue dots)."""
    import cv2

    img = image if image.ndim == 3 else cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    img = img[:, :, :3].copy()
    far = res.far_wall_rows
    for c in range(0, len(far), 6):
        if np.isfinite(far[c]):
            cv2.circle(img, (c, int(far[c]) - 6), 1, (255, 120, 0), -1)
    for pts, colour in ((res.li_points, (0, 0, 255)), (res.ma_points, (0, 255, 0))):
        if len(pts) < 2:
            continue
        cuts = np.flatnonzero(np.diff(pts[:, 0]) > 1.5) + 1  # columns left out: draw the pieces apart
        for piece in np.split(pts, cuts):
            if len(piece) > 1:
                p = np.round(piece * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(img, [p], False, colour, 1, cv2.LINE_AA, shift=4)
    if len(res.columns) > 1:  # the measured segment's ends, and the figure
        for c, r in ((res.columns[0], res.li_rows[0]), (res.columns[-1], res.li_rows[-1])):
            cv2.line(img, (int(c), int(r) - 14), (int(c), int(r) - 4), (0, 220, 255), 1)
        c_mid = int(res.columns[len(res.columns) // 2])
        r_top = int(np.min(res.li_rows)) - 20
        cv2.putText(img, f"IMT {res.imt_mean_mm:.2f} mm  q {res.quality:.2f}",
                    (max(2, min(c_mid - 70, img.shape[1] - 150)), max(12, r_top)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 220, 255), 1, cv2.LINE_AA)
    return img


def _transverse(img: np.ndarray, mm_row: float, mm_col: float, mask_path: Path | None) -> dict[str, Any]:
    import cv2

    from pipeline.intima import IntimaConfig, segment_intima_media

    gray = img if img.ndim == 2 else cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    if mask_path is not None:
        m = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if m is None or m.shape != gray.shape:
            raise ValueError(f"{mask_path}: not a mask of the image's size {gray.shape}")
        mask = m > 127
    else:
        from pipeline.segment import Segmenter

        mask = Segmenter.load().predict_batch([gray])[0]
    # Neither the segmenter's mask nor a drawn one follows the lumen-intima interface to the pixel: the interface
    # is found on the image near the mask's boundary, as carotid analyze does for such masks (docs/analysis.md).
    res = segment_intima_media(gray, mask, mm_per_row=mm_row, mm_per_col=mm_col,
                               config=IntimaConfig(li_from_image=True))
    li, ma = [], []
    if res.detected:
        for c in np.flatnonzero(res.im_mask.any(axis=0)):
            rr = np.flatnonzero(res.im_mask[:, c])
            li.append((float(c), float(rr[0])))
            ma.append((float(c), float(rr[-1] + 1)))
    return {"detected": bool(res.detected), "imt_mean_mm": float(res.imt_mm),
            "imt_max_mm": float("nan"), "reason": res.reason, "li": np.array(li).reshape(-1, 2),
            "ma": np.array(ma).reshape(-1, 2), "overlay_mask": res.im_mask}


def _finite(v: Any) -> Any:
    """JSON has no NaN: not-a-number values become null."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def run(args: argparse.Namespace) -> int:
    import cv2

    from pipeline.atomic import staged_outputs
    from pipeline.imt_longitudinal import LongitudinalConfig, measure_longitudinal_imt, write_points

    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    if args.segment_mm < 0:
        raise ValueError(f"--segment-mm must be >= 0 mm (0: all of the wall), got {args.segment_mm}")
    cfg = LongitudinalConfig(segment_mm=args.segment_mm or None)
    results = []
    failures = 0
    for path in args.images:
        img, mm_row, mm_col = read_image(path, args.pixel_mm)
        entry: dict[str, Any] = {"image": str(path), "view": args.view, "mm_per_row": mm_row, "mm_per_col": mm_col}
        if args.view == "longitudinal":
            res = measure_longitudinal_imt(img, mm_row, mm_col, config=cfg)
            li, ma = res.li_points, res.ma_points
            entry.update(detected=res.detected, imt_mean_mm=res.imt_mean_mm, imt_max_mm=res.imt_max_mm,
                         reason=res.reason, columns=len(res.columns),
                         segment_mm=float((res.columns[-1] - res.columns[0] + 1) * mm_col) if res.detected else 0.0,
                         segment_from_mm=res.segment_start_mm, segment_to_mm=res.segment_end_mm,
                         quality=res.quality,
                         annotation_pixels=int(res.annotation_mask.sum()))
            pic = overlay(img, res) if res.detected else None
        else:
            tr = _transverse(img, mm_row, mm_col, args.mask)
            li, ma = tr["li"], tr["ma"]
            entry.update(detected=tr["detected"], imt_mean_mm=tr["imt_mean_mm"], imt_max_mm=tr["imt_max_mm"],
                         reason=tr["reason"])
            pic = None
            if tr["detected"]:
                base = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
                pic = base[:, :, :3].copy()
                pic[tr["overlay_mask"]] = (0.5 * pic[tr["overlay_mask"]] + [0, 128, 0]).astype(np.uint8)
        if not entry["detected"]:
            failures += 1
        if args.out and entry["detected"]:  # an image's contours and picture appear together (pipeline.atomic)
            with staged_outputs(args.out) as stage:
                write_points(stage / f"{path.stem}-LI.txt", li)
                write_points(stage / f"{path.stem}-MA.txt", ma)
                if pic is not None and not cv2.imwrite(str(stage / f"{path.stem}_imt.png"), pic):
                    raise OSError(errno.EIO, "cannot write the picture", str(args.out / f"{path.stem}_imt.png"))
        if args.json:
            entry["li"] = np.round(li, 3).tolist()
            entry["ma"] = np.round(ma, 3).tolist()
        results.append(entry)
        if not args.json:
            if entry["detected"]:
                extra = (f", max {entry['imt_max_mm']:.3f} mm over {entry['segment_mm']:.1f} mm of far wall "
                         f"({entry['segment_from_mm']:.1f}-{entry['segment_to_mm']:.1f} mm from the left edge), "
                         f"quality {entry['quality']:.2f}" if args.view == "longitudinal" else "")
                print(f"{path}: IMT {entry['imt_mean_mm']:.3f} mm (mean){extra}")
            else:
                print(f"{path}: no IMT: {entry['reason']}")
    if args.json:
        print(json.dumps(_finite(results if len(results) > 1 else results[0]), indent=2))
    return 0 if failures < len(results) else 1
