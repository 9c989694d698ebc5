"""``softsmith up``: the whole distributed system on this machine, one run of the protocol.

1. starts a Python Zenoh router on ``tcp/127.0.0.1:PORT`` (a free port unless ``--port``) and the services
   as subprocesses - sim, predictor (not for the baseline), controller, recorder (MCAP), viz (Rerun .rrd) -
   each a client of that router (``SOFTSMITH_ZENOH_CONNECT``), with the same ``--config``/``--set``;
2. waits for every service's liveliness token, then sends ``RunControl("start")``;
3. shows progress from ``controller/state`` until the sim reports the last tick (``RunControl("stop")``);
4. waits until the recorder has written everything, queries each service's status, stops the services
   (SIGINT, then SIGKILL after a timeout) and the router - also on Ctrl-C;
5. writes ``runs/<id>/``: ``run.mcap``, ``run.rrd``, ``trace.npz`` (rebuilt from the recording),
   ``metrics.json``, ``services.json`` (name, pid, command, exit code, final status) and ``logs/``;
   prints the same summary as ``softsmith experiment`` (``--json``: the same object, plus ``realtime``
   counters and ``run_dir``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from common import messages as msg
from common.bus import BusConfig, ZenohBus
from common.errors import BusError, SoftsmithError
from common.topics import Topics
from experiments.bus_trace import metrics_of, trace_from_messages
from experiments.commands import _overrides, add_config_arguments, print_table
from experiments.config import GAIN_CHOICES, METHOD_CHOICES, check_choice, load_experiment_config
from services.recorder.mcap_io import read_mcap

ALIVE_TIMEOUT_S = 90.0  # the first start compiles the numba kernels
STOP_TIMEOUT_S = 10.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    log_path: Path | None = None
    status: dict[str, Any] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "pid": self.proc.pid if self.proc else None,
            "argv": self.argv,
            "exit_code": self.proc.returncode if self.proc else None,
            "log": str(self.log_path) if self.log_path else None,
            "status": self.status,
        }


class Stack:
    """The router and the service subprocesses of one run; ``stop()`` ends them all (idempotent)."""

    def __init__(self, run_dir: Path, port: int, robot: str) -> None:
        self.run_dir = run_dir
        self.port = port
        self.robot = robot
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.children: list[Child] = []
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, SOFTSMITH_ZENOH_CONNECT=self.endpoint, SOFTSMITH_ZENOH_MODE="client",
                        PYTHONUNBUFFERED="1")
        self.env.pop("SOFTSMITH_ZENOH_LISTEN", None)

    def start(self, name: str, args: list[str]) -> Child:
        argv = [sys.executable, "-m", "common.cli", *args]
        child = Child(name, argv, log_path=self.run_dir / "logs" / f"{name}.log")
        with child.log_path.open("wb") as log_file:
            child.proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=self.env,
                                          stdin=subprocess.DEVNULL)
        self.children.append(child)
        return child

    def check_alive(self) -> None:
        for c in self.children:
            if c.proc is not None and c.proc.poll() is not None:
                tail = c.log_path.read_text(errors="replace")[-2000:] if c.log_path else ""
                raise BusError(f"service {c.name} exited with code {c.proc.returncode}; its log ends:\n{tail}")

    def stop(self) -> None:
        # services first (they close their sessions), the router last
        for group in (self.children[1:], self.children[:1]):
            for c in group:
                if c.proc is not None and c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGINT)
            for c in group:
                if c.proc is None:
                    continue
                try:
                    c.proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait(timeout=5)


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--method", default="ldn3", help=f"one of {', '.join(METHOD_CHOICES)}")
    parser.add_argument("--gain", default="medium", help=f"one of {', '.join(GAIN_CHOICES)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=None, metavar="S")
    parser.add_argument("--trajectory", default=None)
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (default: real time at 50 Hz)")
    parser.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--robot", default="sim0")
    parser.add_argument("--no-viz", action="store_true", help="do not start the Rerun viewer service")
    parser.add_argument("--serve-viewer", action="store_true",
                        help="also serve the Rerun web viewer on 127.0.0.1 (the URL is in logs/viz.log)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--compare-baseline", action="store_true",
                        help="also run the baseline of the same config and seed in process and print both")
    add_config_arguments(parser)


def up(args: argparse.Namespace) -> int:
    check_choice("method", args.method, METHOD_CHOICES)
    check_choice("gain", args.gain, GAIN_CHOICES)
    overrides = _overrides(args)
    config = load_experiment_config(args.config, overrides)
    dt_s = config.arm.dt_s
    n_ticks = int(round(config.protocol.duration_s / dt_s))
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{args.method}-{args.gain}-seed{args.seed}"
    run_dir = Path(args.out) / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    port = args.port or free_port()
    topics = Topics(args.robot)
    stack = Stack(run_dir, port, args.robot)
    out = sys.stderr if args.json else sys.stdout
    common_args = ["--robot", args.robot]
    for f in args.config:
        common_args += ["--config", str(f)]
    for o in overrides:
        common_args += ["--set", o]
    clock = ["--lockstep"] if args.lockstep else []
    wall_start = time.monotonic()
    try:
        stack.start("router", ["router", "--listen", stack.endpoint])
        if not wait_port(port, 20.0):
            stack.check_alive()
            raise BusError(f"the router did not open {stack.endpoint}")
        services = ["sim", "controller", "recorder"]
        stack.start("sim", ["sim", *common_args, *clock, "--seed", str(args.seed)])
        ctl_args = ["controller", *common_args, *clock, "--gain", args.gain]
        if args.method == "baseline":
            ctl_args.append("--baseline")
        else:
            stack.start("predictor", ["predictor", *common_args, *clock, "--method", args.method])
            services.append("predictor")
        stack.start("controller", ctl_args)
        stack.start("recorder", ["recorder", *common_args, "--out", str(run_dir / "run.mcap")])
        if not args.no_viz:
            viz_args = ["viz", "--robot", args.robot, "--rrd", str(run_dir / "run.rrd"), "--dt", str(dt_s)]
            if args.serve_viewer:
                viz_args.append("--serve")
            stack.start("viz", viz_args)
            services.append("viz")
        with ZenohBus(BusConfig(mode="client", connect=(stack.endpoint,))) as bus:
            protocol_s = _run_protocol(bus, stack, topics, services, run_id, n_ticks, out)
            statuses = {name: _query_status(bus, topics, name) for name in services}
            _wait_recorder_settled(bus, topics)
            statuses["recorder"] = _query_status(bus, topics, "recorder")
        for c in stack.children:
            c.status = statuses.get(c.name, {})
    except KeyboardInterrupt:
        print("softsmith up: interrupted, stopping the services", file=sys.stderr)
        stack.stop()
        _write_services(run_dir, stack)
        return 130
    except SoftsmithError:
        stack.stop()
        _write_services(run_dir, stack)
        raise
    stack.stop()
    _write_services(run_dir, stack)
    wall_s = time.monotonic() - wall_start
    meta = {"method": args.method, "gain": args.gain, "seed": args.seed, "trajectory": config.trajectory.name,
            "duration_s": config.protocol.duration_s, "dt_s": dt_s, "delay_ticks": config.arm.delay_ticks,
            "transient_end_s": config.protocol.transient_end_s, "clock": "lockstep" if args.lockstep else "real time"}
    items = ((key, payload) for key, _t, payload in read_mcap(run_dir / "run.mcap"))
    trace = trace_from_messages(items, topics=topics, meta=meta, delay_ticks=config.arm.delay_ticks, dt_s=dt_s,
                                allow_gaps=not args.lockstep)
    trace.save(run_dir / "trace.npz")
    metrics = metrics_of(trace)
    sim_status = next((c.status for c in stack.children if c.name == "sim"), {})
    summary = {
        "method": args.method, "gain": args.gain, "seed": args.seed, "trajectory": config.trajectory.name,
        "duration_s": config.protocol.duration_s, **metrics.as_dict(), "wall_s": round(wall_s, 3),
        "realtime": {
            "clock": meta["clock"],
            "ticks": len(trace),
            "protocol_wall_s": round(protocol_s, 3),
            "ticks_per_s": round(len(trace) / protocol_s, 1) if protocol_s > 0 else None,
            "late_commands": sim_status.get("late_commands"),
            "unanswered_ticks": trace.meta["unanswered_ticks"],
            "correction_modes": trace.meta["modes"],
            "recorded_messages": next((c.status.get("messages") for c in stack.children if c.name == "recorder"), None),
        },
        "run_dir": str(run_dir),
    }
    rows = [summary]
    if args.compare_baseline and args.method != "baseline":
        from experiments.closed_loop import run_experiment

        base = run_experiment(config, method="baseline", gain=args.gain, seed=args.seed).summary()
        summary["baseline_in_process"] = base
        rows.insert(0, base)
    (run_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    print_table(rows, file=out)
    if len(rows) == 2:
        for phase in ("transient", "stable"):
            b, m = rows[0]["tracking_rms_mm"][phase], rows[1]["tracking_rms_mm"][phase]
            if b and m is not None:
                print(f"{phase:>9}: {args.method} (distributed) {m:.2f} mm vs baseline (in process) {b:.2f} mm: "
                      f"{100 * (1 - m / b):+.0f} % error reduction", file=out)
    print(f"run folder: {run_dir}  ({meta['clock']}, {len(trace)} ticks, late commands: "
          f"{summary['realtime']['late_commands']}, corrections: {trace.meta['modes']})", file=out)
    if args.json:
        print(json.dumps(summary))
    return 0


def _run_protocol(bus, stack: Stack, topics: Topics, services: list[str], run_id: str, n_ticks: int, out) -> float:
    """Wait for the services, start the run, follow it to the sim's stop; returns the run's wall time (s)."""
    keys = [topics.alive(s) for s in services]
    deadline = time.monotonic() + ALIVE_TIMEOUT_S
    while not bus.wait_alive(keys, timeout_s=1.0):
        stack.check_alive()
        if time.monotonic() > deadline:
            missing = [k for k in keys if not bus.alive(k)]
            raise BusError(f"services not alive after {ALIVE_TIMEOUT_S:.0f} s: {', '.join(missing)}")
    states = bus.latest(topics.controller_state)
    control = bus.queue(topics.run_control, 64)
    start_pub = bus.publisher(topics.run_control)
    bar = tqdm(total=n_ticks, desc="softsmith up", unit="tick", file=out, disable=not out.isatty())
    done = False
    last_start = 0.0
    started = False
    tick = -1
    t_start = None
    try:
        while not done:
            stack.check_alive()
            now = time.monotonic()
            if not started and now - last_start > 0.5:
                # resent until the sim says it started: a sample sent right after declaration can be lost
                start_pub.put(msg.encode(msg.RunControl(0, time.time_ns(), "start", run_id)))
                last_start = now
                st = _query_status(bus, topics, "sim")
                started = bool(st.get("started"))
            payload = states.wait(0.05)
            if payload is not None:
                started = True
                t_start = t_start or time.monotonic()
                m = msg.decode(payload, msg.ControllerState)
                if m.tick > tick:
                    bar.update(m.tick - tick)
                    tick = m.tick
            for _key, p in control.drain():
                m = msg.decode_any(p)
                if isinstance(m, msg.RunControl) and m.command == "stop" and m.run_id == run_id:
                    done = True
    finally:
        bar.close()
    return time.monotonic() - (t_start or time.monotonic())


def _query_status(bus, topics: Topics, name: str) -> dict[str, Any]:
    try:
        raw = bus.get(topics.config(name), timeout_s=2.0)
    except SoftsmithError:
        return {}
    return json.loads(raw) if raw else {}


def _wait_recorder_settled(bus, topics: Topics) -> None:
    last, same_since = -1, time.monotonic()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        n = _query_status(bus, topics, "recorder").get("messages", -1)
        if n != last:
            last, same_since = n, time.monotonic()
        elif time.monotonic() - same_since > 0.3:
            return
        time.sleep(0.05)


def _write_services(run_dir: Path, stack: Stack) -> None:
    (run_dir / "services.json").write_text(json.dumps([c.record() for c in stack.children], indent=2))


__all__ = ["up", "add_up_arguments", "Stack", "free_port"]
