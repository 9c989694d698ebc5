"""The dataflow declared once (``common/dataflow.py``) against everything derived from it and against the code.

Oracles: the declaration itself for what is derived from it (the keys of ``common.topics``, the router's access
control, the launcher's plan and supervision lists, ``docs/dataflow.md``); for the services, what each one really
declares on a bus that records every publisher (with its QoS) and subscription while the service is built; for
the Zenoh bus, the priority and congestion control Zenoh reports for a declared publisher.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common import dataflow
from common import messages as msg
from common.bus import BusConfig, MemoryBus, MemoryHub
from common.bus.zenoh_bus import ZenohBus
from common.errors import ConfigError
from common.topics import SERVICES, Topics
from core.run.config import CONFIG_DIR, load_run_config, with_run

REPO = Path(__file__).resolve().parents[2]
T = Topics("flow0")
DEADLINE_S = 20.0


def test_the_page_is_the_generators_output():
    page = (REPO / dataflow.DOC_PATH).read_text()
    assert page == dataflow.markdown(), f"run: python -m common.dataflow --write {dataflow.DOC_PATH}"


def test_the_generator_writes_the_page(tmp_path):
    out = tmp_path / "dataflow.md"
    assert dataflow.main(["--write", str(out)]) == 0
    assert out.read_text() == dataflow.markdown()


def test_every_message_type_travels_on_exactly_one_stream():
    assert sorted(s.message.__name__ for s in dataflow.STREAMS) == sorted(msg.MESSAGE_TYPES)


def test_a_declaration_that_does_not_hold_together_is_refused():
    streams, services = list(dataflow.STREAMS), list(dataflow.SERVICES)
    pose = dataflow.stream("pose")
    cases = [
        ([*streams, dataclasses.replace(pose, name="pose2", key="tracker/pose2")], services, "message type Pose"),
        ([*streams[1:], dataclasses.replace(pose, publishers=("tracker", "camera"))], services,
         "stream pose names camera, which are not services"),
        ([*streams[1:], dataclasses.replace(pose, publishers=())], services, "stream pose has no publisher"),
        ([*streams[1:], dataclasses.replace(pose, subscribers=("nobody",))], services, "names nobody"),
        ([*streams, dataclasses.replace(pose, name="pose", key="other/pose", message=msg.Message)], services,
         "stream pose declared twice"),
        (streams, [*services, dataclasses.replace(services[0], name="sim2", started="sometimes")],
         "service sim2 is started 'sometimes'"),
        (streams, [*services, services[0]], "service sim declared twice"),
    ]
    for bad_streams, bad_services, error in cases:
        with pytest.raises(ConfigError, match=error):
            dataflow.check(bad_streams, bad_services)
    dataflow.check(streams, services)  # the shipped one holds
    with pytest.raises(ConfigError, match="no stream 'posture'"):
        dataflow.stream("posture")
    with pytest.raises(ConfigError, match="no start condition"):
        dataflow.started_by_up("weekly")


def test_topics_are_the_declared_streams():
    keys = T.streams()
    assert list(keys) == [s.name for s in dataflow.STREAMS]
    for s in dataflow.STREAMS:
        assert getattr(T, s.name) == keys[s.name] == f"softsmith/flow0/{s.key}"
        assert T.message_type(keys[s.name]) is s.message
    assert SERVICES == dataflow.service_names()
    assert "reference" in SERVICES and "launcher" in SERVICES
    # a property per stream and no stream without one
    properties = {n for n, v in vars(Topics).items() if isinstance(v, property) and n != "prefix"}
    assert properties == set(keys)


def test_the_access_control_is_the_declared_publishers():
    from deploy.security import SERVICE_NAMES, access_control

    acl = access_control(T.robot)
    rules = {r["id"]: r for r in acl["rules"]}
    assert SERVICE_NAMES == dataflow.service_names()
    for name in dataflow.service_names():
        put = rules.get(f"own-{name}-publish", {}).get("key_exprs", [])
        assert sorted(put) == sorted(T.streams()[s] for s in dataflow.publishes(name)), name
        assert rules[f"own-{name}-config"]["key_exprs"] == [T.config(name)]
        assert rules[f"own-{name}-alive"]["key_exprs"] == [T.alive(name)]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects.pop("parties") == list(dataflow.service_names())
    assert subjects == {n: [n] for n in dataflow.service_names()}


# --- the launcher ---------------------------------------------------------------------------------------


def _up_args(*argv: str) -> argparse.Namespace:
    from deploy.launcher import add_up_arguments

    parser = argparse.ArgumentParser()
    add_up_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize("argv", [
    ("--lockstep", "--method", "ldn3"),
    ("--lockstep", "--method", "baseline", "--no-viz"),
    ("--method", "hist3", "--devices", "pty", "--external-reference"),
    ("--method", "baseline", "--devices", "real", "--devices-config", "robot.toml"),
    ("--method", "ldn3", "--devices", "real", "--devices-config", "robot.toml", "--no-viz", "--external-reference"),
    ("--lockstep", "--method", "ldn3", "--ros2"),
    ("--lockstep", "--method", "baseline", "--external-reference", "--reference-ros2"),
])
def test_the_launchers_plan_is_the_declared_services(argv, tmp_path):
    """Which services a run starts and in which order: those of the declaration whose condition the run meets,
    in its order (oracle: the conditions read from the arguments here), the device drivers last."""
    from deploy.launcher.plan import Plan
    from deploy.stack import DEVICE_DRIVERS

    args = _up_args(*argv)
    method = args.method
    config = with_run(load_run_config(), method=method, gain="low")
    devices = args.devices or "bus"
    plan = Plan(args, config, tmp_path, [], [], devices == "pty", "tcp/127.0.0.1:7447", real=devices == "real")
    assert set(plan.started_when()) == set(dataflow.STARTED_WHEN)
    met = {"always": True, "sim": devices != "real", "learned": method != "baseline", "viewer": "--no-viz" not in argv,
           "external_reference": "--external-reference" in argv and "--reference-ros2" not in argv,
           "ros2": "--ros2" in argv or "--reference-ros2" in argv, "drivers": devices in ("pty", "real")}
    expected = [s.name for s in dataflow.SERVICES if s.started is not None and met[s.started]]
    started = plan.services() + (list(DEVICE_DRIVERS) if plan.drivers else [])
    assert started == expected
    devices_paths = {"aurora": "/dev/pts/1", "dynamixel": "/dev/pts/2"}
    for name in started:  # each has its spec, running `softsmith <its command>`
        spec = plan.spec(name, devices_paths)
        assert spec.name == name and spec.args[0] == dataflow.service(name).command


def test_the_launchers_lists_are_derived():
    from deploy.launcher.watch import LOOP_SERVICES
    from deploy.stack import DEVICE_DRIVERS
    from deploy.supervision import SUPERVISED

    assert SUPERVISED == ("router", *dataflow.started_by_up())
    assert "launcher" not in SUPERVISED and "reference" in SUPERVISED
    assert DEVICE_DRIVERS == ("tracker", "servos")
    # the loop of docs/architecture.md ("One tick"): pose, command, applied goals, correction - and the router
    assert set(LOOP_SERVICES) == {"router", "sim", "tracker", "servos", "predictor", "controller"}


def test_every_service_is_a_softsmith_command():
    """The console script lists each service's command (asked of the installed script, wherever its registry is)."""
    script = Path(sys.executable).with_name("softsmith")
    out = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60, check=True).stdout
    listed = {line.split()[0] for line in out.splitlines() if line[:4] == "    " and line[4:5].strip()}
    assert {s.command for s in dataflow.SERVICES} <= listed, out


# --- the services' code ---------------------------------------------------------------------------------


class RecordingBus(MemoryBus):
    """A MemoryBus that records every publisher (key -> express) and subscription (keys) declared on it."""

    def __init__(self, hub: MemoryHub | None = None):
        super().__init__(hub)
        self.published: dict[str, set[bool]] = {}
        self.subscribed: set[str] = set()

    def publisher(self, key, *, express=False, recoverable=True):
        self.published.setdefault(key, set()).add(express)
        return super().publisher(key, express=express, recoverable=recoverable)

    def latest(self, key, *, wake=True):
        self.subscribed.add(key)
        return super().latest(key, wake=wake)

    def queue(self, key, capacity, *, wake=True, recover=False):
        self.subscribed.add(key)
        return super().queue(key, capacity, wake=wake, recover=recover)


def _declared(tmp_path: Path) -> dict[str, list[RecordingBus]]:
    """Service name -> the recording buses of every way it runs (the sim on the bus and behind devices)."""
    from core.devices.tables import ServosConfig, TrackerConfig
    from deploy.launcher.session import Session
    from services.controller.service import ControllerService
    from services.predictor.service import PredictorService
    from services.recorder.service import RecorderService
    from services.reference.service import ReferenceService
    from services.ros2.service import Ros2Bridge
    from services.servos.service import ServosService
    from services.sim.device_service import DeviceSimService, load_device_sim_config
    from services.sim.service import SimService
    from services.tracker.service import TrackerService
    from services.viz.service import VizParams, run_viz

    config = with_run(load_run_config([], ["protocol.duration_s=0.2"]), method="ldn3", gain="low")
    buses: dict[str, list[RecordingBus]] = {}

    def bus(name: str) -> RecordingBus:
        buses.setdefault(name, []).append(RecordingBus())
        return buses[name][-1]

    built = [
        SimService(bus("sim"), config, seed=0, lockstep=True, topics=T),
        PredictorService(bus("predictor"), config, lockstep=True, topics=T),
        ControllerService(bus("controller"), config, lockstep=True, topics=T),
        RecorderService(bus("recorder"), tmp_path / "run.mcap", topics=T),
        ReferenceService(bus("reference"), config, topics=T),
        Ros2Bridge(bus("ros2"), topics=T, zid="0" * 32, dt_s=config.arm.dt_s, take_reference=True),
        TrackerService(bus("tracker"), TrackerConfig(), topics=T),
        ServosService(bus("servos"), ServosConfig(), topics=T),
    ]
    device_config, servos, aurora = load_device_sim_config([CONFIG_DIR / "emulated.toml"],
                                                           ["protocol.duration_s=0.2"])
    built.append(DeviceSimService(bus("sim"), device_config, servos, aurora, seed=0, topics=T,
                                  link_dir=tmp_path / "dev"))
    Session(bus("launcher"), None, None, None, T, io.StringIO(), {})
    viz_bus, stop = bus("viz"), threading.Event()
    viz = threading.Thread(target=run_viz, args=(viz_bus, VizParams(robot=T.robot, rrd_path=str(tmp_path / "r.rrd")),
                                                stop), daemon=True)
    viz.start()
    deadline = time.monotonic() + DEADLINE_S
    while not viz_bus.alive(T.alive("viz")):  # its token is its last declaration
        assert time.monotonic() < deadline and viz.is_alive(), "the viewer service did not come up"
        time.sleep(0.02)
    stop.set()
    viz.join(DEADLINE_S)
    for service in built:
        service.close()
    return buses


def test_each_service_declares_what_the_dataflow_says(tmp_path):
    """Publishers (with the stream's QoS) and subscriptions of every service as built, against
    :func:`dataflow.publishes` / :func:`dataflow.subscribes`; the observers subscribe to the whole namespace."""
    buses = _declared(tmp_path)
    assert set(buses) == set(dataflow.service_names())
    name_of = {key: name for name, key in T.streams().items()}
    for service, recorded in buses.items():
        published: dict[str, set[bool]] = {}
        subscribed: set[str] = set()
        for b in recorded:  # the namespace's keys (the ROS 2 bridge's rmw_zenoh keys are checked in its tests)
            for key, express in b.published.items():
                if key.startswith(f"{T.prefix}/"):
                    published.setdefault(name_of[key], set()).update(express)
            subscribed |= {k for k in b.subscribed if k.startswith(f"{T.prefix}/")}
        assert sorted(published) == sorted(dataflow.publishes(service)), service
        for stream, express in published.items():
            assert express == {dataflow.stream(stream).qos.express}, (service, stream)
        if dataflow.service(service).observes_all:
            assert subscribed == {T.all()}, service
        else:
            assert sorted(name_of[k] for k in subscribed) == sorted(dataflow.subscribes(service)), service


def test_the_zenoh_bus_sends_with_the_streams_qos():
    with ZenohBus(BusConfig(mode="peer", connect=())) as bus:
        for s in dataflow.STREAMS:
            pub = bus.publisher(T.streams()[s.name], express=s.qos.express)
            assert pub._pub.priority == getattr(zenoh.Priority, s.qos.priority.upper()), s.name
            assert pub._pub.congestion_control == zenoh.CongestionControl.DROP == getattr(
                zenoh.CongestionControl, s.qos.congestion_control.upper()), s.name
    assert dataflow.stream("servo_command").qos.priority == "real_time"  # the command goes first
