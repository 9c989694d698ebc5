"""The processes of one stack on this machine: a Zenoh router and the services, each a subprocess.

:class:`Stack` starts ``python -m deploy.cli <service> ...`` children with the stack's environment (the
router's endpoint in ``SOFTSMITH_ZENOH_CONNECT``, client mode, the stack's Zenoh transport settings; with a
secured deployment each child's own identity), logs each to ``logs/<name>.log`` and stops them in order:
the device drivers first (torque off while the servos are still there), then the other services, the
router last - SIGINT, then SIGKILL after :data:`STOP_TIMEOUT_S`. ``softsmith up`` (:mod:`deploy.launcher`),
the benches and the fault tests use it.

**The topology.** The stack's ``peers`` - the loop's services of a run (:data:`HOT_PATH`: sim, predictor,
controller, the reference publisher, or tracker and servos on the device side) - are Zenoh peers linked with
each other directly:
each listens on ``tcp/127.0.0.1:PORT`` (``tls/`` when secured) of its own and connects to every other one and
to the router, multicast and gossip scouting off, so the links are exactly these. A pose, a correction and a
command then take one hop, not two through the router, and keep flowing while the router restarts; the
router still carries everything to and from the other processes (the recorder, the viewer and the launcher -
clients of it - and other machines), since every peer is linked to it too. (A peer
linked to the router alone would get nothing from the others: without gossip the router does not broker
between peers; that is why every other process stays a client.) Both ends of a pair connect, so whichever
of them restarts, the link comes back by itself within :data:`RECONNECT`'s period.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import dataflow
from common.bus import ENV_CONFIG_FILE, ENV_CONNECT, ENV_LISTEN, ENV_MODE, BusConfig
from common.errors import BusError, ConfigError
from deploy.security import (
    MAX_TX_QUEUE_BATCHES,
    Deployment,
    merge_config,
    secure_bus_config,
    tx_queue_config,
    write_config,
)

STOP_TIMEOUT_S = 10.0
#: the services that own a device (started by ``up`` under :mod:`common.dataflow`'s "drivers"); stopped first
DEVICE_DRIVERS = dataflow.started_by_up("drivers")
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
#: how a peer or a client retries an endpoint it lost or has not reached yet: every 20 ms at first, backing off
#: to 250 ms (Zenoh's default, 1 s to 4 s, kept a restarted router or service unlinked for seconds; a
#: connection attempt on loopback costs next to nothing)
RECONNECT: dict[str, Any] = {"period_init_ms": 20, "period_max_ms": 250, "period_increase_factor": 2}

def _hot_path() -> tuple[str, ...]:
    """The services of the loop (:data:`HOT_PATH`): the hot path's publishers and every service ``up`` starts
    that publishes what one of them reads (the reference publisher: the controller's reference of each tick)."""
    loop = dataflow.hot_path_services()
    read = {s for name in loop for s in dataflow.subscribes(name)}
    feeding = {p for s in dataflow.STREAMS if s.name in read for p in s.publishers}
    return tuple(name for name in dataflow.started_by_up() if name in loop or name in feeding)


#: the services linked peer to peer on one machine (module docstring): sim, predictor, controller, reference,
#: tracker, servos
HOT_PATH = _hot_path()


def stack_zenoh_config() -> dict[str, Any]:
    """The Zenoh settings every process of a stack runs with (over its own; see :data:`TX_QUEUE_BATCHES` and
    :data:`RECONNECT`)."""
    return merge_config(tx_queue_config(TX_QUEUE_BATCHES), {"connect": {"retry": dict(RECONNECT)}})


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float, host: str = "127.0.0.1") -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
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

    With a ``deployment`` (:func:`deploy.security.make_deployment`) the router is the secured one on
    ``tls/127.0.0.1:PORT`` and a child named after a party of the deployment gets that party's
    identity (its Zenoh config file) in its environment. ``peers``: the services linked peer to peer (module
    docstring), each given a free port of its own on this machine's loopback now (:attr:`peer_endpoints`: peers are
    co-located); a secured stack's deployment must have made their files peers' (``make_deployment(peers=...)``).

    Where the processes run: ``host`` is the router's address (its endpoint ``tcp/HOST:PORT``; this machine's
    loopback by default), and ``placement`` maps a child's name to a command its ``python -m ...`` runs under -
    ``["ip", "netns", "exec", "lab-dev"]`` puts it in a network namespace (the lab-network test), a ``taskset`` or
    ``nice`` prefix pins or lowers it. The prefix must exec the command (so the pid is the service's own).
    ``router``: the endpoint of a router already running (``up --router``), which this stack joins.
    """

    def __init__(self, run_dir: Path, port: int, robot: str, *, deployment: Deployment | None = None,
                 peers: Sequence[str] = (), router: str | None = None, host: str = "127.0.0.1",
                 placement: dict[str, list[str]] | None = None) -> None:
        self.run_dir = run_dir
        self.port = port
        self.robot = robot
        self.deployment = deployment
        self.host = host
        self.placement = dict(placement or {})
        proto = "tls" if deployment is not None else "tcp"
        self.joined = router is not None
        self.endpoint = router or f"{proto}/{host}:{port}"
        if deployment is not None and set(peers) - set(deployment.peers):
            raise ConfigError(f"peers {sorted(set(peers) - set(deployment.peers))} have no peer's file in the "
                              f"deployment (make_deployment(peers=...))")
        self.peer_endpoints = {name: f"{proto}/127.0.0.1:{free_port()}" for name in peers}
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
                                     str(self.deployment.config_files["router"])], module="deploy.security")

    def bus_config(self) -> BusConfig:
        """The launcher's own session: a client of the router (as ``launcher`` when secured)."""
        if self.deployment is None:
            return BusConfig(mode="client", connect=(self.endpoint,), zenoh_config_file=self.zenoh_config_file)
        return secure_bus_config(self.deployment.config_files["launcher"], connect=[self.endpoint])

    def start(self, name: str, args: list[str], *, env: dict[str, str] | None = None,
              module: str = "deploy.cli") -> Child:
        """Start ``python -m module *args`` as child ``name`` (log in logs/<name>.log); ``env`` adds to or
        overrides the stack's environment for this child only (e.g. its own TLS config file)."""
        argv = [*self.placement.get(name, ()), sys.executable, "-m", module, *args]
        child = Child(name, argv, log_path=self.run_dir / "logs" / f"{name}.log")
        child_env = dict(self.env)
        if self.deployment is not None and name in self.deployment.config_files and name != "router":
            child_env.update(self.deployment.env(name, self.endpoint))
        child_env.update(self.peer_env(name))
        child_env.update(env or {})
        with child.log_path.open("ab") as log_file:  # append: a restarted child keeps its earlier log
            child.proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=child_env,
                                          stdin=subprocess.DEVNULL)
        self.children.append(child)
        return child

    def peer_env(self, name: str) -> dict[str, str]:
        """The session of peer ``name`` ({} for a client of the router): peer mode, its own listen endpoint,
        and the router and every other peer to connect to."""
        own = self.peer_endpoints.get(name)
        if own is None:
            return {}
        others = [e for n, e in self.peer_endpoints.items() if n != name]
        return {ENV_MODE: "peer", ENV_LISTEN: own, ENV_CONNECT: ",".join([self.endpoint, *others])}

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
        # then the other services (they close their sessions), the router last - every router process: a
        # supervised stack may have restarted it, so it is found by name, not by being the first child
        routers = [c for c in self.children if c.name == "router"]
        drivers = [c for c in self.children if c.name in DEVICE_DRIVERS]
        others = [c for c in self.children if c not in routers and c not in drivers]
        for group in (drivers, others, routers):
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
