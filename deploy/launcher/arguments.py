"""What ``softsmith up`` was asked: its command line, checked, and the config every process of the stack builds.

:func:`resolve_request` turns the parsed arguments into a :class:`Request` before anything starts: the device
mode, the ``--config`` files and ``--set`` overrides every process gets, and every table built once
(:func:`load_stack_config`), so a bad key, an option that does not fit the mode, a viewer that is not running
or - with ``--devices real`` - a missing, busy or wrong device fails at once, naming itself.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import config as cfg
from common.errors import ConfigError
from core.control.trajectories import TRAJECTORY_NAMES
from core.run.config import RunConfig, run_config
from core.run.flags import add_run_flags, add_seed_argument, run_overrides
from deploy.supervision import SupervisionConfig

DEVICE_MODES = ("bus", "pty", "real")
#: ``--hot-path``: how the hot-path services link (deploy.stack, "The topology")
HOT_PATH_LINKS = ("peer", "router")
#: top-level config tables that only the device services (sim --devices pty, tracker, servos) read
DEVICE_TABLES = ("servos", "tracker")
EMULATED_CONFIG = cfg.CONFIG_DIR / "emulated.toml"


def service_tables() -> dict[str, type]:
    """Every services' table -> its dataclass (with the run's tables: every table of
    :data:`common.config.TABLES`)."""
    from core.devices.tables import ServosConfig, TrackerConfig
    from services.controller.service import ControllerServiceParams
    from services.predictor.service import PredictorServiceParams
    from services.sim.service import SimServiceParams

    return {"controller_service": ControllerServiceParams, "predictor_service": PredictorServiceParams,
            "sim_service": SimServiceParams, "servos": ServosConfig, "tracker": TrackerConfig,
            "supervision": SupervisionConfig}


@dataclass(frozen=True)
class StackConfig:
    """What ``up`` needs of the config: the run's tables and the tables it reads itself."""

    run: RunConfig
    tables: dict[str, Any]

    @property
    def supervision(self) -> SupervisionConfig:
        return self.tables["supervision"]


def load_stack_config(paths: list[str], overrides: list[str]) -> StackConfig:
    """Build every table of the files and overrides, as the services will: a bad key in any table fails
    here, before any process starts."""
    tables = cfg.read_tables(paths, overrides)
    built = {name: cfg.build_table(tables, name, cls) for name, cls in service_tables().items()}
    return StackConfig(run_config(tables), built)


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_flags(parser)
    add_seed_argument(parser)
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (default: real time at 50 Hz)")
    parser.add_argument("--port", type=int, default=0, help="router port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--router", default=None, metavar="tcp/HOST:PORT",
                        help="join the router already running there instead of starting one (several robots on one "
                        "router: each run with its own --robot; tls/HOST:PORT with --secure --certs)")
    parser.add_argument("--certs", default=None, metavar="DIR",
                        help="--secure --router: the deployment's certificates (python -m deploy.security certs "
                        "--robot a --robot b ...), this robot's parties <robot>.<service> among them")
    parser.add_argument("--ros2", action="store_true",
                        help="also start the ROS 2 bridge (softsmith ros2): the run's streams as rmw_zenoh topics "
                        "under /softsmith/<robot>/ (docs/ros2.md)")
    parser.add_argument("--domain-id", type=int, default=None, metavar="N",
                        help="--ros2: the ROS 2 domain of the bridge (default $ROS_DOMAIN_ID, else 0)")
    parser.add_argument("--robot", default="sim0",
                        help="robot name: the key-expression namespace softsmith/<robot> (default sim0)")
    parser.add_argument("--no-viz", action="store_true", help="do not start the Rerun viewer service")
    parser.add_argument("--viewer", action="append", default=[], metavar="URL",
                        help="stream the run live to a Rerun viewer that is already running, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy (what `rerun` prints; repeatable; beside the .rrd)")
    parser.add_argument("--secure", action="store_true",
                        help="mutual TLS and the access control on every link (certificates made in the run folder)")
    parser.add_argument("--hot-path", choices=HOT_PATH_LINKS, default="peer",
                        help="peer (default): the loop's services (sim, predictor, controller, the reference "
                        "publisher; tracker and servos) linked peer to peer, the router serving the rest; router: "
                        "every service a client of the router")
    parser.add_argument("--serve-viewer", action="store_true",
                        help="also serve the Rerun web viewer (on --bind, default 127.0.0.1); its URL is printed "
                        "here once the viewer service is up")
    parser.add_argument("--web-port", type=int, default=None, metavar="N",
                        help="--serve-viewer: the web viewer's port (default: a free one)")
    parser.add_argument("--grpc-port", type=int, default=None, metavar="N",
                        help="--serve-viewer: the port of the viewer's gRPC server (default: a free one)")
    parser.add_argument("--bind", default=None, metavar="ADDR",
                        help="--serve-viewer: the address the viewer listens on (default 127.0.0.1; 0.0.0.0 opens "
                        "it to the network: read docs/lab-deployment.md first)")
    parser.add_argument("--external-reference", action="store_true",
                        help="the controller follows controller/reference, published by `softsmith reference` "
                        "started beside it (default: the controller's built-in trajectory)")
    ref = parser.add_mutually_exclusive_group()
    ref.add_argument("--reference-trajectory", choices=TRAJECTORY_NAMES, default=None, metavar="NAME",
                     help="--external-reference: the reference service's trajectory, one of "
                     f"{', '.join(TRAJECTORY_NAMES)} (default: the run's, --trajectory)")
    ref.add_argument("--reference-csv", default=None, metavar="FILE",
                     help="--external-reference: the reference service replays this CSV (x y z in m, one row "
                     "per tick) instead of a trajectory")
    ref.add_argument("--reference-ros2", action="store_true",
                     help="the reference comes from ROS 2: a PointStamped on /softsmith/<robot>/reference_in, through "
                     "the ROS 2 bridge (implies --ros2 and --external-reference; no reference service)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder (default runs/)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last (on stdout)")
    parser.add_argument("--compare-baseline", action="store_true",
                        help="also run the baseline of the same config and seed in process and print both")
    parser.add_argument("--devices", choices=DEVICE_MODES, default=None,
                        help="pty (the default in real time: the deployment shape): the sim behind a virtual "
                        "Aurora and Dynamixel bus, with the tracker and servos services on them; bus (the default "
                        "with --lockstep): the sim publishes poses and takes commands on the bus itself; real: "
                        "no sim, the tracker and servos services on the ports of --devices-config (the robot; "
                        "checked before anything starts)")
    parser.add_argument("--devices-config", action="append", default=None, metavar="FILE",
                        help="--devices pty or real: TOML file(s) with the [servos] and [tracker] tables (pty: "
                        "default config/emulated.toml; real: required, e.g. the robot.toml of `softsmith devices`)")
    parser.add_argument("--fault-injection", action="store_true",
                        help="the sim accepts fault switches on its config queryable (for fault tests)")
    cfg.add_config_arguments(parser)


def check_up_options(args: argparse.Namespace) -> None:
    """The options that go to one service checked here, before anything starts: a viewer that is not running,
    a port without ``--serve-viewer`` or a reference without ``--external-reference`` fails now, not after the
    service's restarts."""
    if not args.serve_viewer:
        given = [f for f, v in (("--web-port", args.web_port), ("--grpc-port", args.grpc_port),
                                ("--bind", args.bind)) if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: only with --serve-viewer (they are the served viewer's)")
    for flag, port in (("--web-port", args.web_port), ("--grpc-port", args.grpc_port)):
        if port is not None and not 0 <= port <= 65535:
            raise ConfigError(f"{flag} {port}: not a TCP port (0 = a free one)")
    if args.no_viz and (args.viewer or args.serve_viewer):
        raise ConfigError("--no-viz starts no viewer service: drop --viewer / --serve-viewer, or --no-viz")
    if args.viewer:
        from services.viz.service import check_viewer_listening

        for url in args.viewer:
            check_viewer_listening(url)  # ConfigError for a malformed URL, BusError when nothing listens there
    if not args.external_reference and (args.reference_trajectory or args.reference_csv):
        raise ConfigError("--reference-trajectory / --reference-csv: only with --external-reference")
    if args.domain_id is not None and not args.ros2:
        raise ConfigError("--domain-id is the ROS 2 bridge's: only with --ros2 or --reference-ros2")
    if args.router is not None:
        from common.bus import check_endpoint

        check_endpoint(args.router, listen=False)
        if args.port:
            raise ConfigError("--port is the port of up's own router: drop it with --router (the router is there)")
        if args.router.startswith("tls/") != bool(args.secure):
            raise ConfigError(f"--router {args.router}: a tls/ router goes with --secure (and --certs), a tcp/ one "
                              "without")
    if args.secure and args.router is not None and not args.certs:
        raise ConfigError("--secure --router: give the deployment's certificates with --certs DIR (up makes its own "
                          "only for its own router)")
    if args.certs and not (args.secure and args.router is not None):
        raise ConfigError("--certs: only with --secure --router")
    if args.reference_csv and not Path(args.reference_csv).is_file():
        raise ConfigError(f"--reference-csv {args.reference_csv}: no such file")


@dataclass(frozen=True)
class Request:
    """``up``'s arguments resolved: the device mode (``devices``; ``pty`` / ``real`` for short), the files and
    overrides every process gets (``paths``, ``overrides``) and every table built from them (``stack``)."""

    args: argparse.Namespace
    devices: str
    paths: list[str]  # --config files, the device tables' files among them with --devices pty or real
    overrides: list[str]
    stack: StackConfig

    @property
    def pty(self) -> bool:
        return self.devices == "pty"

    @property
    def real(self) -> bool:
        return self.devices == "real"

    @property
    def secure(self) -> bool:
        return bool(getattr(self.args, "secure", False))


#: the keys ``up --devices pty`` sets for the drivers itself: the ports of the emulator's ptys (:meth:`Plan.spec`)
PTY_PORT_KEYS = ("tracker.aurora.port", "servos.bus.port")


def refuse_replaced_keys(args: argparse.Namespace, paths: list[str], overrides: list[str], *, pty: bool) -> None:
    """The keys ``up`` sets on a service's command line after the user's files and overrides, checked first: a
    user's value of one would be replaced (a port with ``--devices pty``) or clash with it in that service (a
    ``--set`` / ``--trajectory`` of ``trajectory.name`` beside ``--reference-trajectory``), so it is refused by
    name here instead."""
    if pty:
        given = cfg.given_values(paths, overrides)
        for key in PTY_PORT_KEYS:
            if key in given:
                raise ConfigError(f"--devices pty sets {key} itself (the emulator's pty), but {given[key][1]} sets "
                                  f"{key} = {cfg.toml_value(given[key][0])}: drop it there (a port is for --devices "
                                  "real)")
    if getattr(args, "reference_trajectory", None):
        cfg.alias_overrides({f"--reference-trajectory {args.reference_trajectory}":
                             {"trajectory.name": args.reference_trajectory}}, overrides)


def note_replaced_environment(environ: dict[str, str] | None = None, file=sys.stderr) -> list[str]:
    """Say which SOFTSMITH_ZENOH_* variables of the environment ``up`` replaces for its processes (its own router,
    the stack's transport settings or the TLS identities: :class:`deploy.stack.Stack`); their names, sorted."""
    env = os.environ if environ is None else environ
    names = sorted(n for n in env if n.startswith("SOFTSMITH_ZENOH_"))
    if names:
        print(f"softsmith up: {', '.join(names)} in the environment: not used - up runs its own router on "
              "127.0.0.1 and sets its services' session itself (docs/configuration.md)", file=file)
    return names


def resolve_request(args: argparse.Namespace) -> Request:
    """Check ``up``'s arguments and build every table (see the module docstring); sets
    ``args.external_reference`` when the config asks for the external reference too."""
    # the deployment shape (real drivers on emulated devices) by default; lockstep needs the sim on the bus
    devices = getattr(args, "devices", None) or ("bus" if args.lockstep else "pty")
    pty, real = devices == "pty", devices == "real"
    if (pty or real) and args.lockstep:
        raise ConfigError(f"--devices {devices} runs in real time only: the devices have no lockstep clock")
    if real and args.fault_injection:
        raise ConfigError("--fault-injection switches the sim's faults: --devices real runs no sim")
    if real and not args.devices_config:
        raise ConfigError("--devices real needs --devices-config FILE: the [servos] and [tracker] tables with the "
                          "robot's ports (config/emulated.toml names none)")
    overrides = run_overrides(args)
    device_overrides = [o for o in overrides if o.split("=", 1)[0].strip().split(".")[0] in DEVICE_TABLES]
    if device_overrides and not (pty or real):
        raise ConfigError(f"{', '.join(device_overrides)}: device settings need --devices pty or real")
    # every process gets the same files and overrides (and, with the devices, their tables' files)
    device_files = [str(f) for f in (args.devices_config or [EMULATED_CONFIG])]
    paths = [*args.config, *(device_files if pty or real else [])]
    stack = load_stack_config(paths, overrides)
    refuse_replaced_keys(args, paths, overrides, pty=pty)
    note_replaced_environment()
    # the controller follows the stream when the config says so too: then the stream's publisher must run
    args.external_reference = bool(args.external_reference or stack.tables["controller_service"].external_reference
                                   or args.reference_ros2)
    args.ros2 = bool(args.ros2 or args.reference_ros2)
    if args.ros2:  # a robot name that is no ROS 2 name, or a bad domain, fails before anything starts
        from services.ros2.service import domain_id_from, namespace

        namespace(args.robot)
        domain_id_from(args.domain_id)
    check_up_options(args)
    if real:  # before anything starts: a missing, busy or wrong device is named, and nothing runs
        from deploy.device_check import check_devices

        check_devices(stack.tables["tracker"], stack.tables["servos"])
    return Request(args, devices, paths, overrides, stack)
