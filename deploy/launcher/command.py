"""``softsmith up`` itself (:func:`up`): the request resolved, the run folder and the stack made, the run on the
launcher's session, every process stopped in one place whatever happened, then the results."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from common.bus.zenoh_bus import ZenohBus
from common.errors import BusError
from common.topics import Topics
from core.run.config import gain_of, method_of
from deploy.launcher.arguments import resolve_request
from deploy.launcher.plan import Plan
from deploy.launcher.results import report, write_services
from deploy.launcher.session import Session
from deploy.security import make_deployment, robot_deployment
from deploy.stack import Stack, free_port, stack_zenoh_config, wait_port
from deploy.supervision import Supervisor


def up(args: argparse.Namespace) -> int:
    """Run ``softsmith up`` (:mod:`deploy.launcher`); returns its exit status (0, 3 for a run that did not finish,
    130 on Ctrl-C). Whatever ends the run - its end, Ctrl-C, an error - the supervisor stops restarting, every
    process is stopped and ``services.json`` written, once, in the ``finally``."""
    request = resolve_request(args)
    config = request.stack.run
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{method_of(config)}-{gain_of(config)}-seed{args.seed}"
    run_dir = Path(args.out) / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    joined = args.router is not None  # a router already running (shared by several robots), not our own
    port = 0 if joined else (args.port or free_port())
    topics = Topics(args.robot)
    plan = Plan(args, config, run_dir, request.paths, request.overrides, request.pty, endpoint="", real=request.real)
    # the lab's certificates (up --router --secure) name no peers: there the hot path goes through the lab's router
    peers = [] if joined and request.secure else plan.peers()
    deployment = None
    if request.secure and joined:  # the lab's deployment: this robot's parties <robot>.<service>
        deployment = robot_deployment(args.certs, args.robot)
    elif request.secure:  # a fresh CA per run: the keys live in the run folder (mode 0600), good for this run only
        deployment = make_deployment(run_dir / "certs", args.robot, hosts=("127.0.0.1",), days=2,
                                     extra_config=stack_zenoh_config(), peers=peers)
        deployment.ca.private_key.unlink()  # every certificate of the run is made: nothing more may be signed
        plan.deployment_router_config = str(deployment.config_files["router"])
    stack = Stack(run_dir, port, args.robot, deployment=deployment, peers=peers, router=args.router)
    plan.endpoint = stack.endpoint
    statuses: dict[str, dict[str, Any]] = {}
    supervisor = Supervisor(stack, request.stack.supervision, clock=time.monotonic,
                            on_change=lambda: write_services(run_dir, supervisor, statuses))
    out = sys.stderr if args.json else sys.stdout
    wall_start = time.monotonic()
    try:
        if not joined:
            supervisor.start(plan.spec("router"))
            if not wait_port(port, 20.0, stack.host):
                supervisor.poll()
                raise BusError(f"the router did not open {stack.endpoint}")
        with ZenohBus(stack.bus_config()) as bus:
            session = Session(bus, stack, supervisor, plan, topics, out, statuses)
            session.run(run_id, config.n_ticks, request.stack.supervision)
    except KeyboardInterrupt:
        print("softsmith up: interrupted, stopping the services", file=sys.stderr)
        return 130
    finally:
        supervisor.stopping()
        stack.stop()
        write_services(run_dir, supervisor, statuses)
    return report(request, session, time.monotonic() - wall_start)
