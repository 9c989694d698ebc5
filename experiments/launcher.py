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

``--devices pty`` (real time only) runs the emulated-hardware deployment instead: the sim keeps the arm
behind a virtual NDI Aurora and Dynamixel bus on pseudo-terminals (``softsmith sim --devices pty``, paths
in ``runs/<id>/devices.json``, stable links in ``runs/<id>/dev/``), and ``softsmith tracker`` and
``softsmith servos`` run their real drivers on them; the device tables come from ``--devices-config``
(default ``config/emulated.toml``) and the ``--set servos.*`` / ``--set tracker.*`` overrides, which go to
the device services only. The run starts once both drivers report their device open. The tracker
numbers its poses from 0 at the start, so the trace is rebuilt exactly as with the sim on the bus.

``--secure`` runs the same stack with mutual TLS and the router's access control (:mod:`common.security`):
a CA, one certificate per process (CN = its name) and one Zenoh config file per process are made in
``runs/<id>/certs/``; the router listens on ``tls/127.0.0.1:PORT`` with the ACL (only the controller may
publish ``servos/command``, only the sim or the servos service ``servos/applied``), and every service -
the launcher's own session too - connects with its own identity (``SOFTSMITH_ZENOH_CONFIG_FILE``).
A lockstep run gives the same trace as the unsecured one of the same seed.

``softsmith alive [SERVICE ...]`` (for healthchecks): exit 0 when the router answers and every named
service's liveliness token is there, 1 otherwise.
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
from common.bus import DEFAULT_ENDPOINT, ENV_CONFIG_FILE, ENV_CONNECT, BusConfig, ZenohBus
from common.errors import BusError, ConfigError, SoftsmithError
from common.security import (
    MAX_TX_QUEUE_BATCHES,
    Deployment,
    make_deployment,
    secure_bus_config,
    tx_queue_config,
    write_config,
)
from common.topics import Topics
from experiments.bus_trace import metrics_of, trace_from_messages
from experiments.commands import _overrides, add_config_arguments, print_table
from experiments.config import CONFIG_DIR, GAIN_CHOICES, METHOD_CHOICES, check_choice
from services.recorder.mcap_io import read_mcap

ALIVE_TIMEOUT_S = 90.0  # the first start compiles the numba kernels
STOP_TIMEOUT_S = 10.0
DEVICE_MODES = ("bus", "pty")
#: top-level config tables that only the device services (sim --devices pty, tracker, servos) read
DEVICE_SECTIONS = ("servos", "tracker")
#: the services that own a device; stopped first
DEVICE_DRIVERS = ("tracker", "servos")
EMULATED_CONFIG = CONFIG_DIR / "emulated.toml"
DEVICES_TIMEOUT_S = 60.0  # sim start-up (imports, arm reset) until its devices file is written
#: Zenoh transmission-queue length of every process of a stack, the router's included, in batches per
#: priority: Zenoh's maximum (its default is 2; 17 is refused when a session opens). Publishers use
#: CongestionControl.DROP: a put that finds its queue full waits at most ``wait_before_drop`` (1 ms,
#: left as is: that wait is the control loop's) and is then dropped - nothing here makes a put block
#: longer. Measured with ``softsmith up`` (real time, 60 s, 3 CPU-bound processes beside it): with 2
#: batches 8, 5 and 0 samples were lost on the way to the recorder, all on the express streams
#: (``servos/command``, ``predictor/correction``; likely because an express sample takes a batch of its
#: own, so a sender whose transmit thread is descheduled for a few ticks runs out of batches); with 16,
#: 0, 0 and 0 (``python -m bench.recorder_loss``). Batches are allocated lazily: the memory is used only
#: while a queue is backed up.
TX_QUEUE_BATCHES = MAX_TX_QUEUE_BATCHES


def stack_zenoh_config() -> dict[str, Any]:
    """The Zenoh settings every process of a stack runs with (over its own; see :data:`TX_QUEUE_BATCHES`)."""
    return tx_queue_config(TX_QUEUE_BATCHES)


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
    expected_exit: bool = False  # killed on purpose (fault injection): check_alive ignores it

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
    """The router and the service subprocesses of one run; ``stop()`` ends them all (idempotent).

    With a ``deployment`` (:func:`common.security.make_deployment`) the router is the secured one on
    ``tls/127.0.0.1:PORT`` and a child named after a party of the deployment gets that party's
    identity (its Zenoh config file) in its environment.
    """

    def __init__(self, run_dir: Path, port: int, robot: str, *, deployment: Deployment | None = None) -> None:
        self.run_dir = run_dir
        self.port = port
        self.robot = robot
        self.deployment = deployment
        self.endpoint = f"{'tls' if deployment is not None else 'tcp'}/127.0.0.1:{port}"
        self.children: list[Child] = []
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, SOFTSMITH_ZENOH_CONNECT=self.endpoint, SOFTSMITH_ZENOH_MODE="client",
                        PYTHONUNBUFFERED="1")
        self.env.pop("SOFTSMITH_ZENOH_LISTEN", None)
        # the stack's transport settings; a secured stack has them in each party's own file
        self.zenoh_config_file = ""
        if deployment is None:
            self.zenoh_config_file = str(write_config(run_dir / "zenoh.json5", stack_zenoh_config()))
            self.env[ENV_CONFIG_FILE] = self.zenoh_config_file

    def start_router(self) -> Child:
        """The router on :attr:`endpoint` (with TLS and the access control when secured)."""
        if self.deployment is None:
            return self.start("router", ["router", "--listen", self.endpoint])
        return self.start("router", ["router", "--listen", self.endpoint, "--zenoh-config",
                                     str(self.deployment.config_files["router"])], module="common.security")

    def bus_config(self) -> BusConfig:
        """The launcher's own session: a client of the router (as ``launcher`` when secured)."""
        if self.deployment is None:
            return BusConfig(mode="client", connect=(self.endpoint,), zenoh_config_file=self.zenoh_config_file)
        return secure_bus_config(self.deployment.config_files["launcher"], connect=[self.endpoint])

    def start(self, name: str, args: list[str], *, env: dict[str, str] | None = None,
              module: str = "common.cli") -> Child:
        """Start ``python -m module *args`` as child ``name`` (log in logs/<name>.log); ``env`` adds to or
        overrides the stack's environment for this child only (e.g. its own TLS config file)."""
        argv = [sys.executable, "-m", module, *args]
        child = Child(name, argv, log_path=self.run_dir / "logs" / f"{name}.log")
        child_env = dict(self.env)
        if self.deployment is not None and name in self.deployment.config_files and name != "router":
            child_env.update(self.deployment.env(name, self.endpoint))
        child_env.update(env or {})
        with child.log_path.open("ab") as log_file:  # append: a restarted child keeps its earlier log
            child.proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=child_env,
                                          stdin=subprocess.DEVNULL)
        self.children.append(child)
        return child

    def child(self, name: str) -> Child:
        """The newest child called ``name`` (a restarted service appears once per start)."""
        for c in reversed(self.children):
            if c.name == name:
                return c
        raise KeyError(name)

    def check_alive(self) -> None:
        for c in self.children:
            if c.proc is not None and c.proc.poll() is not None and not c.expected_exit:
                tail = c.log_path.read_text(errors="replace")[-2000:] if c.log_path else ""
                raise BusError(f"service {c.name} exited with code {c.proc.returncode}; its log ends:\n{tail}")

    def stop(self) -> None:
        # the device drivers first (torque off while the servos - or their emulator - are still there),
        # then the other services (they close their sessions), the router last
        services = self.children[1:]
        drivers = [c for c in services if c.name in DEVICE_DRIVERS]
        for group in (drivers, [c for c in services if c not in drivers], self.children[:1]):
            self._stop_group(group)

    def stop_named(self, names: tuple[str, ...]) -> None:
        """Stop the children called ``names`` (the others keep running)."""
        self._stop_group([c for c in self.children if c.name in names])

    @staticmethod
    def _stop_group(group: list[Child]) -> None:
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
    parser.add_argument("--secure", action="store_true",
                        help="mutual TLS and the router's access control (certificates made in the run folder)")
    parser.add_argument("--serve-viewer", action="store_true",
                        help="also serve the Rerun web viewer on 127.0.0.1 (the URL is in logs/viz.log)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--compare-baseline", action="store_true",
                        help="also run the baseline of the same config and seed in process and print both")
    parser.add_argument("--devices", choices=DEVICE_MODES, default=None,
                        help="pty (the default in real time: the deployment shape): the sim behind a virtual "
                        "Aurora and Dynamixel bus, with the tracker and servos services on them; bus (the default "
                        "with --lockstep): the sim publishes poses and takes commands on the bus itself")
    parser.add_argument("--devices-config", action="append", default=None, metavar="FILE",
                        help="--devices pty: TOML file(s) with the [servos] and [tracker] tables "
                        "(default config/emulated.toml)")
    add_config_arguments(parser)


def up(args: argparse.Namespace) -> int:
    check_choice("method", args.method, METHOD_CHOICES)
    check_choice("gain", args.gain, GAIN_CHOICES)
    # the deployment shape (real drivers on emulated devices) by default; lockstep needs the sim on the bus
    devices = getattr(args, "devices", None) or ("bus" if args.lockstep else "pty")
    pty = devices == "pty"
    if pty and args.lockstep:
        raise ConfigError("--devices pty runs in real time only: the virtual devices have no lockstep clock")
    overrides, device_overrides = _split_device_overrides(_overrides(args))
    if device_overrides and not pty:
        raise ConfigError(f"{', '.join(device_overrides)}: device settings need --devices pty")
    config = _load_run_config(args.config, overrides)
    if pty:
        _check_device_config(args, overrides, device_overrides)
    dt_s = config.arm.dt_s
    n_ticks = int(round(config.protocol.duration_s / dt_s))
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{args.method}-{args.gain}-seed{args.seed}"
    run_dir = Path(args.out) / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    port = args.port or free_port()
    topics = Topics(args.robot)
    secure = bool(getattr(args, "secure", False))
    # a fresh CA per run: the keys live in the run folder (mode 0600) and are good for this run only
    deployment = None
    if secure:
        deployment = make_deployment(run_dir / "certs", args.robot, hosts=("127.0.0.1",), days=2,
                                     extra_config=stack_zenoh_config())
        deployment.ca.private_key.unlink()  # every certificate of the run is made: nothing more may be signed
    stack = Stack(run_dir, port, args.robot, deployment=deployment)
    out = sys.stderr if args.json else sys.stdout
    common_args = ["--robot", args.robot]
    for f in args.config:
        common_args += ["--config", str(f)]
    for o in overrides:
        common_args += ["--set", o]
    clock = ["--lockstep"] if args.lockstep else []
    wall_start = time.monotonic()
    try:
        stack.start_router()
        if not wait_port(port, 20.0):
            stack.check_alive()
            raise BusError(f"the router did not open {stack.endpoint}")
        services = ["sim", "controller", "recorder"]
        if pty:  # the sim's start-up overlaps the others'; its drivers follow once its devices exist
            device_args, devices_file = _start_device_sim(stack, args, common_args, device_overrides, run_dir)
        else:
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
        if pty:
            services += _start_device_drivers(stack, common_args, device_args, devices_file)
        with ZenohBus(stack.bus_config()) as bus:
            if pty:
                _wait_devices_open(bus, stack, topics)
            protocol_s = _run_protocol(bus, stack, topics, services, run_id, n_ticks, out)
            statuses = {name: _query_status(bus, topics, name) for name in services}
            if pty:  # the servos' feedback never stops: end it, so the recording can settle
                stack.stop_named(DEVICE_DRIVERS)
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
    meta["devices"] = "pty" if pty else "bus"
    meta["security"] = "tls+acl" if secure else "none"
    items = ((key, payload) for key, _t, payload in read_mcap(run_dir / "run.mcap"))
    trace = trace_from_messages(items, topics=topics, meta=meta, delay_ticks=config.arm.delay_ticks, dt_s=dt_s,
                                allow_gaps=not args.lockstep, max_ticks=n_ticks)
    trace.save(run_dir / "trace.npz")
    metrics = metrics_of(trace)
    sim_status = next((c.status for c in stack.children if c.name == "sim"), {})
    summary = {
        "method": args.method, "gain": args.gain, "seed": args.seed, "trajectory": config.trajectory.name,
        "duration_s": config.protocol.duration_s, **metrics.as_dict(), "wall_s": round(wall_s, 3),
        "realtime": {
            "clock": meta["clock"],
            "devices": meta["devices"],
            "security": meta["security"],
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


def _load_run_config(paths: list[str], overrides: list[str]):
    """The run's ExperimentConfig; the per-service tables ([controller_service], [predictor_service],
    [sim_service]) are built too, so a bad key fails here, before any process starts."""
    from common.service import load_with_service_sections
    from experiments.config import ExperimentConfig, default_config_path
    from services.controller.service import ControllerServiceParams
    from services.predictor.service import PredictorServiceParams
    from services.sim.service import SimServiceParams

    sections = {"controller_service": ControllerServiceParams, "predictor_service": PredictorServiceParams,
                "sim_service": SimServiceParams}
    config, _own = load_with_service_sections(ExperimentConfig, paths, overrides, sections,
                                              defaults=[default_config_path()])
    return config


def _split_device_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """(experiment overrides, device overrides): ``servos.*``/``tracker.*`` go to the device services only."""
    device = [o for o in overrides if o.split("=", 1)[0].strip().split(".")[0] in DEVICE_SECTIONS]
    return [o for o in overrides if o not in device], device


def _device_files(args: argparse.Namespace) -> list[str]:
    return [str(f) for f in (args.devices_config or [EMULATED_CONFIG])]


def _check_device_config(args: argparse.Namespace, overrides: list[str], device_overrides: list[str]) -> None:
    """Build the device services' tables as they will, so a bad device key fails before any process starts."""
    from services.servos.service import load_servos_config
    from services.sim.device_service import load_device_sim_config
    from services.tracker.service import load_tracker_config

    paths, sets = [*args.config, *_device_files(args)], [*overrides, *device_overrides]
    load_servos_config(paths, sets)
    load_tracker_config(paths, sets)
    load_device_sim_config(paths, sets)


def _start_device_sim(stack: Stack, args: argparse.Namespace, common_args: list[str],
                      device_overrides: list[str], run_dir: Path) -> tuple[list[str], Path]:
    """Start the sim behind virtual devices; returns the device services' extra arguments and the file
    the sim will write the device paths to."""
    device_args = []
    for f in _device_files(args):
        device_args += ["--config", f]
    for o in device_overrides:
        device_args += ["--set", o]
    devices_file = run_dir / "devices.json"
    stack.start("sim", ["sim", *common_args, *device_args, "--devices", "pty", "--devices-file",
                        str(devices_file), "--link-dir", str(run_dir / "dev"), "--seed", str(args.seed)])
    return device_args, devices_file


def _start_device_drivers(stack: Stack, common_args: list[str], device_args: list[str],
                          devices_file: Path) -> list[str]:
    """Wait for the sim's device paths, start tracker and servos on them; returns their names."""
    deadline = time.monotonic() + DEVICES_TIMEOUT_S
    while not devices_file.exists():
        stack.check_alive()
        if time.monotonic() > deadline:
            raise BusError(f"the sim did not write {devices_file} within {DEVICES_TIMEOUT_S:.0f} s")
        time.sleep(0.05)
    paths = json.loads(devices_file.read_text())
    # the port goes last so it wins over any port in the device config
    stack.start("tracker", ["tracker", *common_args, *device_args, "--wait-start",
                            "--set", f"tracker.aurora.port={json.dumps(paths['aurora'])}"])
    stack.start("servos", ["servos", *common_args, *device_args,
                           "--set", f"servos.bus.port={json.dumps(paths['dynamixel'])}"])
    return ["tracker", "servos"]


def _wait_devices_open(bus, stack: Stack, topics: Topics) -> None:
    """Wait until the tracker and servos services are alive and report their device open."""
    deadline = time.monotonic() + ALIVE_TIMEOUT_S
    names = DEVICE_DRIVERS
    statuses: dict[str, dict[str, Any]] = {}
    while True:
        stack.check_alive()
        if bus.wait_alive([topics.alive(n) for n in names], timeout_s=1.0):
            statuses = {n: _query_status(bus, topics, n) for n in names}
            if all(st.get("connected") for st in statuses.values()):
                return
        if time.monotonic() > deadline:
            faults = "; ".join(f"{n}: {st.get('fault', 'no status')}" for n, st in statuses.items())
            raise BusError(f"the device services did not open their devices within {ALIVE_TIMEOUT_S:.0f} s "
                           f"({faults or 'not alive'})")
        time.sleep(0.05)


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


#: the services whose ``published`` counters cover every stream the recorder should have
PUBLISHING_SERVICES = ("sim", "predictor", "controller")


def message_counts(run_dir: Path) -> tuple[dict[str, int], dict[str, int], dict[str, dict[str, Any]]]:
    """From a finished run's ``services.json`` (the sim on the bus, ``--devices bus``): messages published
    per key (the sim's, predictor's and controller's counters summed), recorded per key (the recorder's),
    and every service's final status."""
    services = json.loads((Path(run_dir) / "services.json").read_text())
    status = {s["name"]: s["status"] for s in services}
    published: dict[str, int] = {}
    for name in PUBLISHING_SERVICES:
        for key, n in status[name]["published"].items():
            published[key] = published.get(key, 0) + n
    return published, status["recorder"]["per_key"], status


# ---------------------------------------------------------------------------------------------------
# ``softsmith alive``: the healthcheck


def add_alive_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", metavar="SERVICE",
                        help="services whose liveliness token must be present (none: only the router)")
    parser.add_argument("--robot", default="sim0", help="robot name: the namespace softsmith/<robot>")
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                        help=f"router endpoint(s) (default ${ENV_CONNECT} or {DEFAULT_ENDPOINT})")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="how long to wait (default 3 s)")


def alive(args: argparse.Namespace) -> int:
    """Exit 0 if a client session to the router opens and every named service is alive, else 1.

    Always a client, whatever SOFTSMITH_ZENOH_MODE says (the router's container checks the router
    through its own listen endpoint); endpoints from ``--connect``, else SOFTSMITH_ZENOH_CONNECT. In a TLS
    deployment SOFTSMITH_ZENOH_CONFIG_FILE names the Zenoh config with the checking party's certificate
    (the service's own file in its container); the endpoints are then ``tls/HOST:PORT``.
    """
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be > 0, got {args.timeout}")
    topics = Topics(args.robot)
    keys = [topics.alive(name) for name in args.services]
    env = os.environ.get(ENV_CONNECT, DEFAULT_ENDPOINT)
    connect = args.connect or [e.strip() for e in env.split(",") if e.strip()]
    config = BusConfig(mode="client", connect=tuple(connect), connect_timeout_ms=int(args.timeout * 1000),
                       zenoh_config_file=os.environ.get(ENV_CONFIG_FILE, "").strip())
    router = ", ".join(connect)
    try:
        with ZenohBus(config) as bus:
            if bus.wait_alive(keys, timeout_s=args.timeout):
                print(f"alive: router {router}" + (f"; {', '.join(args.services)}" if keys else ""))
                return 0
            missing = [name for name, key in zip(args.services, keys, strict=True) if not bus.alive(key)]
    except BusError as exc:
        print(f"not alive: router {router} does not answer ({exc})")
        return 1
    print(f"not alive: {', '.join(missing) or 'a token came and went'} (router {router})")
    return 1


__all__ = ["up", "add_up_arguments", "alive", "add_alive_arguments", "Stack", "free_port"]
