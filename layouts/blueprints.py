"""Rerun blueprints, built in code: one for live scanning, one for review. ``save_all()`` writes the ``.rbl``
files beside this module (``carotid bench`` and the tests keep them current); recordings carry the live
layout, and ``carotid review`` applies the review layout."""

from __future__ import annotations

from pathlib import Path

import rerun.blueprint as rrb

from pipeline import recording as schema

HERE = Path(__file__).resolve().parent
LIVE_RBL = HERE / "live.rbl"
REVIEW_RBL = HERE / "review.rbl"


def live_blueprint() -> rrb.Blueprint:
    """B-mode with detection, the probe and its image plane in 3D with the growing volume, force, events."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=schema.BMODE.rsplit("/", 1)[0], name="B-mode + detection",
                                  contents=["$origin/**"]),
                rrb.TimeSeriesView(name="Contact force (N)",
                                   contents=[schema.ROBOT_FORCE, schema.ROBOT_FORCE_TARGET],
                                   time_ranges=rrb.VisibleTimeRange(
                                       schema.TIMELINE_TIME, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-10),
                                       end=rrb.TimeRangeBoundary.cursor_relative())),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/", name="Probe, image plane and volume",
                                  contents=["world/**", f"{schema.VOLUME}"]),
                rrb.TextLogView(name="Session", contents=["session/**"]),
                row_shares=[3, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )


def review_blueprint() -> rrb.Blueprint:
    """Review: B-mode with results, the volume, the longitudinal view, force and motors over time, events."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=schema.BMODE.rsplit("/", 1)[0], name="B-mode + detection + masks"),
                rrb.Spatial2DView(origin=f"{schema.ANALYSIS}/longitudinal", name="Longitudinal view"),
                row_shares=[2, 1],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/", name="3D", contents=["world/**", f"{schema.VOLUME}",
                                                                   f"{schema.ANALYSIS}/volume/**"]),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Force (N)", contents=[schema.ROBOT_FORCE, schema.ROBOT_FORCE_TARGET,
                                                                   schema.FRAME_FORCE]),
                    rrb.TimeSeriesView(name="IMT / area", contents=[f"{schema.ANALYSIS}/series/**"]),
                    rrb.TimeSeriesView(name="Motors (rad)", contents=[schema.ROBOT_MOTORS]),
                    rrb.TextLogView(name="Session", contents=["session/**"]),
                ),
                row_shares=[2, 1],
            ),
        ),
        rrb.TimePanel(state="expanded"),
    )


def save_all() -> list[Path]:
    live_blueprint().save(schema.APPLICATION_ID, str(LIVE_RBL))
    review_blueprint().save(schema.APPLICATION_ID, str(REVIEW_RBL))
    return [LIVE_RBL, REVIEW_RBL]


if __name__ == "__main__":
    for p in save_all():
        print(p)
