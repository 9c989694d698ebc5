"""Several robots on one router: ``softsmith up --robot NAME --router tcp/HOST:PORT`` joins a router already running;
two runs of different robots on it at once do not see each other and give the numbers each gives alone, to the bit
(lockstep); with a deployment of several robots (``deploy.security`` ``--robot a --robot b``) a party of robot a
cannot publish on robot b's streams; ``softsmith alive --robot`` checks one robot and names an unknown one.

Oracles: each robot's run alone on its own router (the same config and seed), the recordings' keys, the router's
access control seen from real TLS sessions, the liveliness tokens a test declares itself.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from launch import run_softsmith, run_up, softsmith_env, start_softsmith
from waiting import process_running, wait_for

from common import messages as msg
from common.bus import BusConfig
from common.bus.zenoh_bus import ZenohBus
from common.errors import ConfigError
from common.topics import Topics
from core.run.trace import ARRAYS
from deploy.security import lab_access_control, make_deployment, robot_deployment, run_secure_router, secure_bus_config
from deploy.stack import free_port, wait_port
from services.recorder.mcap_io import read_mcap

DEADLINE_S = 10.0
RUN = ("--lockstep", "--method", "baseline", "--gain", "medium", "--duration", "3", "--no-viz", "--seed", "3")


def _trace(run_dir: str) -> dict[str, np.ndarray]:
    with np.load(Path(run_dir) / "trace.npz", allow_pickle=False) as data:
        return {name: data[name] for name in ARRAYS}


@pytest.fixture
def shared_router(tmp_path):
    """A softsmith router in a process of its own on a free loopback port (the lab's router); its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with (tmp_path / "router.log").open("w") as log:
        proc = start_softsmith("router", "--listen", endpoint, stdout=log, stderr=subprocess.STDOUT)
        assert wait_port(port, 20.0), "the router did not open its port"
        yield endpoint, proc
        proc.terminate()
        proc.wait(20)


def test_two_robots_on_one_router_give_each_ones_numbers_and_do_not_see_each_other(shared_router, tmp_path, up):
    endpoint, router = shared_router
    alone = {robot: run_up("--robot", robot, *RUN, "--out", str(tmp_path / f"alone-{robot}")) for robot in ("ra", "rb")}
    runs = {"ra": up("--robot", "ra", "--router", endpoint, "--ros2", *RUN, "--out", str(tmp_path / "shared-ra")),
            "rb": up("--robot", "rb", "--router", endpoint, *RUN, "--out", str(tmp_path / "shared-rb"))}
    with ZenohBus(BusConfig(connect=(endpoint,))) as watcher:  # both runs on the router at one moment
        both = [Topics(robot).alive("controller") for robot in runs]
        assert wait_for(lambda: watcher.wait_alive(both, 0.1), 120.0, None), "the two runs never ran at the same time"
    shared = {robot: process.summary() for robot, process in runs.items()}
    process_running(router)()  # the lab's router outlived both runs: up joined it, and stopped only its own
    for robot in ("ra", "rb"):
        ours, theirs = _trace(shared[robot]["run_dir"]), _trace(alone[robot]["run_dir"])
        for name in ARRAYS:
            assert ours[name].tobytes() == theirs[name].tobytes(), (robot, name)  # to the bit (NaN where no data)
        other = "rb" if robot == "ra" else "ra"
        keys = {key for key, _, _ in read_mcap(Path(shared[robot]["run_dir"]) / "run.mcap")}
        assert keys and all(k.startswith(f"softsmith/{robot}/") for k in keys), keys - {f"softsmith/{robot}/"}
        assert not any(f"/{other}/" in k for k in keys)
    services = {s["name"]: s for s in json.loads((Path(shared["ra"]["run_dir"]) / "services.json").read_text())}
    published = services["ros2"]["status"]["published"]  # up --ros2 ran the bridge beside the run: a sample a tick
    ticks = len(_trace(shared["ra"]["run_dir"])["pose"])
    assert published["/softsmith/ra/tip_pose"] == published["/softsmith/ra/servo_command"] == ticks == 150


def test_up_checks_the_router_options():
    for argv, error in [(("--router", "udp/1.2.3.4:7447"), "explicit"),
                        (("--router", "tcp/127.0.0.1:7447", "--port", "9000"), "--port"),
                        (("--router", "tls/127.0.0.1:7447"), "--secure"),
                        (("--router", "tcp/127.0.0.1:7447", "--secure"), "tls/"),
                        (("--router", "tls/127.0.0.1:7447", "--secure"), "--certs"),
                        (("--certs", "x"), "--certs"),
                        (("--domain-id", "3"), "--domain-id"),
                        (("--ros2", "--robot", "arm-1"), "ROS 2 name")]:
        result = run_softsmith("up", "--lockstep", *argv, timeout_s=60)
        assert result.returncode == 2 and error in result.stderr, (argv, result.stderr[-500:])


# --- access control of several robots --------------------------------------------------------------------


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A deployment of robots ra and rb and its secured router in a thread: (directory, endpoint)."""
    d = tmp_path_factory.mktemp("lab")
    make_deployment(d, "ra", robots=("ra", "rb"))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=run_secure_router, args=([endpoint], d / "router.json5", stop),
                              kwargs={"ready": ready}, daemon=True)
    thread.start()
    assert ready.wait(DEADLINE_S)
    yield d, endpoint
    stop.set()
    thread.join(DEADLINE_S)


def _session(d: Path, robot: str, service: str, endpoint: str) -> ZenohBus:
    return ZenohBus(secure_bus_config(robot_deployment(d, robot).config_files[service], connect=[endpoint]))


def _command(tick: int) -> bytes:
    return msg.encode(msg.ServoCommand(tick, 0, goal_rad=[0.5] * 6))


def test_a_party_of_robot_a_cannot_publish_on_robot_bs_streams(lab):
    """ra's controller puts a command on rb's servos/command, then one on its own: rb's servos never get the first
    (the router drops it at ingress, before it handles the second), ra's servos get the second; rb's own controller's
    command reaches rb's servos."""
    d, endpoint = lab
    a, b = Topics("ra"), Topics("rb")
    with _session(d, "ra", "controller", endpoint) as a_ctl, _session(d, "ra", "servos", endpoint) as a_servos, \
            _session(d, "rb", "controller", endpoint) as b_ctl, _session(d, "rb", "servos", endpoint) as b_servos:
        a_in, b_in = a_servos.queue(a.servo_command, 64), b_servos.queue(b.servo_command, 64)
        own, foreign = a_ctl.publisher(a.servo_command), a_ctl.publisher(b.servo_command)
        b_own = b_ctl.publisher(b.servo_command)
        wait_for(lambda: own.matched() and b_own.matched(), DEADLINE_S, "the servos' subscriptions")
        for tick in range(5):
            foreign.put(_command(tick))
        own.put(_command(99))
        assert [msg.decode(p, msg.ServoCommand).tick for _, p in a_in.wait(DEADLINE_S)] == [99]
        b_own.put(_command(7))
        got = wait_for(lambda: b_in.drain() or None, DEADLINE_S, "rb's own command")
        assert [msg.decode(p, msg.ServoCommand).tick for _, p in got] == [7]  # and none of ra's five


def test_the_lab_acl_is_each_robots_scoped_block():
    acl = lab_access_control(("ra", "rb"))
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["ra.controller"] == ["ra.controller"] and subjects["rb.controller"] == ["rb.controller"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["ra.own-controller-publish"]["key_exprs"] == sorted([Topics("ra").servo_command,
                                                                      Topics("ra").controller_state])
    assert rules["rb.own-ros2-foreign-publish"]["key_exprs"] == ["*/softsmith/rb/**"]
    assert len(rules) == len(acl["rules"])  # every id once: the two blocks merge without a clash
    with pytest.raises(ConfigError):
        lab_access_control(("ra", "ra"))
    with pytest.raises(ConfigError, match="no credentials of robot 'rc'"):
        robot_deployment(Path("/nonexistent"), "rc")


# --- alive --robot ---------------------------------------------------------------------------------------


def test_alive_checks_one_robot_and_names_an_unknown_one(router):
    a = Topics("ra")
    with ZenohBus(BusConfig(connect=(router,))) as bus:
        token = bus.liveliness_token(a.alive("controller"))
        ok = run_softsmith("alive", "--connect", router, "--robot", "ra", timeout_s=60)
        assert ok.returncode == 0 and "robot ra" in ok.stdout, ok
        unknown = run_softsmith("alive", "--connect", router, "--robot", "rz", "--timeout", "0.5", timeout_s=60)
        assert unknown.returncode == 1 and "unknown robot 'rz'" in unknown.stdout and "ra" in unknown.stdout, unknown
        missing = run_softsmith("alive", "--connect", router, "--robot", "ra", "--timeout", "0.5", "sim", timeout_s=60)
        assert missing.returncode == 1 and "not alive: sim (robot ra" in missing.stdout, missing
        token.close()


@pytest.mark.faults
def test_a_secured_lab_router_runs_one_robots_stack_and_its_ros2_bridge(tmp_path, up):
    """``up --robot ra --router tls/... --secure --certs DIR --ros2`` on a router of the deployment of ra and rb (a
    process of its own): the run completes with robot ra's parties, and the bridge's rmw_zenoh samples get through
    the router's access control to a subscriber on ra's ROS 2 keys."""
    d = tmp_path / "certs"
    make_deployment(d, "ra", robots=("ra", "rb"))
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    with (tmp_path / "router.log").open("w") as log:
        router = subprocess.Popen([sys.executable, "-m", "deploy.security", "router", "--listen", endpoint,
                                   "--zenoh-config", str(d / "router.json5")], env=softsmith_env(), stdout=log,
                                  stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            assert wait_port(port, 20.0)
            with _session(d, "ra", "ros2", endpoint) as ros_side:
                samples = ros_side.queue("0/softsmith/ra/tip_pose/**", 100_000, wake=False)
                run = up("--robot", "ra", "--router", endpoint, "--secure", "--certs", str(d), "--ros2", *RUN,
                         "--out", str(tmp_path / "runs"))
                summary = run.summary()
                received = wait_for(lambda: len(samples.drain()) or None, DEADLINE_S, "the bridge's samples")
            assert summary["run"]["complete"] and received > 0
        finally:
            router.terminate()
            router.wait(20)
