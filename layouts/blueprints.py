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


REVIEW_RESULTS_TAB = "IMT / area"


def review_blueprint() -> rrb.Blueprint:
    """Review: every result of the session and its analysis.

    Left: the B-mode with detection and masks; below it, in tabs, the longitudinal view (image with its
    lumen and intima-media labels), its overlay, and the motion-compensated B-mode with its masks. Right: the
    probe, image plane, volume and compensated lumen in 3D; below it, in tabs (the results first), IMT and
    the CCA area before and after compensation over the frames, force, motors, the session log and the
    analysis summary.
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=schema.BMODE.rsplit("/", 1)[0], name="B-mode + detection + masks"),
                rrb.Tabs(
                    rrb.Spatial2DView(origin=schema.ANALYSIS_LONGITUDINAL, name="Longitudinal view"),
                    rrb.Spatial2DView(origin=schema.ANALYSIS_LONGITUDINAL_OVERLAY, name="Longitudinal overlay"),
                    rrb.Spatial2DView(origin=schema.ANALYSIS_COMPENSATED, name="Motion-compensated"),
                ),
                row_shares=[2, 1],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/", name="3D", contents=["world/**", schema.VOLUME,
                                                                   schema.ANALYSIS_VOLUME_LUMEN]),
                rrb.Tabs(
                    rrb.Vertical(
                        rrb.TimeSeriesView(name="IMT (mm)", contents=[schema.ANALYSIS_IMT]),
                        rrb.TimeSeriesView(name="CCA area (px)", contents=[schema.ANALYSIS_AREA,
                                                                           schema.ANALYSIS_AREA_COMPENSATED]),
                        name=REVIEW_RESULTS_TAB,
                    ),
                    rrb.TimeSeriesView(name="Force (N)", contents=[schema.ROBOT_FORCE, schema.ROBOT_FORCE_TARGET,
                                                                   schema.FRAME_FORCE]),
                    rrb.TimeSeriesView(name="Motors (rad)", contents=[schema.ROBOT_MOTORS]),
                    rrb.TextLogView(name="Session", contents=["session/**"]),
                    rrb.TextDocumentView(origin=schema.ANALYSIS_SUMMARY, name="Analysis summary"),
                    active_tab=0,  # the results tab
                ),
                row_shares=[1, 1],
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
