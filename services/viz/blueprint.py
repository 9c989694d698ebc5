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

Framing. Left alone, Rerun frames a 3-D view on the bounds of everything in it: the 0.4 m arm became a tall
bar with the 5 cm circle a smudge at its foot, and the top view (an eye at a fixed height over the origin)
showed ~0.35 m across for a 0.1 m circle. Given the first pose (``centre_m``: the tip where the run starts,
the centre of the trajectories), both views aim at it: the top view looks straight down on the tip's XY from
the height at which :data:`FRAME_HALF_WIDTH_M` fills half the view's height, and the 3-D view looks at the
tip from above and to the side at :data:`ARM_VIEW_DISTANCE_M`, so the tip path fills the middle of the view
with the lower part of the arm above it. The viewer service sends the framed blueprint once the first pose
has arrived (before that, the unframed one); dragging in a view changes it as usual.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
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
TIMELINES = ("tick", "time", "stamp")
#: half the height of the area the top view shows around the centre (m): the 5 cm circle and a margin
FRAME_HALF_WIDTH_M = 0.07
#: Rerun's 3-D eye: vertical field of view (its Eye::DEFAULT_FOV_Y, 55 degrees)
EYE_FOV_Y_RAD = math.radians(55.0)
#: the top view's eye height above the XY plane that shows FRAME_HALF_WIDTH_M above and below the centre
TOP_VIEW_HEIGHT_M = FRAME_HALF_WIDTH_M / math.tan(EYE_FOV_Y_RAD / 2)
#: the 3-D view's eye: where it looks (this far above the first tip position, so the lower arm shows above
#: the circle), from how far and from which direction (x, y, z: to the side and ~35 degrees above)
ARM_VIEW_TARGET_ABOVE_TIP_M = 0.03
ARM_VIEW_DISTANCE_M = 0.2
ARM_VIEW_DIRECTION = (0.55, -0.7, 0.63)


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


def make_blueprint(centre_m: Sequence[float] | None = None) -> rrb.Blueprint:
    """The default layout for a softsmith recording (live or from a Trace), framed on ``centre_m`` (x, y, z in
    m: the first tip position) when it is given (module docstring)."""
    paths_up_to_cursor = rrb.VisibleTimeRanges(history_ranges())
    arm_eye = None
    cx, cy = 0.0, 0.0
    if centre_m is not None:
        c = np.asarray(centre_m, dtype=float)
        direction = np.asarray(ARM_VIEW_DIRECTION) / np.linalg.norm(ARM_VIEW_DIRECTION)
        target = c + np.array([0.0, 0.0, ARM_VIEW_TARGET_ABOVE_TIP_M])
        arm_eye = rrb.EyeControls3D(position=tuple(target + ARM_VIEW_DISTANCE_M * direction),
                                    look_target=tuple(target), eye_up=(0.0, 0.0, 1.0))
        cx, cy = float(c[0]), float(c[1])
    arm_3d = rrb.Spatial3DView(
        origin="/world",
        contents=[f"+ /{BACKBONE}", f"+ /{TIP_PATH}", f"+ /{REFERENCE_PATH}"],
        name="arm, measured tip and reference (m)",
        # per-entity ranges: the paths grow, the backbone is the current shape only
        overrides={f"/{TIP_PATH}": paths_up_to_cursor, f"/{REFERENCE_PATH}": paths_up_to_cursor},
        eye_controls=arm_eye,
    )
    xy_top = rrb.Spatial3DView(
        origin="/xy",
        name="XY plane: measured vs reference (m, top view)",
        time_ranges=history_ranges(),
        eye_controls=rrb.EyeControls3D(
            position=(cx, cy, TOP_VIEW_HEIGHT_M), look_target=(cx, cy, 0.0), eye_up=(0.0, 1.0, 0.0)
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
        # a live run is watched at its newest tick (a viewer that connects late, or a file opened after the
        # run, starts at the end too; the time panel scrubs back)
        rrb.TimePanel(timeline="time", play_state="following", state="collapsed"),
        collapse_panels=True,
    )
