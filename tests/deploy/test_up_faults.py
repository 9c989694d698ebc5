"""``softsmith up`` through faults, end to end: subprocesses, real time, the emulated devices on ptys (the
deployment shape), 25 s of the protocol (ldn3, medium gain, seed 4), a fault injected at tick 400 (~8 s).

- the predictor killed: the run completes (exit 0) with one restart from the snapshot, the ticks run on the
  fallback counted, the stable-phase error reported;
- the controller killed: the servos' watchdog holds (and parks), the restarted controller resumes, exit 0;
- a predictor that crashes at start every time: the run is stopped, exit 3, the message names it;
- the emulated Aurora unplugged for 2 s: the tracker reopens, the run completes, the gap is counted - by the
  launcher from the recorded frame numbers and by the tracker from its own, which must agree;
- the Aurora unplugged for good: the run cannot finish, exit 3, and says why;
- the router killed: with the hot path linked peer to peer (``up``'s default) the loop keeps commanding while
  the supervisor starts a new router; with every service a client of the router (``--hot-path router``) it
  cannot (the contrast that shows the count counts).

The test watches the run on its bus (a client of the run's router, found in ``services.json``, which ``up``
writes while the run goes) and kills by the pid ``services.json`` gives. Assertions are on what the run
reports and on the processes, not on timings (the fault-time latencies are asserted in test_faults.py).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from launch import WatchedRun

from common import messages as msg
from common.topics import Topics
from deploy.launcher import EXIT_INCOMPLETE
from services.recorder.mcap_io import read_mcap

pytestmark = pytest.mark.faults

DURATION_S = 25.0
N_TICKS = int(DURATION_S / 0.02)
FAULT_TICK = 400
TOPICS = Topics("sim0")


@pytest.fixture
def run_protocol(watched_up):
    """``run_protocol(*extra, duration_s=...)``: the protocol's run (ldn3, medium gain, seed 4) through ``up``,
    watched (:class:`launch.WatchedRun`)."""
    def start(*extra: str, duration_s: float = DURATION_S) -> WatchedRun:
        return watched_up(duration_s, "--method", "ldn3", "--gain", "medium", "--seed", "4", *extra)

    return start


def supervision_events(run_dir: Path) -> list[msg.SupervisionEvent]:
    return [msg.decode(p, msg.SupervisionEvent) for k, _t, p in read_mcap(run_dir / "run.mcap")
            if k == TOPICS.supervision]


def outage_of(summary: dict, name: str) -> dict:
    (o,) = [o for o in summary["supervision"]["outages"] if o["service"] == name]
    return o


def test_predictor_killed_mid_run_restarts_from_its_snapshot_and_the_run_completes(run_protocol):
    # 30 s, not 25: the stable phase starts at 22.3 s of the tracker's ticks, and a loaded machine makes the
    # tracker skip frames (each one a tick less); 7.7 s of stable phase leave room for 385 of them
    run = run_protocol(duration_s=30.0)
    run.wait_tick(FAULT_TICK)
    killed = run.kill("predictor")
    code, summary, services = run.finish()
    assert code == 0, run.err()[-3000:]
    assert summary["run"]["complete"] and summary["run"]["reason"] == ""
    assert summary["supervision"]["restarts"] == {**{n: 0 for n in services}, "predictor": 1}
    o = outage_of(summary, "predictor")
    assert o["exit_code"] == -9 and o["tick"] >= FAULT_TICK - 1 and o["alive_at_s"] is not None
    # the controller ran the baseline law (or a recent correction) from the kill until fresh corrections came back
    assert o["fallback_ticks"] > 0 and o["fallback_ticks"] == summary["supervision"]["fallback_ticks"]
    modes = summary["realtime"]["correction_modes"]
    assert modes["stale"] + modes["none"] >= o["fallback_ticks"]  # the recording has those ticks too
    assert summary["tracking_rms_mm"]["stable"] is not None and summary["modelling_rms_mm"]["stable"] is not None
    pred = services["predictor"]
    assert [p["exit_code"] for p in pred["processes"]] == [-9, 0] and pred["processes"][0]["pid"] == killed
    assert pred["status"]["snapshot"]["loaded"]["dictionary_size"] > 0  # resumed, not relearned from zero
    events = [(e.service, e.event) for e in supervision_events(run.run_dir)]
    assert events == [("predictor", "exited"), ("predictor", "restarted"), ("predictor", "alive")]
    print(f"\npredictor killed at tick {o['tick']}: down {o['downtime_s']:.2f} s, {o['fallback_ticks']} ticks on "
          f"the fallback, {o['ticks_without_command']} without a command; stable tracking "
          f"{summary['tracking_rms_mm']['stable']:.2f} mm; {summary['run']['lost_ticks']} ticks without a pose")


def test_controller_killed_mid_run_the_watchdog_holds_and_the_restarted_controller_resumes(run_protocol):
    run = run_protocol()
    run.wait_tick(FAULT_TICK)
    run.kill("controller")
    code, summary, services = run.finish()
    assert code == 0, run.err()[-3000:]
    assert summary["run"]["complete"]
    assert summary["supervision"]["restarts"]["controller"] == 1
    o = outage_of(summary, "controller")
    # no command while it was down: at least the watchdog's 0.1 s (5 ticks) went by on the servos' watchdog
    assert o["ticks_without_command"] >= 5
    servos = services["servos"]["status"]
    assert servos["counters"]["watchdog_writes"] >= 1  # the watchdog wrote goals (hold, then safe pose)
    ctl = services["controller"]["status"]
    # the new one commanded to the end: its last tick is the tracker's last of the run (ticks count the poses)
    assert ctl["last_tick"] >= summary["run"]["measured_ticks"] - 1 and sum(ctl["modes"].values()) > 0
    assert "--run-origin" in services["controller"]["processes"][1]["argv"]
    print(f"\ncontroller killed at tick {o['tick']}: down {o['downtime_s']:.2f} s, {o['ticks_without_command']} "
          f"ticks without a command, {servos['counters']['watchdog_writes']} watchdog writes; stable tracking "
          f"{summary['tracking_rms_mm']['stable']}")


def test_a_predictor_that_crashes_at_start_every_time_stops_the_run_naming_it(run_protocol):
    run = run_protocol()
    killed: set[int] = set()

    def crash_each_start() -> bool:
        p = run.services().get("predictor")
        if p and p["exit_code"] is None and p["pid"] not in killed:
            killed.add(p["pid"])
            try:
                os.kill(p["pid"], signal.SIGKILL)
            except ProcessLookupError:
                pass
        return run.ended()

    run._wait(crash_each_start, "the end", until_exit=True)
    code, summary, services = run.finish()
    assert code == EXIT_INCOMPLETE
    assert not summary["run"]["complete"]
    assert summary["supervision"]["stopped_by"]["service"] == "predictor"
    assert "predictor keeps exiting: 4 exits within 60 s" in summary["run"]["reason"]
    assert "predictor keeps exiting" in run.err()
    assert len(services["predictor"]["processes"]) == 4 and len(killed) == 4  # 3 restarts, then no more
    assert all(s["exit_code"] is not None for s in services.values())  # nothing left running


def test_tracker_unplugged_for_2_s_reopens_and_the_gap_is_counted(run_protocol):
    run = run_protocol("--fault-injection")
    run.wait_tick(FAULT_TICK)
    assert run.configure("sim", {"unplug_aurora_s": 2.0})["unplugged"] == ["aurora"]
    code, summary, services = run.finish()
    assert code == 0, run.err()[-3000:]
    tracker = services["tracker"]["status"]
    assert tracker["counters"]["losses"] == 1 and tracker["counters"]["opens"] == 2 and tracker["connected"]
    r = summary["run"]
    assert r["complete"]
    # two accounts of the gap: the run ticks without a pose in the recording are the frames the tracker never
    # published between its first and last pose of the run, and those before the first and after the last
    edges = r["first_pose_tick"] + (N_TICKS - 1 - r["last_pose_tick"])
    assert r["lost_ticks"] == tracker["counters"]["skipped_frames"] + edges
    assert r["lost_ticks"] >= 2.0 / 0.02  # the device was away for 2 s: at least that many ticks unmeasured
    assert r["measured_ticks"] == r["pose_ticks"] == N_TICKS - r["lost_ticks"]
    assert tracker["down_s"] >= 2.0
    print(f"\nAurora unplugged for 2 s: tracker down {tracker['down_s']:.2f} s, {r['lost_ticks']} ticks without a pose "
          f"({tracker['counters']['skipped_frames']} frames skipped)")


def test_tracker_gone_for_good_the_run_cannot_finish_and_says_why(run_protocol):
    run = run_protocol("--fault-injection")
    run.wait_tick(FAULT_TICK)
    unplugged_at = run.configure("sim", {"unplug_aurora_s": 3600.0})["tick"]
    code, summary, services = run.finish()
    assert code == EXIT_INCOMPLETE
    r = summary["run"]
    assert not r["complete"] and r["measured_ticks"] < N_TICKS
    assert r["reason"].startswith(f"the pose stream ended at tick {r['last_pose_tick']} of {N_TICKS} (tracker: "
                                  "device not open")
    assert FAULT_TICK <= r["last_pose_tick"] <= unplugged_at  # no pose measured after the unplug
    assert "INCOMPLETE" in run.err()
    assert services["tracker"]["status"]["counters"]["losses"] == 1


@pytest.mark.parametrize("hot_path", ["peer", "router"])
def test_the_loop_keeps_commanding_while_the_router_restarts(run_protocol, hot_path):
    """``kill -9`` of the router (its pid from ``services.json``) at tick 400; the supervisor restarts it. The
    ticks without a command are counted by the loop's own services (their final status in ``services.json``): the
    poses the tracker published that the servos got no command for - the controller's unanswered poses plus the
    commands lost on the way. Peer to peer the loop never passes through the router, so the outage costs it next
    to nothing; through the router every tick of the outage goes without a command. (The recording's side of the
    outage - what the recorder, a client of the router, missed - is not looked at here.)"""
    run = run_protocol("--hot-path", hot_path)
    run.wait_tick(FAULT_TICK)
    killed = run.kill("router")
    _code, summary, services = run.finish()
    assert summary["supervision"]["restarts"]["router"] == 1
    (outage,) = [o for o in summary["supervision"]["outages"] if o["service"] == "router"]
    assert outage["exit_code"] == -9 and outage["alive_at_s"] is not None
    assert services["router"]["processes"][0]["pid"] == killed
    ctl = services["controller"]["status"]
    poses = services["tracker"]["status"]["counters"]["published"]
    commanded = ctl["published"][TOPICS.servo_command]
    received = services["servos"]["status"]["counters"]["commands"]
    # every pose the controller got no command out for lies in one of its unanswered ranges
    assert poses >= N_TICKS * 0.9 and received <= commanded <= poses
    assert ctl["unanswered"]["ticks"] == ctl["last_tick"] + 1 - commanded
    # the outage: from the last tick commanded before the kill (as the launcher saw it) for as long as the
    # router was down, and a second more for everything to settle
    outage_ticks = round(outage["downtime_s"] / 0.02)
    window = range(outage["tick"] + 1, outage["tick"] + 1 + outage_ticks + 50)
    in_outage = sum(1 for a, b in ctl["unanswered"]["ranges"] for k in range(a, b + 1) if k in window)
    if hot_path == "peer":
        assert in_outage <= outage_ticks / 4, (in_outage, outage_ticks, ctl["unanswered"])
    else:
        assert in_outage >= outage_ticks / 2, (in_outage, outage_ticks, ctl["unanswered"])
    print(f"\nrouter killed at tick {outage['tick']} ({hot_path} links): down {outage['downtime_s']:.2f} s "
          f"({outage_ticks} ticks); {in_outage} ticks without a command in the outage and the second after it; in "
          f"the whole run {poses - received} ({ctl['unanswered']['ticks']} poses unanswered, {commanded - received} "
          f"commands lost on the way); servos watchdog writes "
          f"{services['servos']['status']['counters']['watchdog_writes']}, sim late commands "
          f"{services['sim']['status']['late_commands']}")
