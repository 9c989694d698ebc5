"""``softsmith up`` through a router that goes away: killed (``kill -9``; the supervisor starts a new one) and
stopped for 2 s (``SIGSTOP`` / ``SIGCONT``: a network blip - the links stay up, nothing is routed). End to end,
real time, the emulated devices on ptys, 25 s of the protocol (ldn3, medium gain, seed 5), the fault at tick 400.

What must hold, from the run's own files:

- the recording has every sample each service published: per stream, the samples in ``run.mcap`` are the
  publishers' own counters (tracker, servos, predictor, controller: their final status in ``services.json``;
  ``tests/run_files.py``),
  whatever the outage kept from the recorder - the advanced subscriber fetched it again from the publishers'
  caches (``recording.recovered``), and nothing is lost for good (``recording.unrecovered`` empty);
- the metrics are there (the stable phase's error of the measured ticks), the run is complete, and the ticks
  without a command are counted - by the trace (``run.gaps``) and read again here from ``run.mcap`` itself, which
  must agree; for the kill, the router's outage carries its own count. How many there are depends on the
  topology of the hot path (through the router or not): it is printed, not bounded.
"""

from __future__ import annotations

import signal
import time

import pytest
from launch import WatchedRun
from run_files import lost_from_the_recording, recorded

pytestmark = pytest.mark.faults

DURATION_S = 25.0
FAULT_TICK = 400
BLIP_S = 2.0


@pytest.fixture
def run_protocol(watched_up):
    """``run_protocol()``: the protocol's run (ldn3, medium gain, seed 5) through ``up``, watched."""
    def start(*extra: str) -> WatchedRun:
        return watched_up(DURATION_S, "--method", "ldn3", "--gain", "medium", "--seed", "5", *extra)

    return start


def check_recording_and_metrics(run: WatchedRun, code: int, summary: dict) -> dict:
    """The assertions both faults share (module docstring); returns the numbers to print."""
    assert code == 0, run.err()[-3000:]
    r = summary["run"]
    assert r["complete"] and r["reason"] == "", r
    assert summary["recording"]["unrecovered"] == {} and summary["recording"]["gaps"] == []
    assert summary["recording"]["write_error"] == "" and summary["recording"]["unwritten"] == {}
    _per_key, pose_ticks, command_ticks = recorded(run.run_dir)
    assert lost_from_the_recording(run.run_dir) == {}  # every sample published is in the recording ...
    assert pose_ticks == list(range(len(pose_ticks)))  # ... once, in order
    assert summary["tracking_rms_mm"]["stable"] is not None and summary["modelling_rms_mm"]["stable"] is not None
    gaps = r["gaps"]
    n = r["measured_ticks"]
    without = [k for k in range(n) if k not in command_ticks]
    assert gaps["ticks_without_command"] == len(without)  # the trace's count is the recording's
    return {"without_command": len(without), "unmeasured": gaps["unmeasured_ticks"], "ranges": gaps["ranges"],
            "recovered": summary["recording"]["recovered"], "stable_mm": summary["tracking_rms_mm"]["stable"]}


def test_the_router_killed_mid_run_loses_nothing_from_the_recording(run_protocol):
    run = run_protocol()
    run.wait_tick(FAULT_TICK)
    killed = run.kill("router")
    code, summary, services = run.finish()
    numbers = check_recording_and_metrics(run, code, summary)
    assert summary["supervision"]["restarts"]["router"] == 1
    (outage,) = [o for o in summary["supervision"]["outages"] if o["service"] == "router"]
    assert outage["exit_code"] == -9 and outage["alive_at_s"] is not None
    assert services["router"]["processes"][0]["pid"] == killed
    # the outage cut the recorder off the tracker: its poses of that time came from the tracker's cache
    assert numbers["recovered"].get("pose", 0) > 0
    assert outage["ticks_without_command"] <= numbers["without_command"]
    print(f"\nrouter killed at tick {outage['tick']}: down {outage['downtime_s']:.2f} s, "
          f"{outage['ticks_without_command']} ticks without a command in the outage "
          f"({numbers['without_command']} in the run: {numbers['ranges']}); recovered {numbers['recovered']}, "
          f"unrecovered 0; stable tracking {numbers['stable_mm']:.2f} mm of the measured ticks")


def test_a_router_stopped_for_2_s_loses_nothing_from_the_recording(run_protocol):
    run = run_protocol()
    run.wait_tick(FAULT_TICK)
    run.kill("router", signal.SIGSTOP)
    try:
        time.sleep(BLIP_S)  # the blip itself
    finally:
        run.kill("router", signal.SIGCONT)
    code, summary, services = run.finish()
    numbers = check_recording_and_metrics(run, code, summary)
    assert summary["supervision"]["restarts"]["router"] == 0  # stopped, not dead: nothing to restart
    print(f"\nrouter stopped for {BLIP_S:g} s at tick ~{FAULT_TICK}: {numbers['without_command']} ticks without a "
          f"command ({numbers['ranges']}); recovered {numbers['recovered']}, unrecovered 0; stable tracking "
          f"{numbers['stable_mm']:.2f} mm of the measured ticks")
