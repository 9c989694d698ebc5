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

``--secure`` runs the same stack with mutual TLS and the router's access control (:mod:`deploy.security`):
a CA, one certificate per process (CN = its name) and one Zenoh config file per process are made in
``runs/<id>/certs/``; the router listens on ``tls/127.0.0.1:PORT`` with the ACL (only the controller may
publish ``servos/command``, only the sim or the servos service ``servos/applied``), and every service -
the launcher's own session too - connects with its own identity (``SOFTSMITH_ZENOH_CONFIG_FILE``).
A lockstep run gives the same trace as the unsecured one of the same seed.

Configuration: every process of the stack gets the same ``--config`` files and ``--set`` overrides (the run
flags ``--method``, ``--gain``, ``--trajectory``, ``--duration`` among them, as the config keys they stand for:
:mod:`core.run.flags`), and each builds the tables it owns; ``up`` builds every table once before it starts
anything (:func:`load_stack_config`), so a bad key fails at once, naming itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from common import config as cfg
from common import messages as msg
from common.bus.zenoh_bus import ZenohBus
from common.errors import BusError, ConfigError, SoftsmithError
from common.topics import Topics
from core.run.bus_trace import metrics_of, trace_from_messages
from core.run.config import RunConfig, gain_of, method_of, run_config
from core.run.flags import add_run_flags, run_overrides
from deploy.security import make_deployment
from deploy.stack import DEVICE_DRIVERS, Stack, free_port, stack_zenoh_config, wait_port
from experiments.commands import add_seed_argument, print_table
from services.recorder.mcap_io import read_mcap

ALIVE_TIMEOUT_S = 90.0  # the first start compiles the numba kernels
DEVICE_MODES = ("bus", "pty")
#: top-level config tables that only the device services (sim --devices pty, tracker, servos) read
DEVICE_TABLES = ("servos", "tracker")
EMULATED_CONFIG = cfg.CONFIG_DIR / "emulated.toml"
DEVICES_TIMEOUT_S = 60.0  # sim start-up (imports, arm reset) until its devices file is written


def service_tables() -> dict[str, type]:
    """Every services' table -> its dataclass (with the run's tables: every table of
    :data:`common.config.TABLES`)."""
    from core.devices.tables import ServosConfig, TrackerConfig
    from services.controller.service import ControllerServiceParams
    from services.predictor.service import PredictorServiceParams
    from services.sim.service import SimServiceParams

    return {"controller_service": ControllerServiceParams, "predictor_service": PredictorServiceParams,
            "sim_service": SimServiceParams, "servos": ServosConfig, "tracker": TrackerConfig}


def load_stack_config(paths: list[str], overrides: list[str]) -> RunConfig:
    """Build every table of the files and overrides, as the services will, and return the run's config: a
    bad key in any table fails here, before any process starts."""
    tables = cfg.read_tables(paths, overrides)
    for name, cls in service_tables().items():
        cfg.build_table(tables, name, cls)
    return run_config(tables)


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_flags(parser)
    add_seed_argument(parser)
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (default: real time at 50 Hz)")
    parser.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--robot", default="sim0",
                        help="robot name: the key-expression namespace softsmith/<robot> (default sim0)")
    parser.add_argument("--no-viz", action="store_true", help="do not start the Rerun viewer service")
    parser.add_argument("--secure", action="store_true",
                        help="mutual TLS and the router's access control (certificates made in the run folder)")
    parser.add_argument("--serve-viewer", action="store_true",
                        help="also serve the Rerun web viewer on 127.0.0.1 (the URL is in logs/viz.log)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last (on stdout)")
    parser.add_argument("--compare-baseline", action="store_true",
                        help="also run the baseline of the same config and seed in process and print both")
    parser.add_argument("--devices", choices=DEVICE_MODES, default=None,
                        help="pty (the default in real time: the deployment shape): the sim behind a virtual "
                        "Aurora and Dynamixel bus, with the tracker and servos services on them; bus (the default "
                        "with --lockstep): the sim publishes poses and takes commands on the bus itself")
    parser.add_argument("--devices-config", action="append", default=None, metavar="FILE",
                        help="--devices pty: TOML file(s) with the [servos] and [tracker] tables "
                        "(default config/emulated.toml)")
    cfg.add_config_arguments(parser)


def up(args: argparse.Namespace) -> int:
    # the deployment shape (real drivers on emulated devices) by default; lockstep needs the sim on the bus
    devices = getattr(args, "devices", None) or ("bus" if args.lockstep else "pty")
    pty = devices == "pty"
    if pty and args.lockstep:
        raise ConfigError("--devices pty runs in real time only: the virtual devices have no lockstep clock")
    overrides = run_overrides(args)
    device_overrides = [o for o in overrides if o.split("=", 1)[0].strip().split(".")[0] in DEVICE_TABLES]
    if device_overrides and not pty:
        raise ConfigError(f"{', '.join(device_overrides)}: device settings need --devices pty")
    # every process gets the same files and overrides (and, with the devices, their tables' files)
    paths = [*args.config, *(_device_files(args) if pty else [])]
    config = load_stack_config(paths, overrides)
    method, gain = method_of(config), gain_of(config)
    dt_s = config.arm.dt_s
    n_ticks = config.n_ticks
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{method}-{gain}-seed{args.seed}"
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
    for f in paths:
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
            devices_file = _start_device_sim(stack, args, common_args, run_dir)
        else:
            stack.start("sim", ["sim", *common_args, *clock, "--seed", str(args.seed)])
        if config.predictor.enabled:
            stack.start("predictor", ["predictor", *common_args, *clock])
            services.append("predictor")
        stack.start("controller", ["controller", *common_args, *clock])
        stack.start("recorder", ["recorder", *common_args, "--out", str(run_dir / "run.mcap")])
        if not args.no_viz:
            viz_args = ["viz", "--robot", args.robot, "--rrd", str(run_dir / "run.rrd"), "--dt", str(dt_s)]
            if args.serve_viewer:
                viz_args.append("--serve")
            stack.start("viz", viz_args)
            services.append("viz")
        if pty:
            services += _start_device_drivers(stack, common_args, devices_file)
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
    meta = {"method": method, "gain": gain, "seed": args.seed, "trajectory": config.trajectory.name,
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
        "method": method, "gain": gain, "seed": args.seed, "trajectory": config.trajectory.name,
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
    if args.compare_baseline and method != "baseline":
        from experiments.closed_loop import run_experiment

        base = run_experiment(config, method="baseline", seed=args.seed).summary()
        summary["baseline_in_process"] = base
        rows.insert(0, base)
    (run_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    print_table(rows, file=out)
    if len(rows) == 2:
        for phase in ("transient", "stable"):
            b, m = rows[0]["tracking_rms_mm"][phase], rows[1]["tracking_rms_mm"][phase]
            if b and m is not None:
                print(f"{phase:>9}: {method} (distributed) {m:.2f} mm vs baseline (in process) {b:.2f} mm: "
                      f"{100 * (1 - m / b):+.0f} % error reduction", file=out)
    print(f"run folder: {run_dir}  ({meta['clock']}, {len(trace)} ticks, late commands: "
          f"{summary['realtime']['late_commands']}, corrections: {trace.meta['modes']})", file=out)
    if args.json:
        print(json.dumps(summary))
    return 0


def _device_files(args: argparse.Namespace) -> list[str]:
    return [str(f) for f in (args.devices_config or [EMULATED_CONFIG])]


def _start_device_sim(stack: Stack, args: argparse.Namespace, common_args: list[str], run_dir: Path) -> Path:
    """Start the sim behind virtual devices; returns the file it will write the device paths to."""
    devices_file = run_dir / "devices.json"
    stack.start("sim", ["sim", *common_args, "--devices", "pty", "--devices-file", str(devices_file),
                        "--link-dir", str(run_dir / "dev"), "--seed", str(args.seed)])
    return devices_file


def _start_device_drivers(stack: Stack, common_args: list[str], devices_file: Path) -> list[str]:
    """Wait for the sim's device paths, start tracker and servos on them; returns their names."""
    deadline = time.monotonic() + DEVICES_TIMEOUT_S
    while not devices_file.exists():
        stack.check_alive()
        if time.monotonic() > deadline:
            raise BusError(f"the sim did not write {devices_file} within {DEVICES_TIMEOUT_S:.0f} s")
        time.sleep(0.05)
    paths = json.loads(devices_file.read_text())
    # the port goes last so it wins over any port in the device config
    stack.start("tracker", ["tracker", *common_args, "--wait-start",
                            "--set", f"tracker.aurora.port={json.dumps(paths['aurora'])}"])
    stack.start("servos", ["servos", *common_args, "--set", f"servos.bus.port={json.dumps(paths['dynamixel'])}"])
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
                start_pub.put(msg.encode(msg.RunControl(0, time.time_ns(), command="start", run_id=run_id)))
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




__all__ = ["up", "add_up_arguments", "load_stack_config", "message_counts"]
