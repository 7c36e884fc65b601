"""The recording schema as data: every Rerun entity a carotid ``.rrd`` holds, with its archetype, content and
unit, timelines, and whether it is static.

This table is the contract. ``pipeline.recording`` (writer and readers) and ``console.stream`` take their entity
paths from it, ``docs/recording.md``'s entity tables are generated from it (``python -m pipeline.schema
--write docs/recording.md``; a test fails when the page and the table disagree), and tests check that the
console, ``write_sweep_rrd`` and ``log_analysis`` write no entity it does not declare, and that every path in
the layouts (``layouts/blueprints.py``) names one.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from pathlib import Path

SCHEMA_NAME = "carotid-recording"
SCHEMA_VERSION = 2
"""2: ``us/bmode`` frames may be PNG-encoded (lossless; the console records them so). 1: raw L8 only. A reader
of version 2 reads both."""
APPLICATION_ID = "carotid"

TIMELINE_FRAME = "frame"
TIMELINE_TIME = "time"

BOTH = (TIMELINE_FRAME, TIMELINE_TIME)
TIME = (TIMELINE_TIME,)
TIME_FRAME = (TIMELINE_TIME, TIMELINE_FRAME)
"""Robot-rate rows: on ``time``, and on ``frame`` too once the first frame is in (the newest frame number)."""
STATIC = ()


@dataclass(frozen=True)
class Entity:
    """One entity of the recording."""

    path: str
    archetype: str
    content: str
    timelines: tuple[str, ...] = BOTH
    """The timelines its rows are logged on; () for a static entity."""
    table: str = "session"
    """Which table of docs/recording.md lists it: "session" (any recording) or "analysis" (the analysis')."""
    also_static: bool = False
    """Besides its rows, a static part (an annotation context, a pinhole, a series style)."""

    @property
    def static(self) -> bool:
        return not self.timelines


ENTITIES: tuple[Entity, ...] = (
    Entity("meta", "TextDocument", "JSON, see below", STATIC),
    Entity("us/bmode", "EncodedImage (PNG), or Image L8 raw",
           "the B-mode frame, lossless either way (bit-exact): the analysis reads this and nothing lossy. The console "
           "records PNG (`console.stream.StreamConfig.frame_codec`), `write_sweep_rrd` raw; an `AnnotationContext` "
           "naming the classes is static here", also_static=True),
    Entity("us/bmode/detection", "Boxes2D (XYXY px)", "the CCA detection with its score as label; cleared when none"),
    Entity("us/bmode/lumen", "SegmentationImage",
           "CCA lumen mask, class 1 (from the segmenter, or the masks an analysis used)"),
    Entity("us/bmode/intima_media", "SegmentationImage",
           "far-wall intima-media mask of the frame, class 2 (from the analysis; empty when not identified)"),
    Entity("us/force_n", "Scalars", "contact force at the frame's time, N", also_static=True),
    Entity("world", "ViewCoordinates", "the robot base frame B (right-handed, z down into the neck)", STATIC),
    Entity("world/probe", "Transform3D",
           "`base_from_probe` at the frame's time: translation (mm) and quaternion (x, y, z, w)"),
    Entity("world/probe/plane", "Transform3D",
           "places a pinhole camera so that its image plane is E's x-z plane (viewing only)", STATIC),
    Entity("world/probe/plane/image", "Pinhole (static) + EncodedImage (JPEG)",
           "the frame drawn in 3D at its pose (viewing only, lossy)", also_static=True),
    Entity("robot/force_n", "Scalars", "measured contact force, N", TIME_FRAME, also_static=True),
    Entity("robot/force_target_n", "Scalars", "target force during the automatic scan, N", TIME_FRAME,
           also_static=True),
    Entity("robot/motor_angles_rad", "Scalars (6)", "motor angles, rad", TIME_FRAME),
    Entity("robot/imu_quat", "Scalars (4)", "IMU orientation (x, y, z, w)", TIME_FRAME),
    Entity("session/state", "TextLog", "state machine transitions", TIME_FRAME),
    Entity("session/events", "TextLog", "clamps, faults, e-stop, operator actions, link events",
           TIME_FRAME),
    Entity("session/scan", "AnyValues",
           "the automatic scan: start_frame, end_frame (-1 while running), target_force_n, x_desire_px", STATIC),
    Entity("volume/voxels", "VoxelGridMap",
           "the live view's progressive reconstruction during the scan (`console/live_volume.py`; viewing only)",
           STATIC),
    Entity("truth", "AnyValues",
           "simulated recordings only: the columns of the sweep format's `truth.csv` (imt_mm, visible, "
           "centroid_row, ...)", also_static=True),
    Entity("truth/lumen", "SegmentationImage", "simulated recordings only: the truth lumen mask (class 1)"),
    Entity("truth/intima_media", "SegmentationImage", "simulated recordings only: the truth intima-media mask "
           "(class 2)"),
    # Results of ``carotid analyze`` (``pipeline.recording.log_analysis``), all under ``analysis``:
    Entity("analysis", "AnnotationContext", "the segmentation classes, for everything below", STATIC, "analysis"),
    Entity("analysis/summary", "TextDocument", "JSON: the analysis' `summary.json`", STATIC, "analysis"),
    Entity("analysis/imt_mm", "Scalars", "IMT of each frame with an identifiable intima-media, mm", BOTH, "analysis",
           also_static=True),
    Entity("analysis/cca_area_px", "Scalars", "CCA mask area before compensation, px", BOTH, "analysis",
           also_static=True),
    Entity("analysis/cca_area_compensated_px", "Scalars", "CCA mask area after compensation, px", BOTH, "analysis",
           also_static=True),
    Entity("analysis/compensated", "EncodedImage (PNG), or Image L8 raw",
           "the motion- and cardiac-compensated B-mode frame (lossless)", BOTH,
           "analysis"),
    Entity("analysis/compensated/lumen", "SegmentationImage", "the compensated lumen mask (class 1)", BOTH,
           "analysis"),
    Entity("analysis/compensated/intima_media", "SegmentationImage", "the compensated intima-media mask (class 2)",
           BOTH, "analysis"),
    Entity("analysis/longitudinal", "Image, L8", "the longitudinal view (square pixels)", STATIC, "analysis"),
    Entity("analysis/longitudinal/labels", "SegmentationImage", "lumen and intima-media in the longitudinal view",
           STATIC, "analysis"),
    Entity("analysis/longitudinal_overlay", "Image, RGB", "the longitudinal view with the intima-media outlined",
           STATIC, "analysis"),
    Entity("analysis/volume/lumen", "VoxelGridMap",
           "the compensated CCA lumen as voxels of about 0.4 mm, placed in the base frame", STATIC, "analysis"),
)

BY_PATH = {e.path: e for e in ENTITIES}

META = "meta"
BMODE = "us/bmode"
DETECTION = "us/bmode/detection"
LUMEN = "us/bmode/lumen"
INTIMA_MEDIA = "us/bmode/intima_media"
FRAME_FORCE = "us/force_n"
PROBE = "world/probe"
PROBE_PLANE = "world/probe/plane"
PROBE_PLANE_IMAGE = "world/probe/plane/image"
ROBOT_FORCE = "robot/force_n"
ROBOT_FORCE_TARGET = "robot/force_target_n"
ROBOT_MOTORS = "robot/motor_angles_rad"
ROBOT_IMU = "robot/imu_quat"
SESSION_STATE = "session/state"
SESSION_EVENTS = "session/events"
SCAN = "session/scan"
VOLUME = "volume/voxels"
TRUTH = "truth"
TRUTH_LUMEN = "truth/lumen"
TRUTH_INTIMA_MEDIA = "truth/intima_media"
ANALYSIS = "analysis"
ANALYSIS_SUMMARY = "analysis/summary"
ANALYSIS_IMT = "analysis/imt_mm"
ANALYSIS_AREA = "analysis/cca_area_px"
ANALYSIS_AREA_COMPENSATED = "analysis/cca_area_compensated_px"
ANALYSIS_COMPENSATED = "analysis/compensated"
ANALYSIS_COMPENSATED_LUMEN = "analysis/compensated/lumen"
ANALYSIS_COMPENSATED_INTIMA_MEDIA = "analysis/compensated/intima_media"
ANALYSIS_LONGITUDINAL = "analysis/longitudinal"
ANALYSIS_LONGITUDINAL_LABELS = "analysis/longitudinal/labels"
ANALYSIS_LONGITUDINAL_OVERLAY = "analysis/longitudinal_overlay"
ANALYSIS_VOLUME_LUMEN = "analysis/volume/lumen"

RERUN_INTERNAL = ("__properties", "__properties/recording")
"""Entities Rerun writes itself (recording properties), not part of the schema."""


def undeclared(paths: set[str] | list[str]) -> list[str]:
    """The entity paths (leading '/' allowed) that the schema does not declare, Rerun's own aside; sorted."""
    out = set()
    for p in paths:
        q = str(p).lstrip("/")
        if q in BY_PATH or q.startswith("__"):
            continue
        out.add(q)
    return sorted(out)


def _timelines(e: Entity) -> str:
    if e.static:
        return "static"
    text = ", ".join(f"`{t}`" for t in e.timelines)
    return text + (" (+ static)" if e.also_static else "")


def markdown_table(table: str) -> str:
    """The entity table ``table`` ("session" or "analysis") of docs/recording.md, as Markdown."""
    rows = ["| entity | archetype | timelines | content, unit |", "|---|---|---|---|"]
    rows += [f"| `{e.path}` | {e.archetype} | {_timelines(e)} | {e.content} |" for e in ENTITIES if e.table == table]
    return "\n".join(rows)


def _marker(table: str) -> tuple[str, str]:
    return f"<!-- schema:{table} (generated by python -m pipeline.schema; edit pipeline/schema.py) -->", \
        f"<!-- /schema:{table} -->"


def render_doc(text: str) -> str:
    """``text`` (docs/recording.md) with each generated table replaced by the one built from ``ENTITIES``."""
    for table in ("session", "analysis"):
        begin, end = _marker(table)
        pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
        if not pattern.search(text):
            raise ValueError(f"the page has no '{begin}' ... '{end}' block for the {table} table")
        block = f"{begin}\n{markdown_table(table)}\n{end}"
        text = pattern.sub(block.replace("\\", "\\\\"), text)  # (the replacement is a template: escape \\)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.schema", description="Print or write the recording "
                                     "schema's entity tables (docs/recording.md).")
    parser.add_argument("--write", type=Path, metavar="MD", help="rewrite the generated tables in this page")
    args = parser.parse_args(argv)
    if args.write is None:
        for table in ("session", "analysis"):
            print(markdown_table(table), end="\n\n")
        return 0
    old = args.write.read_text(encoding="utf-8")
    try:
        new = render_doc(old)
    except ValueError as exc:
        print(f"{args.write}: {exc}", file=sys.stderr)
        return 1
    if new != old:
        args.write.write_text(new, encoding="utf-8")
        print(f"{args.write}: tables rewritten")
    else:
        print(f"{args.write}: up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
