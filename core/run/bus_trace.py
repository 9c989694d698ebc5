"""Rebuild a run's :class:`~core.run.trace.Trace` from the messages it put on the bus.

Used by ``softsmith up`` (from the recorder's MCAP file) and by the equivalence tests: row k of the
trace takes ``tracker/pose`` of tick k (x_k), ``controller/state`` of tick k (r_k, x_p,k), ``servos/command``
and ``servos/applied`` of tick k and ``predictor/correction`` of tick k. ``true_pose`` is not on the bus
(the sim keeps it) and is filled with the measured pose. Rows stop at the last tick that has a pose, a
command and a controller state; a tick missing in the middle is an error (the recording lost data) -
unless ``allow_gaps`` (real time), where the run is rebuilt through its gaps:

- a tick without a pose (the tracker was away, or the recording lost it) has NaN for its pose;
- a tick without a controller state has NaN for its reference and predicted pose;
- a tick without a command holds the previous one, as the servos did;

and every such tick is *unmeasured*: :func:`gaps_of` lists them (counts of each kind, and the ranges of
consecutive unmeasured ticks with what each lacked) in ``meta["gaps"]``, and :func:`metrics_of` leaves them
out of every RMS (:func:`core.run.metrics.measured_metrics`). ``meta["unanswered_ticks"]`` is their number.

``meta["loop_latency_ms"]``: the loop's latency, pose to command - the command's ``stamp_ns`` (its producer's
clock just before it published) minus the pose's, per tick that has both - as its median, p99 and maximum
(:func:`latency_summary`; on several machines their clocks must agree).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from common import messages as msg
from common.errors import RecordingError
from common.topics import Topics
from core.run.metrics import measured_metrics
from core.run.trace import Trace


def trace_from_messages(
    items: Iterable[tuple[str, bytes]], *, topics: Topics, meta: dict, horizon_ticks: int, dt_s: float,
    allow_gaps: bool = False, max_ticks: int | None = None,
) -> Trace:
    """The run's trace from its recorded messages: tick k needs a pose, a command and a controller state
    (``allow_gaps``: real time, an unanswered tick holds the previous command); messages of ticks
    ``>= max_ticks`` (when given: the run's length) are not part of the run and are left out."""
    poses: dict[int, np.ndarray] = {}
    pose_stamps: dict[int, int] = {}
    command_stamps: dict[int, int] = {}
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
            pose_stamps[m.tick] = m.stamp_ns
        elif kind == "command" and isinstance(m, msg.ServoCommand):
            commands[m.tick] = m.goal_rad
            command_stamps[m.tick] = m.stamp_ns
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
    tr = Trace.allocate(n, meta)
    nan6 = np.full(6, np.nan)
    command = commands[complete[0]]
    for k in range(n):
        # real time: a tick the controller did not answer holds the previous command (as the servos do)
        state = states.get(k)
        command = commands.get(k, command)
        pose = poses.get(k, nan6)
        tr.t_s[k] = k * dt_s
        tr.pose[k] = pose
        tr.true_pose[k] = pose
        tr.command_rad[k] = command
        tr.applied_rad[k] = applied.get(k, command)
        tr.reference[k] = state.reference if state is not None else nan6
        tr.predicted_pose[k] = state.predicted_pose if state is not None else nan6
        c = corrections.get(k)
        if c is not None and state is not None and state.mode != "baseline":
            tr.correction[k] = c.delta_pose
            tr.correction_var[k] = c.variance
    tr.fill_targets(horizon_ticks)
    tr.meta["modes"] = {mode: sum(1 for s in states.values() if s.mode == mode) for mode in
                        ("fresh", "stale", "none", "baseline")}
    tr.meta["rejected_messages"] = counter.rejected
    tr.meta["unanswered_ticks"] = len(missing)
    tr.meta["gaps"] = gaps_of(n, {"pose": set(poses), "command": set(commands), "state": set(states)})
    tr.meta["loop_latency_ms"] = latency_summary([(command_stamps[k] - pose_stamps[k]) / 1e6 for k in range(n)
                                                  if k in command_stamps and k in pose_stamps])
    return tr


def latency_summary(latencies_ms: list[float]) -> dict:
    """``ticks``, ``median``, ``p99`` and ``max`` of per-tick latencies in ms (None each when there are none)."""
    if not latencies_ms:
        return {"ticks": 0, "median": None, "p99": None, "max": None}
    a = np.asarray(latencies_ms, float)
    return {"ticks": int(a.size), "median": round(float(np.median(a)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


def gaps_of(n_ticks: int, present: dict[str, set[int]]) -> dict:
    """The unmeasured ticks of a run of ``n_ticks``: ``present`` gives, per kind (pose, command, state), the
    ticks that have one. Returns ``ticks_without_<kind>`` for each kind, ``unmeasured_ticks`` (a tick without
    any one of them), and ``ranges``: every run of consecutive unmeasured ticks as ``[first, last, "kind,..."]``
    (the kinds some tick of it lacked), in order."""
    lacks = {kind: [k for k in range(n_ticks) if k not in ticks] for kind, ticks in present.items()}
    lacking: dict[int, set[str]] = {}
    for kind, ticks in lacks.items():
        for k in ticks:
            lacking.setdefault(k, set()).add(kind)
    ranges: list[list] = []
    for k in sorted(lacking):
        if ranges and ranges[-1][1] == k - 1:
            ranges[-1][1] = k
            ranges[-1][2] |= lacking[k]
        else:
            ranges.append([k, k, set(lacking[k])])
    order = list(present)
    return {**{f"ticks_without_{kind}": len(ticks) for kind, ticks in lacks.items()},
            "unmeasured_ticks": len(lacking),
            "ranges": [[a, b, ",".join(kind for kind in order if kind in kinds)] for a, b, kinds in ranges]}


def unmeasured_mask(trace: Trace) -> np.ndarray:
    """True at the ticks ``meta["gaps"]`` lists as unmeasured (none for a trace without gaps)."""
    mask = np.zeros(len(trace), bool)
    for first, last, _kinds in trace.meta.get("gaps", {}).get("ranges", ()):
        mask[first:last + 1] = True
    return mask


def metrics_of(trace: Trace):
    """The paper's metrics of a rebuilt run over its measured ticks (:func:`unmeasured_mask` left out)."""
    learned = trace.meta["method"] != "baseline"
    return measured_metrics(trace, float(trace.meta.get("transient_end_s", 22.3)), learned=learned,
                            unmeasured=unmeasured_mask(trace))
