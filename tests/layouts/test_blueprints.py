"""Every entity path in every blueprint (live and review) resolves to an entity that is actually written.

The written paths are collected by running the console's streamer (frames, detection, telemetry, events, scan
marker, layout switch, the analysis of a small simulated sweep) into a recording and reading its entity paths
back, so a renamed or removed entity breaks this test instead of leaving an empty view (issue 17: the review's
"IMT / area" tab showed ``analysis/series/**``, which matched nothing).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb

from layouts.blueprints import LIVE_RBL, REVIEW_RBL, live_blueprint, review_blueprint
from pipeline import recording as schema

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipeline"))
from test_analyze import small_sweep


def _views(node, out):
    """(name, origin, contents) of every view under a blueprint container, depth first."""
    if isinstance(node, rrb.Blueprint):
        _views(node.root_container, out)
        return out
    if hasattr(node, "origin"):  # a view
        contents = node.contents
        if isinstance(contents, str) or contents is None:
            contents = [contents or "$origin/**"]
        out.append((str(node.name), str(node.origin), [str(c) for c in contents]))
        return out
    for child in node.contents:
        _views(child, out)
    return out


def _matches(pattern: str, paths: set[str]) -> bool:
    p = pattern.strip().lstrip("+").strip().strip("/")
    if p.endswith("/**") or p == "**":
        base = p[:-3].rstrip("/") if p != "**" else ""
        return any(base == "" or q == base or q.startswith(base + "/") for q in paths)
    return p in paths


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> set[str]:
    from rerun.chunk import RrdReader

    from console.stream import FrameRecord, StreamConfig, Streamer, TelemetryRecord
    from pipeline.analyze import analyze_sweep

    sweep = small_sweep(frames=12)
    result = analyze_sweep(sweep, masks="truth")
    rows, cols = sweep.shape
    meta = {"mm_per_row": sweep.mm_per_row, "mm_per_col": sweep.mm_per_col, "rows": rows, "cols": cols,
            "frame_rate_hz": 30.0, "subject_id": "test", "software_version": "test"}
    path = tmp_path_factory.mktemp("bp") / "session.rrd"
    with Streamer(StreamConfig(path=path, voxel_every_n_frames=2, voxel_threshold=30), meta) as st:
        st.event(0.0, "IDLE -> AUTO_SCAN", state=True)
        st.scan_marker(start_frame=0, target_force_n=6.0, x_desire_px=cols / 2)
        for i in range(len(sweep)):
            t = float(sweep.times_s[i])
            st.frame(FrameRecord(index=i, t_s=t, image=sweep.frames[i], base_from_probe=sweep.base_from_probe[i],
                                 force_n=6.0, box=(10, 10, 60, 60), score=0.9, mm_per_row=sweep.mm_per_row,
                                 mm_per_col=sweep.mm_per_col))
            st.detection(i, t, (10.0, 10.0, 60.0, 60.0), 0.9)
            st.telemetry(TelemetryRecord(t_s=t, force_n=6.0, force_target_n=6.0, motor_angles_rad=np.zeros(6),
                                         imu_quat_xyzw=np.array([0, 0, 0, 1.0])))
        st.event(1.0, "scan done")
        st.analysis(result, first_frame=0)
        st.layout(review=True)
    return {str(c.entity_path).strip("/") for c in RrdReader(str(path)).stream()}


def test_the_streamer_and_analysis_write_what_the_schema_declares(written):
    declared = [schema.BMODE, schema.DETECTION, schema.LUMEN, schema.INTIMA_MEDIA, schema.FRAME_FORCE, schema.PROBE,
                schema.ROBOT_FORCE, schema.ROBOT_FORCE_TARGET, schema.ROBOT_MOTORS, schema.SESSION_STATE,
                schema.SESSION_EVENTS, schema.SCAN, schema.VOLUME, schema.ANALYSIS_SUMMARY, schema.ANALYSIS_IMT,
                schema.ANALYSIS_AREA, schema.ANALYSIS_AREA_COMPENSATED, schema.ANALYSIS_COMPENSATED,
                schema.ANALYSIS_COMPENSATED_LUMEN, schema.ANALYSIS_LONGITUDINAL, schema.ANALYSIS_LONGITUDINAL_LABELS,
                schema.ANALYSIS_LONGITUDINAL_OVERLAY, schema.ANALYSIS_VOLUME_LUMEN]
    assert [e for e in declared if e not in written] == []


def test_nothing_is_written_that_the_schema_does_not_declare(written, tmp_path):
    """The streamer, log_analysis and write_sweep_rrd (with simulated truth) write only pipeline.schema's
    entities (Rerun's own recording properties aside)."""
    from rerun.chunk import RrdReader

    from pipeline.recording import write_sweep_rrd
    from pipeline.schema import undeclared

    assert undeclared(written) == []
    path = tmp_path / "sweep.rrd"
    write_sweep_rrd(small_sweep(frames=4), path)
    swept = {str(c.entity_path).strip("/") for c in RrdReader(str(path)).stream()}
    assert {schema.TRUTH, schema.TRUTH_LUMEN, schema.BMODE} <= swept
    assert undeclared(swept) == []


@pytest.mark.parametrize("which", ["live", "review"])
def test_every_blueprint_path_resolves_to_a_written_entity(which, written):
    bp = live_blueprint() if which == "live" else review_blueprint()
    views = _views(bp, [])
    assert views
    bad = []
    for name, origin, contents in views:
        o = origin.strip("/")
        if o and not _matches(f"{o}/**", written):
            bad.append(f"{name}: origin {origin!r}")
        for c in contents:
            if c.strip().startswith("-"):
                continue  # an exclusion need not match anything
            if not _matches(c.replace("$origin", o).replace("//", "/"), written):
                bad.append(f"{name}: {c!r}")
    assert bad == [], f"blueprint paths that match no written entity: {bad}; written: {sorted(written)}"


def test_review_shows_every_analysis_result(written):
    views = _views(review_blueprint(), [])
    shown = set()
    for _name, origin, contents in views:
        o = origin.strip("/")
        for c in contents:
            pat = c.replace("$origin", o).replace("//", "/")
            shown |= {e for e in written if _matches(pat, {e})}
    missing = sorted(e for e in written if e.startswith(schema.ANALYSIS + "/") and e not in shown)
    assert missing == []


def _rbl_views(path: Path) -> list[tuple[str, str, tuple[str, ...]]]:
    """(name, origin, contents) of every view stored in an .rbl file."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    views: dict[str, dict[str, object]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        parts = str(chunk.entity_path).strip("/").split("/")
        if parts[0] != "view":
            continue
        batch = chunk.to_record_batch()
        v = views.setdefault(parts[1], {})
        for col, key in (("ViewBlueprint:display_name", "name"), ("ViewBlueprint:space_origin", "origin"),
                         ("ViewContents:query", "contents")):
            if col in batch.schema.names:
                value = batch.column(col)[batch.num_rows - 1].as_py()
                v[key] = tuple(value) if key == "contents" else (value[0] if isinstance(value, list) else value)
    return sorted((str(v.get("name")), str(v.get("origin")), tuple(v.get("contents", ()))) for v in views.values())


def test_shipped_layout_files_are_current(tmp_path):
    # The .rbl files beside layouts/blueprints.py are what `carotid review` opens: they must be the current ones.
    for fn, shipped in ((live_blueprint, LIVE_RBL), (review_blueprint, REVIEW_RBL)):
        fresh = tmp_path / shipped.name
        fn().save(schema.APPLICATION_ID, str(fresh))
        assert shipped.is_file()
        # the reader must see every view, or two empty lists would compare equal and the test could not fail
        assert len(_rbl_views(fresh)) == len(_views(fn(), []))
        assert _rbl_views(shipped) == _rbl_views(fresh), f"{shipped.name} is stale: run python -m layouts.blueprints"
