"""``carotid evaluate_models``: the detector's and segmenter's accuracy on held-out real and simulated frames.

Sets (frames at their own size, through the same wrappers the console uses):

* ``real-val``: the momot recordings held out of training (``pipeline.train.realdata.VAL_RECORDINGS``), the
  proxy for "recordings not in momot";
* ``real-train``: the momot recordings trained on (for reference only: seen in training);
* ``sim-val``: simulated validation subjects, seeds 200-219, randomised scanner settings;
* ``sim-test``: held-out simulated subjects, seeds 2000-2019, the default 500 x 475 frame;
* ``sim-test-random``: the same subjects with randomised scanner settings.

Simulated frames are rendered once and cached (``$CAROTID_TRAIN_CACHE``). Detection: AP50 and mAP50:95 over
every frame's best box ranked by score (COCO style); frames where the CCA is not visible (truth.visible) expect
no box. Segmentation: mean Dice and IoU over frames with a visible CCA.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from console.progress import Progress

HELP = "accuracy of the detector and segmenter on held-out real and simulated frames"

log = logging.getLogger(__name__)

SETS = ("real-val", "real-train", "sim-val", "sim-test", "sim-test-random")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sets", nargs="+", choices=SETS, default=["real-val", "sim-val", "sim-test"],
                        help="which sets (default: real-val sim-val sim-test)")
    parser.add_argument("--detector", type=Path, default=None, help="detector weights (default: shipped)")
    parser.add_argument("--segmenter", type=Path, default=None, help="segmenter weights (default: shipped)")
    parser.add_argument("--frames-per-subject", type=int, default=20, help="simulated frames per subject")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--compare", action="store_true",
                        help="also run the shipped weights on the same frames and print, for the real sets, the "
                             "difference (these weights minus the shipped) with a 95 %% block-bootstrap interval: "
                             "the gate for new weights")
    parser.add_argument("--bootstrap", type=int, default=2000,
                        help="resamples for the real sets' intervals (default 2000; 0: none)")
    parser.add_argument("--preview", type=Path, default=None,
                        help="write a PNG of a few frames of each set: true lumen outline green, predicted "
                             "outline yellow, detected box red")


def _load_set(name: str, frames: int):  # returns an EvalSet (imported lazily) or None
    from console.paths import momot_dir
    from pipeline.train.evaluate import real_eval_set, sim_eval_set
    from pipeline.train.simdata import TEST_SEEDS, VAL_SEEDS

    bar = Progress(1, f"rendering {name}")

    def prog(done: int, total: int) -> None:
        bar.total = total
        bar.update(done)

    if name.startswith("real-"):
        m = momot_dir()
        if m is None:
            return None
        return real_eval_set(m, name.removeprefix("real-"))
    if name == "sim-val":
        return sim_eval_set(VAL_SEEDS, frames, default_scanner=False, name="sim val (seeds 200-219)", progress=prog)
    default = name == "sim-test"
    label = "default frame" if default else "random scanners"
    return sim_eval_set(TEST_SEEDS, frames, default_scanner=default, name=f"sim test (seeds 2000-2019, {label})",
                        progress=prog)


def run(args: argparse.Namespace) -> int:
    import torch

    from pipeline.detect import Detector
    from pipeline.segment import Segmenter
    from pipeline.train.evaluate import detect_all, evaluate_detector, evaluate_segmenter, segment_all

    if args.bootstrap < 0:
        raise ValueError(f"--bootstrap needs 0 or more resamples, got {args.bootstrap}")
    if args.compare and args.bootstrap == 0:
        raise ValueError("--compare prints the paired difference's interval: it needs --bootstrap 1 or more")
    torch.set_num_threads(args.threads)
    det = Detector.load(args.detector)
    seg = Segmenter.load(args.segmenter)
    print(f"detector  {det.info.get('version', '?')}  (input {det.size} px, threshold {det.threshold})")
    print(f"segmenter {seg.info.get('version', '?')}  (input {seg.size} px)")
    shipped = (Detector.load(None), Segmenter.load(None)) if args.compare else None
    if shipped is not None:
        same = " (no --detector or --segmenter given: the shipped weights against themselves)" \
            if args.detector is None and args.segmenter is None else ""
        print(f"compared with the shipped {shipped[0].info.get('version', '?')} and "
              f"{shipped[1].info.get('version', '?')}{same}")
    rows, results, tiles, notes = [], {}, [], []
    for name in args.sets:
        t0 = time.perf_counter()
        data = _load_set(name, args.frames_per_subject)
        if data is None:
            print(f"{name}: skipped: ../shared/data/momot is absent")
            continue
        dets = detect_all(det, data)
        d = evaluate_detector(det, data, dets=dets)
        preds = segment_all(seg, data)
        s = evaluate_segmenter(seg, data, preds=preds)
        sb = evaluate_segmenter(seg, data, boxes=[x.box() if x.score >= det.threshold else None for x in dets])
        results[name] = {"set": data.name, "detector": d, "segmenter": s, "segmenter_in_detector_boxes": sb}
        if name.startswith("real-") and args.bootstrap > 0:
            results[name]["intervals_95"] = _intervals(data, dets, preds, shipped, args.bootstrap, notes)
        rows.append((data.name, int(d["n"]), int(d["n_with_cca"]), d["ap50"], d["map50_95"], d["mean_box_iou"],
                     d["false_positive_rate"], s["dice"], s["iou"], s["iou_whole"], sb["dice"], sb["iou"]))
        log.info("%s evaluated in %.1f s", name, time.perf_counter() - t0)
        if args.preview is not None:
            tiles.append(preview_row(det, seg, data))
    head = ("set", "frames", "w/ CCA", "AP50", "mAP50:95", "box IoU", "FP rate", "Dice", "IoU", "IoU whole",
            "Dice box", "IoU box")
    width = max([len(r[0]) for r in rows] + [3])
    print(f"{head[0]:<{width}}  " + "  ".join(f"{h:>8}" for h in head[1:]))
    for r in rows:
        cells = [f"{r[1]:>8d}", f"{r[2]:>8d}"] + [f"{v:>8.4f}" if v == v else f"{'-':>8}" for v in r[3:]]
        print(f"{r[0]:<{width}}  " + "  ".join(cells))
    print("w/ CCA: frames where a box is expected (truth.visible: >= 20 % of the lumen in view). FP rate: share "
          f"of the other frames given a box (threshold {det.threshold}); '-': no such frames. Dice, IoU: frames "
          "with a visible CCA; IoU whole: those with the whole lumen in view (not cut by the edge or lost contact). "
          "Dice box, IoU box: the segmenter's zoomed pass alone in the detector's boxes (an empty mask where it "
          "found none), as carotid segment runs it.")
    for line in notes:
        print(line)
    if args.preview is not None and tiles:
        import cv2
        import numpy as np

        width_px = max(t.shape[1] for t in tiles)
        sheet = np.vstack([np.pad(t, ((0, 0), (0, width_px - t.shape[1]), (0, 0))) for t in tiles])
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.preview), sheet):
            raise OSError(f"cannot write {args.preview}")
        print(f"preview: {args.preview}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"detector": det.info.get("version"), "segmenter": seg.info.get("version"),
                                         "results": results}, indent=2))
    return 0


def _intervals(data, dets, preds, shipped, reps: int, notes: list[str]) -> dict[str, list[float]]:
    """A real set's 95 % block-bootstrap intervals (blocks of 5 consecutive slices of a recording), printed into
    ``notes``; with ``shipped`` (detector, segmenter) also the paired differences from them."""
    from console.commands.evaluate import _recording_order
    from pipeline.train.evaluate import detect_all, frame_blocks, real_intervals, segment_all

    blocks = frame_blocks(_recording_order(data.names, data.recordings), 5)
    raw = [(x.score, x.box()) for x in dets]
    baseline = None
    if shipped is not None:
        baseline = ([(x.score, x.box()) for x in detect_all(shipped[0], data)], segment_all(shipped[1], data))
    iv = real_intervals(raw, preds, data, blocks, reps=reps, baseline=baseline)
    text = (f"{data.name}: 95 % intervals (block bootstrap, {len(blocks)} blocks of up to 5 consecutive slices, "
            f"{reps} resamples): mAP50:95 {iv['map50_95'][0]:.3f}..{iv['map50_95'][1]:.3f}, "
            f"Dice {iv['dice'][0]:.3f}..{iv['dice'][1]:.3f}")
    if baseline is not None:
        verdict = {True: "better", False: "not shown better"}
        dm, dd = iv["map50_95_difference"], iv["dice_difference"]
        text += (f"; minus the shipped weights: mAP50:95 {dm[0]:+.3f}..{dm[1]:+.3f} ({verdict[dm[0] > 0]}), "
                 f"Dice {dd[0]:+.4f}..{dd[1]:+.4f} ({verdict[dd[0] > 0]})")
    notes.append(text + ". Frames of one session: other sessions and scanners may differ by more.")
    return {k: [float(v[0]), float(v[1])] for k, v in iv.items()}


def preview_row(det, seg, data, n: int = 5, tile_px: int = 300):  # -> BGR uint8 image
    """One row of ``n`` frames spread over the set, drawn with truth and predictions, labelled."""
    import cv2
    import numpy as np

    idx = np.linspace(0, len(data) - 1, n).round().astype(int)
    out = []
    for i in idx:
        img = data.images[i]
        d, mask = det(img), seg(img)
        c = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        thick = max(1, round(img.shape[0] / 250))
        for m, colour in ((data.masks[i], (0, 200, 0)), (mask, (0, 230, 255))):
            cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(c, cs, -1, colour, thick)
        if d is not None:
            cv2.rectangle(c, (round(d.x0), round(d.y0)), (round(d.x1) - 1, round(d.y1) - 1), (0, 0, 255), thick)
        scale = tile_px / max(img.shape)
        c = cv2.resize(c, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        c = np.pad(c, ((0, tile_px - c.shape[0]), (0, tile_px - c.shape[1]), (0, 0)))
        label = "no CCA" if d is None else f"score {d.score:.2f}"
        cv2.putText(c, label, (5, tile_px - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        out.append(c)
    row = np.hstack(out)
    head = np.zeros((22, row.shape[1], 3), np.uint8)
    cv2.putText(head, data.name, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([head, row])
