"""The distributed control loop: pose -> command latency in real time, and the lockstep tick rate.

1. Latency. A router and the controller (+ predictor) run as subprocesses in real time; this process
   plays the robot: every 20 ms it publishes ``servos/applied`` of tick k-1 and ``tracker/pose`` of tick k
   and times the arrival of ``servos/command`` of tick k. Measured three times in the same run: with the
   learned predictor in the loop (pose -> predictor -> correction -> controller -> command), with the
   controller alone (pose -> controller -> command), and, as the baseline, the floor: an echo service
   (``bench/echo_service.py``: the same serve loop, decode and encode, no algorithm) - one service
   hop through the router, which the controller-alone path cannot beat. Median and p99 of each and
   their ratios to the floor.
2. Lockstep rate: ``softsmith up --lockstep --no-viz`` (ldn3, 20 s of protocol) in ticks per second of run
   wall time, beside the in-process loop of the same config (the baseline: no bus at all).
Targets (issue 5): median < 1 ms, p99 < 3 ms, lockstep >= 500 ticks/s.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import messages as msg
from common.bus import BusConfig, ZenohBus
from common.topics import Topics
from experiments.closed_loop import run_experiment
from experiments.config import load_experiment_config
from experiments.launcher import Stack, free_port, wait_port
from services.sim.arm import Arm

N_TICKS = 1000


def _latency(path: str) -> np.ndarray:
    """Pose -> command latencies (ms) over the real-time ticks for ``path``: "predictor" (controller +
    predictor), "controller" (controller alone) or "echo" (the floor)."""
    config = load_experiment_config()
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        stack = Stack(Path(tmp), port, "bench")
        try:
            stack.start("router", ["router", "--listen", stack.endpoint])
            assert wait_port(port, 20)
            ctl = ["controller", "--robot", "bench", "--gain", "medium"]
            if path == "echo":
                names = ["echo"]
                stack.start("echo", ["--robot", "bench"], module="bench.echo_service")
            elif path == "predictor":
                names = ["controller", "predictor"]
                stack.start("predictor", ["predictor", "--robot", "bench", "--method", "ldn3"])
                stack.start("controller", ctl)
            else:
                names = ["controller"]
                stack.start("controller", [*ctl, "--baseline"])
            topics = Topics("bench")
            with ZenohBus(BusConfig(mode="client", connect=(stack.endpoint,))) as bus:
                assert bus.wait_alive([topics.alive(n) for n in names], 90), "services did not come up"
                commands = bus.queue(topics.servo_command, 4096)
                pose_pub = bus.publisher(topics.pose, express=True)
                applied_pub = bus.publisher(topics.servo_applied, express=True)
                arm = Arm(config.arm, seed=0)
                x = arm.reset()
                lat = np.full(N_TICKS, np.nan)
                u = arm.initial_command_rad
                next_t = time.monotonic()
                for k in range(N_TICKS):
                    next_t += 0.02
                    if k > 0:
                        applied_pub.put(msg.encode(msg.ServoApplied(k - 1, time.time_ns(), u)))
                    t0 = time.perf_counter()
                    pose_pub.put(msg.encode(msg.Pose.from_vector(k, time.time_ns(), x)))
                    got = None
                    while got is None and time.perf_counter() - t0 < 0.019:
                        for _key, p in commands.wait(0.019 - (time.perf_counter() - t0)):
                            m = msg.decode(p, msg.ServoCommand)
                            if m.tick == k:
                                got = m
                    if got is not None:
                        lat[k] = time.perf_counter() - t0
                        u = got.goal_rad
                    x = arm.step(u).pose
                    time.sleep(max(0.0, next_t - time.monotonic()))
            return lat[50:] * 1e3  # the first second warms up the routes
        finally:
            stack.stop()


def _lockstep_rate() -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "common.cli", "up", "--method", "ldn3", "--gain", "medium", "--lockstep",
               "--duration", "20", "--no-viz", "--out", tmp, "--json"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True)
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
    config = load_experiment_config([], ["protocol.duration_s=20"])
    res = run_experiment(config, method="ldn3", gain="medium", seed=0)
    return summary["realtime"]["ticks_per_s"], len(res.trace) / res.wall_s


def main() -> None:
    rows = []
    for label, path in (("echo service (floor, baseline)", "echo"), ("controller alone", "controller"),
                        ("controller + predictor", "predictor")):
        lat = _latency(path)
        ok = lat[np.isfinite(lat)]
        rows.append((label, np.median(ok), np.percentile(ok, 99), int(np.sum(~np.isfinite(lat)))))
    print(f"pose -> command latency over {N_TICKS - 50} real-time ticks (loopback, Python router):")
    floor_med, floor_p99 = rows[0][1], rows[0][2]
    for label, med, p99, missed in rows:
        print(f"  {label:<32} median {med:6.3f} ms ({med / floor_med:4.2f}x floor)   "
              f"p99 {p99:6.3f} ms ({p99 / floor_p99:4.2f}x floor)   missed {missed}")
    print("  targets (controller + predictor): median < 1 ms, p99 < 3 ms")
    dist, inproc = _lockstep_rate()
    print(f"lockstep rate: distributed {dist:.0f} ticks/s vs in-process {inproc:.0f} ticks/s "
          f"(ratio {dist / inproc:.2f}; target >= 500 ticks/s = 10x real time)")


if __name__ == "__main__":
    main()
