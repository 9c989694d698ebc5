"""The distributed control loop beside the raw floor of the same topology, measured in the same run.

``--mode peer`` (the default: the topology ``softsmith up`` runs, ``deploy.stack``) links the hot path's
processes peer to peer beside a router; ``--mode client`` makes every process a client of the router
(``softsmith up --hot-path router``). Every process of a figure and of its floor gets the same session (the
stack's ``SOFTSMITH_ZENOH_*``, transport settings included), so a ratio compares work, not topologies.

1. **Latency** in real time. A router and the controller (+ predictor) run as subprocesses; this process plays
   the sim: every 20 ms it publishes ``servos/applied`` of tick k-1 and ``tracker/pose`` of tick k and waits for
   ``servos/command`` of tick k. **Pose published -> command published**: the command's ``stamp_ns`` (taken by
   the controller just before it publishes) minus the pose's (taken here just before publishing), one host
   clock; and pose published -> command received back here (one more transit and this process's wake-up).
   Paths: the controller + the learned predictor (pose -> predictor -> correction -> controller -> command),
   the controller alone, and the echo service (``bench/echo_service.py``: the services' serve loop, decode and
   encode, no algorithm). Their floors: the **two raw relays** (``bench/raw_relay.py``: plain Zenoh,
   re-publishing from the subscriber callback) - the predictor path's two hops with no work - and one raw relay,
   the one hop of the controller alone and the echo.
2. **Lockstep**: ``softsmith up --lockstep --no-viz`` (ldn3, medium gain, 20 s of protocol) in ticks per second
   of run wall time, beside its floor, the **raw three-process ring** (this process -> relay -> relay -> this
   process, ``--ring-trips`` round trips back to back: one lockstep tick's three hops with no work), and beside
   the in-process loop of the same config (no bus at all).

Every figure is printed with its floor and the ratio. Targets (docs/architecture.md, "Speed"): the predictor
path's median <= 1.3x the two-relay floor and its p99 <= 2 ms; lockstep >= 0.8x the ring's rate.

    python -m bench loop [--mode peer|client] [--ticks 1000] [--ring-trips 500] [--lockstep-s 20] [--ros2]

``--ros2``: the ROS 2 bridge (``softsmith ros2``) beside the controller paths and in the lockstep run - it
subscribes to the pose, the command, the applied goals, the correction and the controller's state - so the hot
path's latency with and without it compare run against run (the floors stay floors: no bridge beside them), and
the bridge's own cost: its process's CPU time (user + system, ``/proc/<pid>/stat``) over the ticks, per tick.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from common import messages as msg
from common.bus import BusConfig
from common.bus.zenoh_bus import ZenohBus
from common.topics import Topics
from core.plant.arm import Arm
from core.run.closed_loop import run_experiment
from core.run.config import load_run_config
from deploy.stack import Stack, free_port, wait_port

MODES = ("peer", "client")
#: the real-time ticks of the first second, while the routes settle, are left out of every figure
WARMUP_TICKS = 50
ALIVE_TIMEOUT_S = 90.0  # the first start compiles the numba kernels
RAW_KEYS = ("bench/raw/pose", "bench/raw/correction", "bench/raw/command")


@contextmanager
def loop_stack(mode: str, roles: tuple[str, ...], env: dict[str, str] | None = None
               ) -> Iterator[tuple[Stack, ZenohBus]]:
    """A router on a free loopback port, its run folder temporary, and this process's session: with ``mode``
    "peer", ``roles`` (this process first, as the sim of the loop) are the stack's peers; with "client" every
    process is a client of the router. ``env`` goes to every child. Every child is stopped on the way out."""
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        stack = Stack(Path(tmp), port, "bench", peers=roles if mode == "peer" else ())
        stack.env.update(env or {})
        try:
            stack.start_router()
            assert wait_port(port, 20), "the router did not start"
            config = (BusConfig.from_env(environ={**stack.env, **stack.peer_env(roles[0])}) if mode == "peer"
                      else stack.bus_config())
            with ZenohBus(config) as bus:
                yield stack, bus
        finally:
            stack.stop()


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (s), from ``/proc/<pid>/stat`` (fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _service_latency(mode: str, path: str, n_ticks: int, env: dict[str, str] | None = None,
                     pose_ns_out: list[int] | None = None, ros2_cpu_out: list[float] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(pose published -> command published, pose published -> command received) in ms over the real-time ticks
    for ``path``: "predictor" (controller + predictor), "controller" (controller alone) or "echo"; NaN where no
    command came. ``env`` goes to the services; ``pose_ns_out`` gets each tick's pose stamp (time.time_ns just
    before its put); with ``ros2_cpu_out`` the ROS 2 bridge runs beside the services (a client of the router, as
    ``up`` starts it) and its CPU time per tick (ms) is appended there."""
    config = load_run_config()
    names = {"echo": ("echo",), "controller": ("controller",), "predictor": ("predictor", "controller")}[path]
    with loop_stack(mode, ("sim", *names), env) as (stack, bus):
        ctl = ["controller", "--robot", "bench", "--gain", "medium"]
        if path == "echo":
            stack.start("echo", ["--robot", "bench"], module="bench.echo_service")
        elif path == "predictor":
            stack.start("predictor", ["predictor", "--robot", "bench", "--method", "ldn3"])
            stack.start("controller", ctl)
        else:
            stack.start("controller", [*ctl, "--method", "baseline"])
        alive = list(names)
        if ros2_cpu_out is not None:
            stack.start("ros2", ["ros2", "--robot", "bench"])
            alive.append("ros2")
        topics = Topics("bench")
        assert bus.wait_alive([topics.alive(n) for n in alive], ALIVE_TIMEOUT_S), "services did not come up"
        bridge_pid = stack.child("ros2").proc.pid if ros2_cpu_out is not None else None
        cpu0 = _cpu_s(bridge_pid) if bridge_pid is not None else 0.0
        commands = bus.queue(topics.servo_command, 4096)
        pose_pub = bus.publisher(topics.pose, express=True)
        applied_pub = bus.publisher(topics.servo_applied, express=True)
        arm = Arm(config.arm, seed=0)
        x = arm.reset()
        lat = np.full(n_ticks, np.nan)
        published = np.full(n_ticks, np.nan)
        u = arm.initial_command_rad
        next_t = time.monotonic()
        for k in range(n_ticks):
            next_t += 0.02
            if k > 0:
                applied_pub.put(msg.encode(msg.ServoApplied(k - 1, time.time_ns(), goal_rad=u)))
            t0 = time.perf_counter()
            pose_ns = time.time_ns()
            pose_pub.put(msg.encode(msg.Pose.from_vector(k, pose_ns, x)))
            if pose_ns_out is not None:
                pose_ns_out.append(pose_ns)
            got = None
            while got is None and time.perf_counter() - t0 < 0.019:
                for _key, p in commands.wait(0.019 - (time.perf_counter() - t0)):
                    m = msg.decode(p, msg.ServoCommand)
                    if m.tick == k:
                        got = m
            if got is not None:
                lat[k] = time.perf_counter() - t0
                published[k] = (got.stamp_ns - pose_ns) / 1e9
                u = got.goal_rad
            x = arm.step(u).pose
            time.sleep(max(0.0, next_t - time.monotonic()))
        if bridge_pid is not None:
            time.sleep(0.05)  # the bridge drains every 5 ms: what the last ticks sent is counted once it has passed
            ros2_cpu_out.append((_cpu_s(bridge_pid) - cpu0) / n_ticks * 1e3)
    return published[WARMUP_TICKS:] * 1e3, lat[WARMUP_TICKS:] * 1e3


@contextmanager
def raw_relays(mode: str, hops: int) -> Iterator[tuple[ZenohBus, str]]:
    """``hops`` raw relays in a row (RAW_KEYS[0] -> ... -> RAW_KEYS[hops]), this process's session and the key
    the last one publishes, once samples go all the way round."""
    relays = tuple(f"relay{i + 1}" for i in range(hops))
    with loop_stack(mode, ("sim", *relays)) as (stack, bus):
        for i, name in enumerate(relays):
            stack.start(name, ["--in", RAW_KEYS[i], "--out", RAW_KEYS[i + 1]], module="bench.raw_relay")
        out = RAW_KEYS[hops]
        replies = bus.queue(out, 4096)
        pub = bus.publisher(RAW_KEYS[0], express=True)
        assert bus.wait_alive([f"{RAW_KEYS[i + 1]}/alive" for i in range(hops)], ALIVE_TIMEOUT_S), "relays not up"
        deadline = time.monotonic() + 60
        while not replies.wait(0.1):  # the relays are up and their routes settled
            assert time.monotonic() < deadline, "raw relays did not answer"
            pub.put(struct.pack("<q", 0))
        time.sleep(0.2)
        replies.drain()
        replies.close()
        yield bus, out


def _raw_latency(mode: str, hops: int, n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """The latency measurement of :func:`_service_latency` through ``hops`` raw relays: the floor of that many
    service hops (published -> the last relay's publish stamp, and -> received here), ms."""
    with raw_relays(mode, hops) as (bus, out):
        replies = bus.queue(out, 4096)
        pub = bus.publisher(RAW_KEYS[0], express=True)
        lat = np.full(n_ticks, np.nan)
        published = np.full(n_ticks, np.nan)
        next_t = time.monotonic()
        for k in range(n_ticks):
            next_t += 0.02
            t0 = time.perf_counter()
            pose_ns = time.time_ns()
            pub.put(struct.pack("<q", pose_ns))
            for _key, payload in replies.wait(0.019):
                sent_ns, *_stamps, out_ns = struct.unpack(f"<{hops + 1}q", payload)
                if sent_ns == pose_ns:
                    lat[k] = time.perf_counter() - t0
                    published[k] = (out_ns - pose_ns) / 1e9
            time.sleep(max(0.0, next_t - time.monotonic()))
    return published[WARMUP_TICKS:] * 1e3, lat[WARMUP_TICKS:] * 1e3


def _raw_ring(mode: str, trips: int) -> tuple[float, float]:
    """The three-process ring: ``trips`` round trips through two raw relays, each sent as soon as the last came
    back (a lockstep tick with no work). (median round trip in ms, round trips per second)."""
    with raw_relays(mode, 2) as (bus, out):
        replies = bus.queue(out, 4096)
        pub = bus.publisher(RAW_KEYS[0], express=True)
        rtt = []
        start = time.perf_counter()
        for k in range(trips):
            t0 = time.perf_counter()
            pub.put(struct.pack("<q", k))
            while True:
                got = replies.wait(1.0)
                if not got:  # lost (DROP, or routes still settling): sent again
                    pub.put(struct.pack("<q", k))
                    continue
                if any(struct.unpack_from("<q", p)[0] == k for _key, p in got):
                    break
            rtt.append(time.perf_counter() - t0)
        wall_s = time.perf_counter() - start
    return float(np.median(rtt) * 1e3), trips / wall_s


def _lockstep_rate(mode: str, duration_s: float, ros2: bool = False) -> tuple[float, float]:
    """(``softsmith up --lockstep`` ticks/s, the in-process loop's ticks/s) for ldn3 at medium gain."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "deploy.cli", "up", "--method", "ldn3", "--gain", "medium", "--lockstep",
               "--duration", str(duration_s), "--no-viz", "--hot-path", "peer" if mode == "peer" else "router",
               "--out", tmp, "--json", *(["--ros2"] if ros2 else [])]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=True)
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
    config = load_run_config([], [f"protocol.duration_s={duration_s}"])
    res = run_experiment(config, method="ldn3", gain="medium", seed=0)
    return summary["realtime"]["ticks_per_s"], len(res.trace) / res.wall_s


def _stats(lat: np.ndarray) -> tuple[float, float, int]:
    ok = lat[np.isfinite(lat)]
    return float(np.median(ok)), float(np.percentile(ok, 99)), int(np.sum(~np.isfinite(lat)))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench loop", description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="peer",
                        help="peer (softsmith up's topology, the default) or client (every process through the router)")
    parser.add_argument("--ticks", type=int, default=1000, help="real-time ticks per latency figure (default 1000)")
    parser.add_argument("--ring-trips", type=int, default=500, help="round trips of the raw ring (default 500)")
    parser.add_argument("--lockstep-s", type=float, default=20.0, help="protocol seconds of the lockstep run")
    parser.add_argument("--ros2", action="store_true",
                        help="the ROS 2 bridge beside the controller paths and in the lockstep run: the hot path's "
                        "latency with it, and its CPU per tick")
    args = parser.parse_args([] if argv is None else argv)

    figures = {}
    bridge_cpu: dict[str, list[float]] = {"controller alone": [], "controller + predictor": []}
    cpu = (lambda name: bridge_cpu[name]) if args.ros2 else (lambda name: None)
    for name, measure in (("two raw relays", lambda: _raw_latency(args.mode, 2, args.ticks)),
                          ("one raw relay", lambda: _raw_latency(args.mode, 1, args.ticks)),
                          ("echo service", lambda: _service_latency(args.mode, "echo", args.ticks)),
                          ("controller alone", lambda: _service_latency(args.mode, "controller", args.ticks,
                                                                        ros2_cpu_out=cpu("controller alone"))),
                          ("controller + predictor", lambda: _service_latency(
                              args.mode, "predictor", args.ticks, ros2_cpu_out=cpu("controller + predictor")))):
        published, received = measure()
        figures[name] = (_stats(published), _stats(received))
    floors = {"controller + predictor": "two raw relays", "controller alone": "one raw relay",
              "echo service": "one raw relay", "two raw relays": "two raw relays", "one raw relay": "one raw relay"}
    print(f"pose -> command over {args.ticks - WARMUP_TICKS} real-time ticks, {args.mode} mode "
          f"(loopback; each figure beside its raw floor, measured in this run):")
    for title, col in (("pose published -> command published", 0), ("pose published -> command received", 1)):
        print(f" {title}:")
        for name, fig in figures.items():
            (med, p99, missed), floor = fig[col], figures[floors[name]][col]
            print(f"  {name:<24} median {med:6.3f} ms ({med / floor[0]:4.2f}x {floors[name]})   "
                  f"p99 {p99:6.3f} ms ({p99 / floor[1]:4.2f}x)   missed {missed}")
    med, p99, _ = figures["controller + predictor"][0]
    print(f"  target (controller + predictor, published -> published): median <= 1.3x the two-relay floor "
          f"(now {med / figures['two raw relays'][0][0]:.2f}x), p99 <= 2 ms (now {p99:.3f} ms)")
    for name, values in bridge_cpu.items():
        for ms in values:
            print(f"ROS 2 bridge beside the {name}: {ms:.3f} ms CPU per tick (user + system, {ms / 20 * 100:.1f} % of "
                  f"one core at 50 Hz)")
    ring_ms, ring_rate = _raw_ring(args.mode, args.ring_trips)
    dist, inproc = _lockstep_rate(args.mode, args.lockstep_s, args.ros2)
    with_bridge = " with the ROS 2 bridge" if args.ros2 else ""
    print(f"lockstep{with_bridge}, {args.mode} mode: softsmith up --lockstep {dist:.0f} ticks/s; its floor, the raw "
          f"three-process ring: {ring_rate:.0f} round trips/s (median {ring_ms:.3f} ms, {args.ring_trips} trips): "
          f"{dist / ring_rate:.2f}x (target >= 0.8x); in process {inproc:.0f} ticks/s")


if __name__ == "__main__":
    main(sys.argv[1:])
