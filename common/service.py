"""What every ``softsmith <service>`` process shares: arguments, signals, the bus, liveliness, status.

A service is a class with ``poll(now_s) -> bool`` (one pass of its loop: take what arrived, act,
publish; returns whether it did anything) and ``status() -> dict``; :func:`serve` runs it:

- opens the bus (``BusConfig`` + the ``SOFTSMITH_ZENOH_*`` environment), always closes it;
- declares the liveliness token ``softsmith/<robot>/<service>/alive`` and a queryable
  ``softsmith/<robot>/<service>/config`` answering the service's effective config and status as JSON;
- turns SIGINT / SIGTERM into a stop event (no work in the handler) and loops ``poll`` until it is set
  or the service says it is finished, sleeping briefly when a pass did nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from common.bus import Bus, BusConfig, open_bus
from common.topics import Topics

log = logging.getLogger("softsmith.service")

IDLE_SLEEP_S = 0.0002


class Service(Protocol):
    name: str
    finished: bool

    def poll(self, now_s: float) -> bool: ...

    def status(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every service takes (the run's config and the bus)."""
    parser.add_argument("--config", action="append", default=[], metavar="FILE",
                        help="TOML file(s) merged over config/default.toml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides")
    parser.add_argument("--robot", default="sim0", help="robot name: the key-expression namespace softsmith/<robot>")
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                        help="router endpoint(s) (default $SOFTSMITH_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (default: real time, 50 Hz)")


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    base = BusConfig(connect=tuple(args.connect)) if getattr(args, "connect", None) else BusConfig()
    return BusConfig.from_env(base)


def install_stop_signals(stop: threading.Event) -> None:
    def _handler(signum, _frame):  # only sets the event: no I/O, no locks in a signal handler
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def serve(
    make: Callable[[Bus], Service],
    *,
    bus_config: BusConfig,
    robot: str,
    stop: threading.Event | None = None,
    bus: Bus | None = None,
) -> Service:
    """Open the bus, build the service, announce it, loop until stopped or finished, close everything."""
    stop = stop or threading.Event()
    topics = Topics(robot)
    own_bus = bus is None
    bus = bus if bus is not None else open_bus(bus_config)
    service = None
    try:
        service = make(bus)
        bus.queryable(topics.config(service.name), lambda _payload: json.dumps(service.status()).encode())
        token = bus.liveliness_token(topics.alive(service.name))
        log.info("%s: up on %s", service.name, topics.prefix)
        last_query = 0.0
        while not stop.is_set() and not service.finished:
            now = time.monotonic()
            busy = service.poll(now)
            if now - last_query > 0.01:
                bus.poll_queries()
                last_query = now
            if not busy:
                time.sleep(IDLE_SLEEP_S)
        bus.poll_queries()
        token.close()
        log.info("%s: stopping (%s)", service.name, json.dumps(service.status()))
        return service
    finally:
        if service is not None:
            service.close()
        if own_bus:
            bus.close()
