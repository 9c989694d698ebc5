"""Every process's arguments, in one place: :class:`Plan` gives one :class:`~deploy.supervision.ServiceSpec` per
service of the stack, and which services a run starts, in which order - the services of
:mod:`common.dataflow` whose start condition (:data:`common.dataflow.STARTED_WHEN`) this run meets."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from common import dataflow
from common.errors import ConfigError
from core.run.config import RunConfig
from deploy.stack import DEVICE_DRIVERS, HOT_PATH
from deploy.supervision import ServiceSpec


@dataclass
class Plan:
    """What the stack's processes are started with: one :class:`ServiceSpec` per service (:meth:`spec`)."""

    args: argparse.Namespace
    config: RunConfig
    run_dir: Path
    paths: list[str]  # --config files, the device tables' files among them with --devices pty
    overrides: list[str]
    pty: bool
    endpoint: str
    deployment_router_config: str | None = None
    #: the run's first pose x_0 once seen (a restarted controller needs it)
    run_origin: list[float] | None = None
    #: ``--devices real``: no sim; the tracker and servos services on the ports of the device tables
    real: bool = False

    @property
    def drivers(self) -> bool:
        """Whether the tracker and servos services run (``--devices pty`` or ``real``)."""
        return self.pty or self.real

    def common(self) -> list[str]:
        """``--robot`` and every ``--config`` / ``--set``: the same for every service."""
        out = ["--robot", self.args.robot]
        for f in self.paths:
            out += ["--config", str(f)]
        for o in self.overrides:
            out += ["--set", o]
        return out

    @property
    def clock(self) -> list[str]:
        return ["--lockstep"] if self.args.lockstep else []

    @property
    def snapshot(self) -> Path:
        return self.run_dir / "predictor.snap"

    @property
    def devices_file(self) -> Path:
        return self.run_dir / "devices.json"

    def started_when(self) -> dict[str, bool]:
        """Each start condition of :data:`common.dataflow.STARTED_WHEN`: whether this run meets it."""
        return {"always": True, "sim": not self.real, "learned": self.config.predictor.enabled,
                "viewer": not self.args.no_viz,
                "external_reference": bool(getattr(self.args, "external_reference", False))
                and not getattr(self.args, "reference_ros2", False),
                "ros2": bool(getattr(self.args, "ros2", False) or getattr(self.args, "reference_ros2", False)),
                "drivers": self.drivers}

    def services(self) -> list[str]:
        """The services of this run started at once, in start order; the device drivers
        (:data:`deploy.stack.DEVICE_DRIVERS`) start after them, once their devices exist."""
        met = self.started_when()
        return [name for name in dataflow.started_by_up() if met[dataflow.service(name).started]
                and name not in DEVICE_DRIVERS]

    def peers(self) -> list[str]:
        """The services of this run linked peer to peer (:mod:`deploy.stack`, "The topology"): the hot-path
        services it starts, the device drivers among them; none with ``--hot-path router``."""
        if getattr(self.args, "hot_path", "peer") == "router":
            return []
        started = [*self.services(), *(DEVICE_DRIVERS if self.drivers else ())]
        return [name for name in started if name in HOT_PATH]

    def viz_options(self) -> list[str]:
        """The viewer's options of ``up``'s command line, as ``softsmith viz`` takes them."""
        out: list[str] = []
        for url in getattr(self.args, "viewer", None) or []:
            out += ["--viewer", url]
        if self.args.serve_viewer:
            out.append("--serve")
            for flag, value in (("--bind", self.args.bind), ("--grpc-port", self.args.grpc_port),
                                ("--web-port", self.args.web_port)):
                if value is not None:
                    out += [flag, str(value)]
        return out

    def spec(self, name: str, devices: dict[str, str] | None = None) -> ServiceSpec:
        """The spec of service ``name`` (``devices``: the device paths, for tracker and servos)."""
        common = self.common()
        if name == "router":
            if self.deployment_router_config is None:
                return ServiceSpec("router", ["router", "--listen", self.endpoint])
            return ServiceSpec("router", ["router", "--listen", self.endpoint, "--zenoh-config",
                                          self.deployment_router_config], module="deploy.security")
        if name == "sim":
            extra = ["--fault-injection"] if self.args.fault_injection else []
            if self.pty:
                return ServiceSpec("sim", ["sim", *common, "--devices", "pty", "--devices-file",
                                           str(self.devices_file), "--link-dir", str(self.run_dir / "dev"),
                                           "--seed", str(self.args.seed), *extra])
            return ServiceSpec("sim", ["sim", *common, *self.clock, "--seed", str(self.args.seed), *extra])
        if name == "predictor":  # a restart resumes from the snapshot it wrote
            return ServiceSpec("predictor", ["predictor", *common, *self.clock, "--snapshot", str(self.snapshot)])
        if name == "controller":
            base = ["controller", *common, *self.clock,
                    *(["--external-reference"] if getattr(self.args, "external_reference", False) else [])]
            return ServiceSpec("controller", base, restart_args=lambda _n: base + (
                ["--run-origin", json.dumps(self.run_origin)] if self.run_origin is not None else []))
        if name == "recorder":  # a restarted recorder starts the next file: the crashed one keeps its part
            def recorder(n: int) -> list[str]:  # the clock: a lockstep recording's log time is tick * dt
                return ["recorder", *common, *self.clock, "--dt", str(self.config.arm.dt_s),
                        "--out", str(recording_part(self.run_dir, n))]

            return ServiceSpec("recorder", recorder(0), restart_args=recorder)
        if name == "viz":
            def viz(n: int) -> list[str]:
                rrd = self.run_dir / ("run.rrd" if n == 0 else f"run.{n}.rrd")
                out = ["viz", "--robot", self.args.robot, "--rrd", str(rrd), "--dt", str(self.config.arm.dt_s),
                       "--horizon-ticks", str(self.config.predictor.horizon_ticks)]
                return out + self.viz_options()

            return ServiceSpec("viz", viz(0), restart_args=viz)
        if name == "reference":  # its trajectory's name goes last, so it wins over the run's trajectory.name
            source = (["--csv", str(self.args.reference_csv)] if self.args.reference_csv else
                      ["--set", f"trajectory.name={json.dumps(self.args.reference_trajectory)}"]
                      if self.args.reference_trajectory else [])
            return ServiceSpec("reference", ["reference", *common, *self.clock, *source], may_finish=True)
        if name == "ros2":  # the bridge: restarted as it was started (its reference state is the next point's)
            domain = getattr(self.args, "domain_id", None)
            return ServiceSpec("ros2", ["ros2", *common, *([] if domain is None else ["--domain-id", str(domain)]),
                                        *(["--take-reference"] if getattr(self.args, "reference_ros2", False) else [])])
        if name in DEVICE_DRIVERS and self.real:  # the robot's ports, as the device tables name them
            return ServiceSpec(name, [name, *common, *(["--wait-start"] if name == "tracker" else [])])
        if name in DEVICE_DRIVERS:
            if devices is None:
                raise ConfigError(f"{name} needs the device paths (the sim's {self.devices_file.name})")
            if name == "tracker":  # the port goes last so it wins over any port in the device config
                return ServiceSpec("tracker", ["tracker", *common, "--wait-start",
                                               "--set", f"tracker.aurora.port={json.dumps(devices['aurora'])}"])
            return ServiceSpec("servos", ["servos", *common,
                                          "--set", f"servos.bus.port={json.dumps(devices['dynamixel'])}"])
        raise ConfigError(f"softsmith up starts no service {name!r}")


def recording_part(run_dir: Path, n: int) -> Path:
    """The MCAP file of the n-th recorder process of a run (``run.mcap``, then ``run.1.mcap``, ...)."""
    return run_dir / ("run.mcap" if n == 0 else f"run.{n}.mcap")
