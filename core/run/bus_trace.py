"""Rebuild a run's :class:`~core.run.trace.Trace` from the messages it put on the bus.

Used by ``softsmith up`` (from the recorder's MCAP file) and by the equivalence tests: row k of the
trace takes ``tracker/pose`` of tick k (x_k), ``controller/state`` of tick k (r_k, x_p,k), ``servos/command``
and ``servos/applied`` of tick k and ``predictor/correction`` of tick k. ``true_pose`` is not on the bus
(the sim keeps it) and is filled with the measured pose. Rows stop at the last tick that has a pose, a
command and a controller state; a tick missing in the middle is an error (the recording lost data) -
unless ``allow_gaps`` (real time), where a tick the controller did not answer holds the previous
command and state and is counted in ``meta["unanswered_ticks"]``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from common import messages as msg
from common.errors import RecordingError
from common.topics import Topics
from core.run.metrics import run_metrics
from core.run.trace import Trace


def trace_from_messages(
    items: Iterable[tuple[str, bytes]], *, topics: Topics, meta: dict, horizon_ticks: int, dt_s: float,
    allow_gaps: bool = False, max_ticks: int | None = None,
) -> Trace:
    """The run's trace from its recorded messages: tick k needs a pose, a command and a controller state
    (``allow_gaps``: real time, an unanswered tick holds the previous command); messages of ticks
    ``>= max_ticks`` (when given: the run's length) are not part of the run and are left out."""
    poses: dict[int, np.ndarray] = {}
    commands: dict[int, np.ndarray] = {}
    applied: dict[int, np.ndarray] = {}
    corrections: dict[int, msg.Correction] = {}
    states: dict[int, msg.ControllerState] = {}
    keys = {topics.pose: "pose", topics.servo_command: "command", topics.servo_applied: "applied",
            topics.correction: "correction", topics.controller_state: "state"}
    counter = msg.DecodeCounter()
    for key, payload in items:
        kind = keys.get(key)
        if kind is None:
            continue
        m = counter.decode_any(payload)
        if m is None:
            continue
        if max_ticks is not None and m.tick >= max_ticks:
            # not a tick of the run: e.g. the pose x_n a tracker reports after the last tick, before it
            # hears the stop (with emulated devices), and the controller's answer to it
            continue
        if kind == "pose" and isinstance(m, msg.Pose):
            poses[m.tick] = m.to_vector()
        elif kind == "command" and isinstance(m, msg.ServoCommand):
            commands[m.tick] = m.goal_rad
        elif kind == "applied" and isinstance(m, msg.ServoApplied):
            applied[m.tick] = m.goal_rad
        elif kind == "correction" and isinstance(m, msg.Correction):
            corrections[m.tick] = m
        elif kind == "state" and isinstance(m, msg.ControllerState):
            states[m.tick] = m
    complete = sorted(set(poses) & set(commands) & set(states))
    if not complete:
        raise RecordingError("no tick with a pose, a command and a controller state: missing topics?")
    n = max(poses) + 1 if allow_gaps else complete[-1] + 1
    missing = [k for k in range(n) if k not in poses or k not in commands or k not in states]
    if missing and not allow_gaps:
        raise RecordingError(f"{len(missing)} ticks lack a pose, command or state (first: {missing[:5]})")
    if any(k not in poses for k in range(n)):
        raise RecordingError("the recording lost poses: the trace cannot be rebuilt")
    tr = Trace.allocate(n, meta)
    state, command = states[complete[0]], commands[complete[0]]
    for k in range(n):
        # real time: a tick the controller did not answer holds the previous command (as the servos do)
        state = states.get(k, state)
        command = commands.get(k, command)
        tr.t_s[k] = k * dt_s
        tr.pose[k] = poses[k]
        tr.true_pose[k] = poses[k]
        tr.command_rad[k] = command
        tr.applied_rad[k] = applied.get(k, command)
        tr.reference[k] = state.reference
        tr.predicted_pose[k] = state.predicted_pose
        c = corrections.get(k)
        if c is not None and state.mode != "baseline":
            tr.correction[k] = c.delta_pose
            tr.correction_var[k] = c.variance
    tr.fill_targets(horizon_ticks)
    tr.meta["modes"] = {mode: sum(1 for s in states.values() if s.mode == mode) for mode in
                        ("fresh", "stale", "none", "baseline")}
    tr.meta["rejected_messages"] = counter.rejected
    tr.meta["unanswered_ticks"] = len(missing)
    return tr


def metrics_of(trace: Trace):
    learned = trace.meta["method"] != "baseline"
    return run_metrics(trace, float(trace.meta.get("transient_end_s", 22.3)), learned=learned)
