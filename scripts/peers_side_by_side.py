"""Our CCA detector and segmenter against off-the-shelf peers, side by side in one run (issue 12, item 5).

On one real momot frame (``../shared/data/momot``, 749 x 709), with torch on 2 threads, interleaved rounds
(every contender runs its calls in each round, in turn; the figure is the median round), it prints frames/s of

* our detector wrapper (``pipeline.detect.Detector``, both passes, as ``carotid segment`` calls it and as the
  console's tracker calls it on the frames where it runs the full detector) against YOLOv8n's ``predict`` at
  ``imgsz=320`` (``YOLO("yolov8n.yaml")``: untrained weights, which cost the same time);
* our segmenter wrapper (``pipeline.segment.Segmenter``) as ``carotid segment`` calls it: its zoomed pass alone
  in the detector's box (``predict_in_boxes``), and that with the detector's call before it; both passes
  without a box (``predict_batch``), its first pass alone and its second pass alone; against a MONAI UNet
  (spatial_dims=2, channels 16-256, strides 2, 1 channel in and out; with ``num_res_units=2`` and with MONAI's
  default 0) at 256 x 256 doing the same end-to-end work: the frame resized to 256, the network, the logits
  resized back to the frame's size and thresholded into a full-size mask;

and the ratios ours / peer. ``--batch-path`` adds the analysis's batch path (``pipeline.analyze.segment_cca``
on 300 real frames, or on a sweep's with ``--batch-sweep``) against the MONAI UNet in batches of 8 with the same
resizing; ``--profile`` prints where our segmenter's time goes (cProfile and the torch profiler).

The peers are never dependencies of the project (ultralytics is AGPL): they live in a virtual environment of
their own outside the repo, which also gets the project's runtime packages so that ``pipeline`` imports there.
Set it up once (ultralytics needs torchvision, whose registry wheels cannot load their operators against the
local CPU build of torch; ``--install-torchvision-standin`` writes a stand-in that provides only ``__version__``
and a pure-torch ``ops.nms``, see ``../shared/TOOLING.md``):

    python3.11 -m venv /tmp/peers-venv
    /tmp/peers-venv/bin/pip install torch==2.13.0            # exact pin: the local CPU build
    /tmp/peers-venv/bin/pip install monai
    /tmp/peers-venv/bin/pip install --no-deps ultralytics    # not its opencv-python nor torchvision
    /tmp/peers-venv/bin/pip install scipy opencv-contrib-python-headless matplotlib pillow polars psutil \\
        pyyaml requests ultralytics-thop
    /tmp/peers-venv/bin/python scripts/peers_side_by_side.py --install-torchvision-standin

Then, from the repo root:

    PYTHONPATH=. /tmp/peers-venv/bin/python scripts/peers_side_by_side.py [--batch-path] [--profile]

(a sweep for ``--batch-sweep``, as ``carotid bench analyze`` times: ``.venv/bin/carotid simulate --subject 0
--frames 300 --out /tmp/peers-sweep300``).

The machine's speed changes from day to day: only the ratios of one run compare.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import os
import statistics
import sys
import sysconfig
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
MOMOT = REPO.parent / "shared" / "data" / "momot"
DEFAULT_FRAME = "202201121815070032VAS_slice_1820.png"
STANDIN_VERSION = "0.28.0"
"""The torchvision release that pairs with torch 2.13 (ultralytics warns on any other)."""
STANDIN_MARK = "stand-in written by scripts/peers_side_by_side.py"


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression as ``torchvision.ops.nms`` does it, in plain torch: the indices (int64) of
    the kept boxes (x0, y0, x1, y1), by decreasing score; a box overlapping a kept one with IoU above
    ``iou_threshold`` is dropped."""
    if boxes.numel() == 0:
        return torch.empty((0,), dtype=torch.int64, device=boxes.device)
    b = boxes.float()
    order = torch.argsort(scores.float(), descending=True, stable=True)
    b = b[order]
    area = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.maximum(b[:, None, :2], b[None, :, :2])
    rb = torch.minimum(b[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=2)
    iou = inter / (area[:, None] + area[None, :] - inter).clamp(min=1e-12)
    over = (iou > iou_threshold).cpu()
    n = len(b)
    keep = torch.ones(n, dtype=torch.bool)
    for i in range(n):
        if keep[i]:
            keep[i + 1:] &= ~over[i, i + 1:]
    return order[keep.to(order.device)]


def install_torchvision_standin(site: Path, version: str = STANDIN_VERSION) -> Path:
    """Write a ``torchvision`` stand-in (``__version__`` and ``ops.nms``) and its dist-info into ``site`` (a
    site-packages folder); refuses to replace a real torchvision. Returns the package folder."""
    pkg = site / "torchvision"
    init = pkg / "__init__.py"
    if pkg.exists() and not (init.exists() and STANDIN_MARK in init.read_text()):
        raise FileExistsError(f"{pkg} holds a real torchvision: use a virtual environment without it")
    for old in site.glob("torchvision-*.dist-info"):
        meta = old / "METADATA"
        if not (meta.exists() and STANDIN_MARK in meta.read_text()):
            raise FileExistsError(f"{old} belongs to a real torchvision: use a virtual environment without it")
        for f in old.iterdir():
            f.unlink()
        old.rmdir()
    (pkg / "ops").mkdir(parents=True, exist_ok=True)
    init.write_text(f'"""torchvision {STANDIN_MARK}: only __version__ and ops.nms."""\n\n'
                    f'__version__ = "{version}"\n\nfrom . import ops  # noqa: E402,F401\n')
    (pkg / "ops" / "__init__.py").write_text(
        f'"""torchvision.ops {STANDIN_MARK}: nms in plain torch."""\n\nimport torch\n\n\n'
        + textwrap.dedent(inspect.getsource(nms)))
    dist = site / f"torchvision-{version}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: torchvision\nVersion: {version}\n"
                                   f"Summary: {STANDIN_MARK}\n")
    (dist / "INSTALLER").write_text("peers_side_by_side\n")
    (dist / "RECORD").write_text("")
    return pkg


def interleaved(contenders: dict[str, tuple[Callable[[], object], int]], rounds: int,
                clock: Callable[[], float] = time.perf_counter) -> dict[str, list[float]]:
    """Seconds per call of each contender in each round: every round runs each contender's ``calls`` calls in
    turn (so a change of the machine's speed during the run touches all of them alike)."""
    out: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(rounds):
        for name, (fn, calls) in contenders.items():
            t0 = clock()
            for _ in range(calls):
                fn()
            out[name].append((clock() - t0) / calls)
    return out


def rate(seconds_per_call: list[float], frames_per_call: int = 1) -> float:
    """Frames per second of the median round."""
    return frames_per_call / statistics.median(seconds_per_call)


def ratio_line(ours: str, peer: str, rates: dict[str, float], per: dict[str, list[float]] | None = None) -> str:
    """``ours / peer: a / b = r x`` of the median rounds; with ``per``, also the ratio of each one's fastest round
    (the least disturbed by other jobs on a shared machine)."""
    line = f"  {ours} / {peer}: {rates[ours]:.1f} / {rates[peer]:.1f} = {rates[ours] / rates[peer]:.2f}x"
    if per is not None:
        line += f" (fastest rounds: {min(per[peer]) / min(per[ours]):.2f}x)"
    return line


def _table(per: dict[str, list[float]], frames: dict[str, int] | None = None) -> dict[str, float]:
    rates = {}
    for name, secs in per.items():
        n = (frames or {}).get(name, 1)
        rates[name] = rate(secs, n)
        lo, hi = n / max(secs), n / min(secs)
        print(f"  {name:<44} {rates[name]:7.1f} frames/s  (rounds {lo:.1f}-{hi:.1f}; "
              f"median {1e3 * statistics.median(secs):.1f} ms a call)")
    return rates


def _read_frames(names: list[str]):
    import cv2

    out = []
    for n in names:
        im = cv2.imread(str(MOMOT / "images" / n), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise FileNotFoundError(MOMOT / "images" / n)
        out.append(im if im.ndim == 2 else cv2.cvtColor(im[..., :3], cv2.COLOR_BGR2GRAY))
    return out


SEG_IN_BOX = "our segmenter (zoomed pass in the detector's box)"
DET_SEG = "our detector + segmenter in its box"
SEG_BOTH = "our segmenter (both passes, no box)"


def _monai_unet(res_units: int):
    from monai.networks.nets import UNet

    return UNet(spatial_dims=2, in_channels=1, out_channels=1, channels=(16, 32, 64, 128, 256),
                strides=(2, 2, 2, 2), num_res_units=res_units).eval()


def _gmac(net, size: int) -> float:
    """Multiply-accumulates (10^9) of one forward pass of a 1-channel network on a size x size input."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as fc:
        net(torch.zeros(1, 1, size, size).contiguous(memory_format=torch.channels_last))
    return fc.get_total_flops() / 2e9


def _unet_masks(net, frames, size: int = 256):
    """Full-size bool masks from a peer UNet: each frame resized to size x size, the network (one batch), the
    logits resized back to the frame's size and thresholded: the end-to-end work our wrapper does."""
    import cv2
    import numpy as np

    h, w = frames[0].shape
    x = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])
    with torch.inference_mode():
        lg = net(torch.from_numpy(x.astype(np.float32) * np.float32(1.0 / 255.0))[:, None])[:, 0].numpy()
    return [cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR) > 0.0 for g in lg]


def _profile_segmenter(seg, gray, box, calls: int) -> None:
    """Where a ``seg.predict_batch([frame], [box])`` call's time goes (both passes), from cProfile (ms a call)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    seg.predict_batch([gray], [box])
    prof.enable()
    for _ in range(calls):
        seg.predict_batch([gray], [box])
    prof.disable()
    st = pstats.Stats(prof).stats  # type: ignore[attr-defined]

    def find(func: str, file_part: str = "") -> list[tuple]:
        return [k for k in st if k[2] == func and file_part in k[0]]

    def cum(func: str, file_part: str = "", caller: str | None = None) -> float:
        t = 0.0
        for k in find(func, file_part):
            if caller is None:
                t += st[k][3]
            else:
                t += sum(v[3] for c, v in st[k][4].items() if c[2] == caller)
        return 1e3 * t / calls

    total = cum("predict_batch", "segment.py")
    print(f"\nour segmenter, cProfile of {calls} calls (ms a call; profiling adds a little to each):")
    print(f"  whole call (predict_batch)                 {total:6.1f}")
    for label, func, part, caller in (
            ("first pass (_whole)", "_whole", "segment.py", None),
            ("  network (_logits: stack, float, UNet)", "_logits", "segment.py", "_whole"),
            ("  largest_region (connected components)", "largest_region", "segment.py", "_whole"),
            ("second pass (_refine)", "_refine", "segment.py", None),
            ("  crop_square (window, resize to the net)", "crop_square", "preprocess.py", "_refine"),
            ("  network (_logits)", "_logits", "segment.py", "_refine"),
            ("  largest_region (connected components)", "largest_region", "segment.py", "_refine"),
            ("_box_of (first mask's box)", "_box_of", "segment.py", None),
            ("to_gray", "to_gray", "preprocess.py", None)):
        print(f"  {label:<44} {cum(func, part, caller):6.1f}")
    for label, func, callers in (
            ("cv2.resize to the net (frame; window)", "<resize>", ("resize_to",)),
            ("cv2.resize of the logits up (both passes)", "<resize>", ("_whole", "_refine")),
            ("the UNet's forward (both passes)", "_wrapped_call_impl", ("_logits",))):
        t = sum(1e3 * v[3] / calls for k in st if k[2] == func for c, v in st[k][4].items() if c[2] in callers)
        print(f"  {label:<49} {t:6.1f}")
    print("  top functions by own time:")
    items = sorted(st.items(), key=lambda kv: -kv[1][2])[:12]
    for (file, line, func), v in items:
        print(f"    {1e3 * v[2] / calls:6.2f} ms  {func}  ({Path(file).name}:{line})")
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as tp:
        for _ in range(calls):
            seg.predict_batch([gray], [box])
    print(f"  torch profiler, {calls} calls, operators by own CPU time:")
    print(tp.key_averages().table(sort_by="self_cpu_time_total", row_limit=10))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--install-torchvision-standin", action="store_true",
                   help="write the torchvision stand-in into this interpreter's site-packages and stop")
    p.add_argument("--frame", default=DEFAULT_FRAME, help=f"momot image name (default {DEFAULT_FRAME})")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    p.add_argument("--calls", type=int, default=20, help="calls per contender per round (default 20; the "
                   "detectors run twice as many)")
    p.add_argument("--batch-path", action="store_true", help="also the analysis's batch path on 300 frames")
    p.add_argument("--batch-sweep", type=Path, default=None,
                   help="the batch path on this sweep's first 300 frames (a folder from `carotid simulate`, an .rrd) "
                   "instead of 300 real momot frames")
    p.add_argument("--batch-rounds", type=int, default=3, help="rounds of the batch path (default 3)")
    p.add_argument("--profile", action="store_true", help="also cProfile our segmenter's passes")
    args = p.parse_args(argv)

    if args.install_torchvision_standin:
        site = Path(sysconfig.get_paths()["purelib"])
        if sys.prefix == sys.base_prefix:
            raise SystemExit("refusing to write into the system interpreter: run this with the peers' venv python")
        print(f"torchvision stand-in written to {install_torchvision_standin(site)}")
        return 0
    if not (MOMOT / "images").is_dir():
        raise SystemExit(f"{MOMOT} is missing: the figures are measured on a real momot frame")
    try:
        from monai import __version__ as monai_version
        from ultralytics import YOLO
        from ultralytics import __version__ as ul_version
    except ImportError as exc:
        raise SystemExit(f"the peers are not installed in this interpreter ({exc}): see the docstring") from exc
    import cv2
    import numpy as np

    from pipeline.detect import Detector
    from pipeline.segment import Segmenter, _box_of
    from pipeline.segment import __file__ as seg_file

    torch.set_num_threads(args.threads)
    (frame,) = _read_frames([args.frame])
    frame_bgr = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)  # YOLO's native input; made once, outside the timing
    det, seg = Detector.load(), Segmenter.load()
    d = det(frame)
    box = None if d is None else d.box()
    first = seg._whole([frame], [box])[0]
    if not first.any():
        raise SystemExit(f"our segmenter finds no CCA in {args.frame}: pick another --frame")
    mbox = _box_of(first)
    yolo = YOLO("yolov8n.yaml")
    unets = {f"MONAI UNet res{r} 256 px (+resize, threshold)": _monai_unet(r) for r in (2, 0)}
    h, w = frame.shape
    gmac = {"ours, first pass": _gmac(seg.net, seg.size), "ours, zoomed pass": _gmac(seg.net, seg.refine_size),
            **{f"MONAI res{r}": _gmac(u, 256)
                                                          for r, u in zip((2, 0), unets.values(), strict=True)}}
    print(f"one momot frame {args.frame} ({h} x {w}), torch {torch.__version__}, {torch.get_num_threads()} "
          f"thread(s) on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; monai {monai_version}, "
          f"ultralytics {ul_version}; pipeline from {Path(seg_file).parent}")
    print(f"  our detector {det.size} px, segmenter {seg.size} px (refine={seg.refine}), detection "
          f"{'none' if d is None else f'{d.score:.2f}'}; MONAI UNet params: "
          + ", ".join(f"res{r} {sum(q.numel() for q in u.parameters()) / 1e6:.2f} M"
                      for r, u in zip((2, 0), unets.values(), strict=True))
          + f"; ours {sum(q.numel() for q in seg.net.parameters()) / 1e6:.2f} M")
    print("  multiply-accumulates a network call (machine-independent): "
          + ", ".join(f"{k} {v:.2f} G" for k, v in gmac.items())
          + f"; ours both passes {gmac['ours, first pass'] + gmac['ours, zoomed pass']:.2f} G")
    n = args.calls
    contenders: dict[str, tuple[Callable[[], object], int]] = {
        "our detector (both passes)": (lambda: det(frame), 2 * n),
        "YOLOv8n predict imgsz=320": (lambda: yolo.predict(frame_bgr, imgsz=320, verbose=False), 2 * n),
        SEG_IN_BOX: (lambda: seg(frame, box=box), n),
        DET_SEG: (lambda: seg(frame, box=det(frame).box()), n),  # type: ignore[union-attr]
        SEG_BOTH: (lambda: seg.predict_batch([frame]), n),
        "our segmenter first pass only": (lambda: seg._whole([frame], [box]), n),
        "our segmenter second pass only": (lambda: seg._refine([frame], [mbox], [box]), n),
    }
    for name, net in unets.items():
        contenders[name] = (functools.partial(_unet_masks, net, [frame]), n)
    for fn, _ in contenders.values():  # warm up (YOLO builds its predictor on the first call)
        for _ in range(3):
            fn()
    t0 = time.perf_counter()
    per = interleaved(contenders, args.rounds)
    print(f"\n{args.rounds} interleaved rounds ({time.perf_counter() - t0:.0f} s), median round:")
    rates = _table(per)
    print("ratios (ours / peer):")
    print(ratio_line("our detector (both passes)", "YOLOv8n predict imgsz=320", rates, per))
    for name in unets:
        for ours in (SEG_IN_BOX, DET_SEG, SEG_BOTH):
            print(ratio_line(ours, name, rates, per))
    ms = {k: 1e3 * statistics.median(v) for k, v in per.items()}
    whole = ms[SEG_BOTH]
    p1, p2 = ms["our segmenter first pass only"], ms["our segmenter second pass only"]
    print(f"  our segmenter, both passes: {whole:.1f} ms a frame = first pass {p1:.1f} + second pass {p2:.1f} "
          f"(+ {whole - p1 - p2:.1f} ms else)")

    if args.batch_path:
        from pipeline.analyze import load_input, segment_cca

        if args.batch_sweep is None:
            names = sorted(f.name for f in (MOMOT / "images").glob("*.png"))
            names.sort(key=lambda s: (s.split("_slice_")[0], int(s.split("_slice_")[1].split(".")[0])))
            frames = np.stack(_read_frames(names[:300]))
            what = "300 real momot frames in recording order (not consecutive: slices 10-40 frames apart)"
        else:
            frames = load_input(args.batch_sweep, with_truth=False).frames[:300]
            what = f"{len(frames)} frames of the sweep {args.batch_sweep}"
        unet = next(iter(unets.values()))

        def unet_batches(fr):
            return [_unet_masks(unet, list(fr[a:a + 8])) for a in range(0, len(fr), 8)]

        batch = {
            "analysis segment_cca": (lambda: segment_cca(frames), 1),
            "MONAI UNet res2, batches of 8": (lambda: unet_batches(frames), 1),
        }
        segment_cca(frames[:24])  # warm up
        unet_batches(frames[:24])
        per_b = interleaved(batch, args.batch_rounds)
        print(f"\nbatch path, {what} ({frames.shape[1]} x {frames.shape[2]}), {args.batch_rounds} interleaved rounds:")
        rb = _table(per_b, {k: len(frames) for k in batch})
        print(ratio_line("analysis segment_cca", "MONAI UNet res2, batches of 8", rb, per_b))

    if args.profile:
        _profile_segmenter(seg, frame, box, 3 * n)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
