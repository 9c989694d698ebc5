"""``softsmith alive [SERVICE ...] [--robot NAME]``: the healthcheck of a stack (docker-compose, systemd, a lab's
monitor).

Exit 0 when a client session to the router opens and every named service's liveliness token is there, 1
otherwise, with one line saying which. ``--robot NAME`` without services checks that robot: some service of it is
alive on the router. A robot of which no service is alive - a name nobody runs on that router - is said to be
unknown, with the robots that are there (a router shared by several robots: ``docs/lab-deployment.md``).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping

from common.bus import DEFAULT_ENDPOINT, ENV_CONFIG_FILE, ENV_CONNECT, BusConfig
from common.bus.zenoh_bus import ZenohBus
from common.errors import BusError, ConfigError
from common.topics import NAMESPACE, Topics


def add_alive_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("services", nargs="*", metavar="SERVICE",
                        help="services whose liveliness token must be present (none: only the router)")
    parser.add_argument("--robot", default=None,
                        help="robot name: the namespace softsmith/<robot> (default sim0 with services; without "
                        "services: check that this robot has a service alive)")
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                        help=f"router endpoint(s) (default ${ENV_CONNECT} or {DEFAULT_ENDPOINT})")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="how long to wait (default 3 s)")


def alive_bus_config(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> BusConfig:
    """The check's session: a client whatever SOFTSMITH_ZENOH_MODE says; its endpoints ``--connect``, else
    SOFTSMITH_ZENOH_CONNECT, else the default (the command line wins); SOFTSMITH_ZENOH_CONFIG_FILE's Zenoh config."""
    env = os.environ if environ is None else environ
    connect = args.connect or [e.strip() for e in env.get(ENV_CONNECT, DEFAULT_ENDPOINT).split(",") if e.strip()]
    return BusConfig(mode="client", connect=tuple(connect), connect_timeout_ms=int(args.timeout * 1000),
                     zenoh_config_file=env.get(ENV_CONFIG_FILE, "").strip())


def alive(args: argparse.Namespace) -> int:
    """Exit 0 if a client session to the router opens and every named service is alive, else 1.

    Always a client, whatever SOFTSMITH_ZENOH_MODE says (the router's container checks the router
    through its own listen endpoint); endpoints from ``--connect``, else SOFTSMITH_ZENOH_CONNECT. In a TLS
    deployment SOFTSMITH_ZENOH_CONFIG_FILE names the Zenoh config with the checking party's certificate
    (the service's own file in its container); the endpoints are then ``tls/HOST:PORT``.
    """
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be > 0, got {args.timeout}")
    robot = args.robot or "sim0"
    topics = Topics(robot)
    keys = [topics.alive(name) for name in args.services]
    if args.robot is not None and not keys:
        keys = [topics.alive_all()]  # some service of the robot
    config = alive_bus_config(args)
    router = ", ".join(config.connect)
    try:
        with ZenohBus(config) as bus:
            if bus.wait_alive(keys, timeout_s=args.timeout):
                what = ", ".join(args.services) if args.services else f"robot {robot}" if keys else ""
                print(f"alive: router {router}" + (f"; {what}" if what else ""))
                return 0
            missing = [name for name, key in zip(args.services, keys, strict=False) if not bus.alive(key)]
            known = bus.alive(topics.alive_all())  # the liveliness watch: reliable, where a get may miss a token
            robots = set() if known else robots_alive(bus)
    except BusError as exc:
        print(f"not alive: router {router} does not answer ({exc})")
        return 1
    if not known:
        print(f"not alive: unknown robot {robot!r}: no service of it is alive on router {router} (robots there: "
              f"{', '.join(sorted(robots)) or 'none'})")
        return 1
    print(f"not alive: {', '.join(missing) or 'a token came and went'} (robot {robot}, router {router})")
    return 1


def robots_alive(bus: ZenohBus) -> set[str]:
    """The robots of which some service's liveliness token is on the router (``softsmith/<robot>/*/alive``), as a
    liveliness get finds them (the list an unknown robot's message gives, not the verdict)."""
    replies = bus.session.liveliness().get(f"{NAMESPACE}/*/*/alive", timeout=1.0)
    out = set()
    for reply in replies:
        if reply.ok is not None:
            chunks = str(reply.ok.key_expr).split("/")
            if len(chunks) == 4:
                out.add(chunks[1])
    return out
