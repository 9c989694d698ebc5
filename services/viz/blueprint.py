"""The viewer layout: arm and paths in 3-D, the XY plane, errors, corrections, predictor, servos, log.

::

    +---------------------------+------------------------------------------+
    | 3-D: arm, tip, reference  | tracking error e_x, e_y, |e|_xy (mm)     |
    |                           | modelling error |y_hat - actual|_xy (mm) |
    +---------------------------+ correction vs actual change (mm)         |
    | XY plane (top view)       | [predictor | servos] tabs                |
    |                           | text log (mode, run events, faults)      |
    +---------------------------+------------------------------------------+

Paths are drawn from one segment per tick (see :mod:`services.viz.logging`): their views show every
tick up to the time cursor, while the arm's backbone stays latest-at (one shape, the current one).
"""

from __future__ import annotations

import rerun.blueprint as rrb

from services.viz.logging import (
    ACTUAL_CHANGE,
    BACKBONE,
    CORRECTION,
    MODE,
    MODELLING_XY,
    PREDICTOR,
    REFERENCE_PATH,
    RUN_EVENTS,
    SERVO_FAULT,
    TIP_PATH,
    TRACKING,
)

#: the timelines every entity is logged on (services.viz.logging)
TIMELINES = ("tick", "time")
#: how high above the XY plane the top view's eye sits (m); the arm's workspace is ~0.1-0.2 m wide
TOP_VIEW_HEIGHT_M = 0.35


def history_ranges() -> list[rrb.VisibleTimeRange]:
    """Everything from the start up to the time cursor (a growing path), on both timelines: a range
    applies only while its timeline is the active one in the viewer."""
    return [
        rrb.VisibleTimeRange(
            timeline, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
        )
        for timeline in TIMELINES
    ]


def _series(name: str, paths: list[str]) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin="/", contents=[f"+ /{p}" for p in paths], name=name)


def make_blueprint() -> rrb.Blueprint:
    """The default layout for a softsmith recording (live or from a Trace)."""
    paths_up_to_cursor = rrb.VisibleTimeRanges(history_ranges())
    arm_3d = rrb.Spatial3DView(
        origin="/world",
        contents=[f"+ /{BACKBONE}", f"+ /{TIP_PATH}", f"+ /{REFERENCE_PATH}"],
        name="arm, measured tip and reference (m)",
        # per-entity ranges: the paths grow, the backbone is the current shape only
        overrides={f"/{TIP_PATH}": paths_up_to_cursor, f"/{REFERENCE_PATH}": paths_up_to_cursor},
    )
    xy_top = rrb.Spatial3DView(
        origin="/xy",
        name="XY plane: measured vs reference (m, top view)",
        time_ranges=history_ranges(),
        eye_controls=rrb.EyeControls3D(
            position=(0.0, 0.0, TOP_VIEW_HEIGHT_M), look_target=(0.0, 0.0, 0.0), eye_up=(0.0, 1.0, 0.0)
        ),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.01),
    )
    tracking = _series("tracking error (mm)", list(TRACKING.values()))
    modelling = _series("modelling error (mm)", [MODELLING_XY])
    corrections = _series(
        "correction y_hat vs actual change x_{k+D} - x_k (mm)",
        [*CORRECTION.values(), *ACTUAL_CHANGE.values()],
    )
    predictor = rrb.Horizontal(  # three scales (count, ticks, m^2): one plot each
        *(_series(field.replace("_", " "), [path]) for field, path in PREDICTOR.items()), name="predictor"
    )
    servos = rrb.Horizontal(
        _series("servo commands (rad)", ["servos/command/**"]),
        _series("servo goals applied (rad)", ["servos/applied/**"]),
        name="servos",
    )
    text = rrb.TextLogView(
        origin="/",
        contents=[f"+ /{MODE}", f"+ /{RUN_EVENTS}", f"+ /{SERVO_FAULT}"],
        name="controller mode, run events",
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(arm_3d, xy_top, row_shares=[3, 2]),
            rrb.Vertical(
                tracking,
                modelling,
                corrections,
                rrb.Tabs(predictor, servos),
                text,
                row_shares=[2, 2, 2, 2, 1.5],
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )
