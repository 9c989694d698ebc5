"""A real-time run rebuilt through its gaps (``core.run.bus_trace`` with ``allow_gaps``): ticks without a pose,
a command or a controller state are marked, counted, listed as ranges, and left out of every RMS.

Oracle: a synthetic run whose tracking error is known per tick - 1 mm on the measured ticks, 1 m on the ticks
that lack something (so a single unmeasured tick in an RMS would show) - and the RMS computed here directly over
the measured ticks.
"""

from __future__ import annotations

import numpy as np
import pytest

from common import messages as msg
from common.topics import Topics
from core.run.bus_trace import gaps_of, metrics_of, trace_from_messages, unmeasured_mask
from core.run.metrics import run_metrics

T = Topics("gaps0")
N = 1500  # 30 s: both phases (the transient ends at 22.3 s)
DT = 0.02
D = 7


def reference(k: int) -> np.ndarray:
    a = 2 * np.pi * k / 400
    return np.array([0.05 * np.cos(a), 0.05 * np.sin(a), -0.3, 0.0, 0.0, 0.0])


def error(k: int, unmeasured: bool) -> np.ndarray:
    size = 1.0 if unmeasured else 1e-3
    return np.array([size * np.cos(k), size * np.sin(k), 0, 0, 0, 0])


def run_messages(no_pose: set[int], no_command: set[int], no_state: set[int]) -> list[tuple[str, bytes]]:
    bad = no_pose | no_command | no_state
    items = []
    for k in range(N):
        x = reference(k) + error(k, k in bad)
        if k not in no_pose:
            items.append((T.pose, msg.encode(msg.Pose.from_vector(k, 0, x))))
        if k not in no_command:
            items.append((T.servo_command, msg.encode(msg.ServoCommand(k, 0, goal_rad=np.full(6, 3.0 + k * 1e-4)))))
        if k not in no_state:
            items.append((T.controller_state, msg.encode(msg.ControllerState(
                k, 0, reference=reference(k), error=np.zeros(6), predicted_pose=x, mode="baseline"))))
    return items


def rebuild(items):
    meta = {"method": "baseline", "gain": "low", "seed": 0, "transient_end_s": 22.3}
    return trace_from_messages(items, topics=T, meta=meta, horizon_ticks=D, dt_s=DT, allow_gaps=True, max_ticks=N)


def test_a_run_with_gaps_is_rebuilt_marked_and_measured_over_its_measured_ticks():
    no_pose = set(range(400, 451))  # the recording lost the poses of a router restart (51 ticks)
    no_command = set(range(1200, 1251))  # ... the controller did not answer 51 ticks of the stable phase
    no_state = set(range(1200, 1251)) | {1300}
    tr = rebuild(run_messages(no_pose, no_command, no_state))
    assert len(tr) == N
    gaps = tr.meta["gaps"]
    assert gaps == {"ticks_without_pose": 51, "ticks_without_command": 51, "ticks_without_state": 52,
                    "unmeasured_ticks": 103,
                    "ranges": [[400, 450, "pose"], [1200, 1250, "command,state"], [1300, 1300, "state"]]}
    assert tr.meta["unanswered_ticks"] == 103
    assert np.isnan(tr.pose[400:451]).all() and np.isfinite(tr.pose[451]).all()
    assert np.isnan(tr.reference[1200:1251]).all() and np.isnan(tr.reference[1300]).all()
    # a tick the controller did not answer holds the previous command, as the servos did
    np.testing.assert_array_equal(tr.command_rad[1200:1251], np.tile(tr.command_rad[1199], (51, 1)))
    bad = unmeasured_mask(tr)
    assert bad.sum() == 103 and bad[sorted(no_pose | no_command | no_state)].all()
    got = metrics_of(tr)
    t = np.arange(N) * DT
    for phase, rows in (("transient", t < 22.3 - 1e-9), ("stable", t >= 22.3 - 1e-9)):
        measured = rows & ~bad
        e = (tr.pose - tr.reference)[measured, :2]
        assert got.tracking_rms_mm[phase] == pytest.approx(np.sqrt(np.mean(np.sum(e ** 2, axis=1))) * 1e3,
                                                           rel=1e-12)
        assert got.tracking_rms_mm[phase] == pytest.approx(1.0, rel=1e-9)  # 1 mm: no 1 m tick got in
        target = tr.target[measured, :2]
        target = target[np.all(np.isfinite(target), axis=1)]
        assert got.no_pred_rms_mm[phase] == pytest.approx(np.sqrt(np.mean(np.sum(target ** 2, axis=1))) * 1e3,
                                                          rel=1e-12)


def test_a_run_without_gaps_is_measured_as_before():
    tr = rebuild(run_messages(set(), set(), set()))
    assert tr.meta["gaps"]["unmeasured_ticks"] == 0 and tr.meta["gaps"]["ranges"] == []
    assert metrics_of(tr) == run_metrics(tr, 22.3, learned=False)


def test_gap_ranges_merge_consecutive_ticks_of_any_kind():
    gaps = gaps_of(10, {"pose": {0, 1, 2, 5, 6, 7, 8, 9}, "command": set(range(10)) - {3, 6}, "state": set(range(10))})
    assert gaps == {"ticks_without_pose": 2, "ticks_without_command": 2, "ticks_without_state": 0,
                    "unmeasured_ticks": 3, "ranges": [[3, 4, "pose,command"], [6, 6, "command"]]}


def test_the_loop_latency_is_the_command_stamp_less_the_pose_stamp_per_tick():
    """Command k stamped 1 + (k mod 10) ms after pose k (tick 7's command missing): the per-tick latencies are
    known, so are their median, p99 and maximum."""
    items = []
    for k in range(100):
        x = reference(k)
        items.append((T.pose, msg.encode(msg.Pose.from_vector(k, 10**18 + k * 20_000_000, x))))
        if k != 7:
            stamp = 10**18 + k * 20_000_000 + (1 + k % 10) * 1_000_000
            items.append((T.servo_command, msg.encode(msg.ServoCommand(k, stamp, goal_rad=np.full(6, 3.0)))))
        items.append((T.controller_state, msg.encode(msg.ControllerState(
            k, 0, reference=x, error=np.zeros(6), predicted_pose=x, mode="baseline"))))
    meta = {"method": "baseline", "gain": "low", "seed": 0, "transient_end_s": 22.3}
    tr = trace_from_messages(items, topics=T, meta=meta, horizon_ticks=D, dt_s=DT, allow_gaps=True)
    want = np.array([1 + k % 10 for k in range(100) if k != 7], float)
    assert tr.meta["loop_latency_ms"] == {"ticks": 99, "median": float(np.median(want)),
                                          "p99": round(float(np.percentile(want, 99)), 3), "max": 10.0}
