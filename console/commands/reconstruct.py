"""``carotid reconstruct``: a voxel volume from a tracked freehand sweep, as PLUS's VolumeReconstructor makes it.

INPUT is a PLUS sequence file (``.igs.mha``, ``.mha``, ``.mhd``), a sweep folder or a ``.rrd`` recording.
``--plus-config`` (a PLUS device-set XML) gives the calibration transforms (``CoordinateDefinitions``) and the
reconstruction settings (``VolumeReconstruction``: spacing, interpolation, compounding, clip rectangle, fan,
hole filling); options given on the command line override the XML's. The volume is written as MetaImage
(``.mha``/``.mhd``) or NRRD (``.nrrd``/``.nhdr``) in the reference frame, ready for 3D Slicer.

Examples::

    carotid reconstruct ../shared/data/plus/SpinePhantomFreehand.igs.mha \\
        --plus-config ../shared/data/plus/PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MEAN.xml \\
        --out spine_nn_mean.mha
    carotid reconstruct recordings/demo_x_subject3 --spacing-mm 0.2 --interpolation LINEAR --out neck.nrrd
"""

from __future__ import annotations

import argparse
import errno
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from console.progress import Progress

if TYPE_CHECKING:
    import numpy as np

    from pipeline.freehand import ReconstructionConfig
    from pipeline.plus import PlusConfig
    from pipeline.sweep import Sweep

HELP = "reconstruct a voxel volume from a tracked sweep (PLUS sequence, sweep folder or .rrd), as PLUS does"

log = logging.getLogger(__name__)

PLUS_SUFFIXES = (".mha", ".mhd")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="PLUS sequence (.igs.mha/.mha/.mhd), sweep folder or .rrd")
    parser.add_argument("--plus-config", type=Path, help="PLUS device-set XML (CoordinateDefinitions, "
                                                         "VolumeReconstruction)")
    parser.add_argument("--out", type=Path, required=True, help="output volume (.mha, .mhd, .nrrd, .nhdr)")
    parser.add_argument("--accumulation-out", type=Path,
                        help="also write PLUS's accumulation buffer (uint16; 0 = no pixel reached the voxel)")
    parser.add_argument("--image-to-reference", metavar="NAME",
                        help="transform to reconstruct in, e.g. ImageToReference (default: from the XML, "
                             "else ImageToReference)")
    g = parser.add_argument_group("reconstruction settings (override the XML)")
    g.add_argument("--spacing-mm", type=float, nargs="+", metavar="MM", help="output voxel size (1 or 3 values)")
    g.add_argument("--interpolation", choices=("NEAREST_NEIGHBOR", "LINEAR"))
    g.add_argument("--compounding", choices=("MEAN", "MAXIMUM", "LATEST"))
    g.add_argument("--optimization", choices=("FULL", "PARTIAL", "NONE"))
    g.add_argument("--fill-holes", choices=("ON", "OFF"), help="hole filling (ON needs the XML's HoleFilling, "
                                                               "else STICK 9/1 is used)")
    g.add_argument("--clip", type=int, nargs=4, metavar=("X", "Y", "W", "H"), help="clip rectangle, pixels")
    g.add_argument("--extent-rule", choices=("nearest", "truncate", "ceil"),
                   help="how the grid's last voxel is rounded from the frames' bounding box (default nearest: "
                        "PLUS's VolumeReconstructionOnly reference volumes; truncate: older PLUS, ceil: the "
                        "current PlusLib source; see docs/interop.md)")
    parser.add_argument("--compress", action="store_true", help="compress the output (NRRD is always gzip)")
    parser.add_argument("--preview", type=Path, help="write a PNG of the three central slices")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")


def _load_sweep(path: Path, config: PlusConfig | None, image_to_reference: str | None) -> Sweep:
    from pipeline.plus import read_plus_sweep

    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.is_dir():
        from pipeline.sweep import read_sweep

        return read_sweep(path, with_truth=False)
    if path.suffix.lower() == ".rrd":
        from pipeline.recording import read_sweep_rrd

        return read_sweep_rrd(path, with_truth=False)
    if path.suffix.lower() in PLUS_SUFFIXES:
        img = ref = None
        if image_to_reference:
            from pipeline.plus import split_transform_name

            parts = split_transform_name(image_to_reference)
            if parts is None:
                raise ValueError(f"--image-to-reference {image_to_reference!r} is not a <From>To<To> name")
            img, ref = parts
        return read_plus_sweep(path, config, image_frame=img, reference_frame=ref)
    raise ValueError(f"{path}: not a PLUS sequence (.mha/.mhd), a sweep folder or a .rrd recording")


def _settings(args: argparse.Namespace, xml_config: ReconstructionConfig | None) -> ReconstructionConfig:
    from pipeline.freehand import HoleFillingElement, ReconstructionConfig

    cfg = xml_config if xml_config is not None else ReconstructionConfig(
        output_spacing_mm=(0.5, 0.5, 0.5), interpolation="LINEAR", compounding="MEAN")
    changes: dict[str, Any] = {}
    if args.spacing_mm:
        sp = args.spacing_mm
        if len(sp) not in (1, 3):
            raise ValueError("--spacing-mm takes 1 or 3 values")
        changes["output_spacing_mm"] = tuple(float(s) for s in (sp * 3 if len(sp) == 1 else sp))
    for name in ("interpolation", "compounding", "optimization", "extent_rule"):
        if getattr(args, name):
            changes[name] = getattr(args, name)
    if args.fill_holes:
        changes["fill_holes"] = args.fill_holes == "ON"
        if args.fill_holes == "ON" and not cfg.hole_filling:
            changes["hole_filling"] = (HoleFillingElement(type="STICK", stick_length_limit=9,
                                                          number_of_sticks_to_use=1),)
    if args.clip:
        changes["clip_rectangle_origin"] = (args.clip[0], args.clip[1])
        changes["clip_rectangle_size"] = (args.clip[2], args.clip[3])
    return replace(cfg, **changes) if changes else cfg


def _preview(path: Path, data: np.ndarray, spacing: np.ndarray) -> None:
    import cv2
    import numpy as np

    z, y, x = (s // 2 for s in data.shape)
    sx, sy, sz = spacing
    views = [(data[z], sx, sy), (data[:, y, :], sx, sz), (data[:, :, x], sy, sz)]
    tiles = []
    h = 0
    for img, du, dv in views:
        scale = max(1.0, 300.0 / max(img.shape))
        unit = min(du, dv)
        size = (max(1, round(img.shape[1] * scale * du / unit)), max(1, round(img.shape[0] * scale * dv / unit)))
        tiles.append(cv2.resize(img, size, interpolation=cv2.INTER_NEAREST))
        h = max(h, tiles[-1].shape[0])
    row = np.concatenate([np.pad(t, ((0, h - t.shape[0]), (0, 8))) for t in tiles], axis=1)
    if not cv2.imwrite(str(path), row):
        raise OSError(errno.EIO, "cannot write the preview", str(path))


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.atomic import staged_outputs
    from pipeline.freehand import reconstruct_sweep
    from pipeline.plus import read_plus_config
    from pipeline.volumes import VOLUME_SUFFIXES, Volume, write_volume

    for p in (args.out, args.accumulation_out):
        if p is not None and p.suffix.lower() not in VOLUME_SUFFIXES:
            raise ValueError(f"{p}: the output must end in {', '.join(VOLUME_SUFFIXES)}")
    for p in (args.out, args.accumulation_out, args.preview):  # before any work
        if p is not None and p.exists() and not args.overwrite:
            raise FileExistsError(f"{p} exists; choose another name or pass --overwrite")
    t0 = time.perf_counter()
    plus_cfg = read_plus_config(args.plus_config) if args.plus_config else None
    if plus_cfg is not None and plus_cfg.reconstruction is None:
        log.warning("%s has no VolumeReconstruction element: using the command-line/default settings",
                    args.plus_config)
    cfg = _settings(args, plus_cfg.reconstruction if plus_cfg else None)
    sweep = _load_sweep(args.input, plus_cfg, args.image_to_reference)
    t_read = time.perf_counter() - t0
    meta = sweep.meta
    if "plus_transforms" in meta:
        print(f"{args.input}: {meta['plus_frame_count']} frames {sweep.shape[1]}x{sweep.shape[0]} px; transforms in "
              f"the file: {', '.join(meta['plus_transforms']) or 'none'}; in the config: "
              f"{', '.join(meta['plus_config_transforms']) or 'none'}")
        print(f"  {meta['plus_image_frame']}To{meta['plus_reference_frame']} = "
              f"{' @ '.join(reversed(meta['plus_chain']))}")
        sk = meta["plus_skipped"]
        if sk["invalid_transform"] or sk["invalid_image"]:
            print(f"  left out: {sk['invalid_transform']} frame(s) with an INVALID or missing transform, "
                  f"{sk['invalid_image']} with an invalid image")
    else:
        print(f"{args.input}: {len(sweep)} frames {sweep.shape[1]}x{sweep.shape[0]} px "
              f"({sweep.mm_per_col:.3f} x {sweep.mm_per_row:.3f} mm/px)")
    print(f"  settings: spacing {' '.join(f'{s:g}' for s in cfg.output_spacing_mm)} mm, {cfg.interpolation}, "
          f"{cfg.compounding}, optimization {cfg.optimization}, extent {cfg.extent_rule}, "
          f"fill holes {'ON' if cfg.fill_holes else 'OFF'}"
          + (f" ({', '.join(e.type for e in cfg.hole_filling)})" if cfg.fill_holes else ""))
    progress = Progress(len(sweep), "pasting frames")
    result = reconstruct_sweep(sweep, cfg, progress=lambda done, _total: progress.update(done))
    vol = result.volume
    vol.meta["Source"] = str(args.input)
    # Each output written atomically (pipeline.atomic: staged, then renamed; a detached header after its data),
    # the volume itself last: a failure leaves no truncated volume that looks complete.
    if args.accumulation_out:
        acc = Volume(data=result.accumulation, spacing_mm=vol.spacing_mm, origin_mm=vol.origin_mm,
                     direction=vol.direction, meta={"AnatomicalOrientation": "RAI"})
        with staged_outputs(args.accumulation_out.parent, last=(args.accumulation_out.name,)) as stage:
            write_volume(stage / args.accumulation_out.name, acc, compress=args.compress)
    if args.preview:
        with staged_outputs(args.preview.parent) as stage:
            _preview(stage / args.preview.name, vol.data, vol.spacing_mm)
    with staged_outputs(args.out.parent, last=(args.out.name,)) as stage:
        write_volume(stage / args.out.name, vol, compress=args.compress)
    total = time.perf_counter() - t0
    dims = result.dimensions
    filled = int(np.count_nonzero(result.accumulation))
    print(f"  volume {dims[0]} x {dims[1]} x {dims[2]} voxels, origin "
          f"{' '.join(f'{o:.4f}' for o in vol.origin_mm)} mm, spacing {' '.join(f'{s:g}' for s in vol.spacing_mm)} mm;"
          f" {result.frames_inserted} frames pasted, {filled} voxels hit ({100 * filled / vol.data.size:.1f} %)"
          + (f", {result.holes_filled} holes filled" if cfg.fill_holes else ""))
    print(f"wrote {args.out} in {total:.2f} s (read {t_read:.2f} s, paste {result.seconds['paste']:.2f} s, "
          f"hole filling {result.seconds['fill_holes']:.2f} s)")
    return 0
