"""What every ``softsmith <service>`` process shares: arguments, signals, the bus, liveliness, status.

A service is a class with ``poll(now_s) -> bool`` (one pass of its loop: take what arrived, act,
publish; returns whether it did anything), ``status() -> dict`` and optionally ``idle_wait_s(now_s)
-> float`` (how long it may sleep when nothing arrives: the time to its next deadline, e.g. the sim's
next tick); :func:`serve` runs it:

- opens the bus (``BusConfig`` + the ``SOFTSMITH_ZENOH_*`` environment), always closes it;
- declares the liveliness token ``softsmith/<robot>/<service>/alive`` and a queryable
  ``softsmith/<robot>/<service>/config`` answering the service's effective config and status as JSON;
- turns SIGINT / SIGTERM into a stop event (no work in the handler) and loops ``poll`` until it is set
  or the service says it is finished.

Idle waiting is event-driven: a pass that did nothing sleeps in :meth:`Bus.wait_activity` until a
sample arrives on any of the service's subscriptions, or until its ``idle_wait_s`` deadline
(:data:`DEFAULT_IDLE_WAIT_S` for a service that gives none; never longer than :data:`MAX_IDLE_WAIT_S`,
so config/status queries are answered within it). The loop used to poll every 0.2 ms instead: each
idle service then burned ~9 % of a core (controller and predictor measured idle, 2-core VM; now ~1 %),
a stack of eight half a core. The pose -> command latency stayed the same within noise
(``bench/bench_loop.py``: it is dominated by Zenoh's one-way transit, ~0.7 ms per hop on this VM).

**Passes on arrival.** A service whose class sets ``poll_on_arrival = True`` (the hot-path services:
sim, predictor, controller, and the bench's echo floor) has its pass run right on Zenoh's
receive thread when a sample arrives on one of its waking subscriptions
(:meth:`Bus.set_arrival_handler`), instead of the callback setting an event and the main thread waking
up to run it. Every pass, from either thread, holds the service's lock; the receive thread only
*tries* the lock (a pass already running on the main thread is left alone, and the flag it sets makes
the main loop pass again), so it never blocks. After its passes it wakes the main loop only when the
main loop must re-arm or look: the service is finished, a pass raised (re-raised by the main loop), the
first pass found nothing (the sample was not in its channel yet), or the service's next deadline
(``idle_wait_s``) is now earlier than the one the main loop sleeps to (e.g. the controller's wait for a
pending pose's correction). The main loop still runs the timers, the queries
and the stop. Why: each hop of the lockstep chain sim -> predictor -> controller -> sim paid one
thread hand-off (event, futex wake-up, GIL hand-over) on top of Zenoh's receive callback, which on
this 2-core VM, with five processes competing, was about a tenth of a millisecond per hop and more
under load (a raw three-process Zenoh ring: ~2500 round trips/s passing in the callback against
1200-2100 through a woken thread). What it bought, ``bench/bench_loop.py`` in A/B against the loop
before it (with the non-waking subscriptions of :mod:`common.bus`): with other jobs on both cores,
lockstep 180-310 -> 400-415 ticks/s and the predictor path's round trip 4.4 -> 3.6 ms; on a quiet
machine lockstep +6 % and the p99 latency -20 %, the median within the noise. Not for the viewer or the
recorder: a long pass on the receive thread holds up that session's other samples.

A ``get`` with a payload on the config queryable is a write: the payload (a JSON object) goes to the
service's ``configure(changes)`` if it has one (runtime switches such as the sim's fault injection),
and the reply is the status after the change; a service without ``configure`` rejects writes.

Per-service tables (``[controller_service]``, ``[predictor_service]``, ``[sim_service]``: the
:data:`SERVICE_SECTIONS`) sit in the same TOML files and ``--set`` overrides as the run's config; every
service is given all of them (the launcher passes one set of files and overrides) and
:func:`load_with_service_sections` builds the tables a service owns and sets the others aside.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

from common.bus import Bus, BusConfig, Publisher, open_bus
from common.config import apply_overrides, build, merge, read_toml
from common.errors import InputError
from common.topics import Topics

log = logging.getLogger("softsmith.service")

#: how long a pass that did nothing may sleep when the service names no deadline (s)
DEFAULT_IDLE_WAIT_S = 0.001
#: the longest idle sleep whatever the service says: queries wait at most this long (s)
MAX_IDLE_WAIT_S = 0.01

#: the per-service config tables (each built by its own service; see the module docstring); ``servos``
#: and ``tracker`` are the device services' tables
SERVICE_SECTIONS = ("controller_service", "predictor_service", "sim_service", "servos", "tracker")

T = TypeVar("T")


def load_with_service_sections(
    cls: type[T],
    paths: Iterable[str | Path],
    overrides: Iterable[str],
    sections: Mapping[str, type],
    *,
    defaults: Iterable[str | Path] = (),
) -> tuple[T, dict[str, Any]]:
    """``cls`` from ``defaults`` (those that exist), the TOML files in ``paths`` (in order) and the
    ``--set`` overrides, like :func:`common.config.load`, except the :data:`SERVICE_SECTIONS` tables:
    those named in ``sections`` are built into their dataclasses (unknown keys are errors as everywhere),
    the other services' tables are set aside. Returns ``(config, {section: params})``."""
    data: dict[str, Any] = {}
    for p in [*(d for d in defaults if Path(d).exists()), *paths]:
        data = merge(data, read_toml(p))
    data = apply_overrides(data, overrides)
    tables = {name: data.pop(name, {}) for name in {*SERVICE_SECTIONS, *sections}}
    own = {name: build(tp, tables[name], prefix=name) for name, tp in sections.items()}
    return build(cls, data), own


class CountingPublisher(Publisher):
    """A publisher that counts the payloads it sent (``count``), so a service can report what it
    published and a test can compare that with what the recorder wrote."""

    def __init__(self, publisher: Publisher) -> None:
        self.key = publisher.key
        self.count = 0
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload)
        self.count += 1

    def matched(self) -> bool:
        return self._publisher.matched()

    def close(self) -> None:
        self._publisher.close()


class Service(Protocol):
    name: str
    finished: bool

    def poll(self, now_s: float) -> bool: ...

    def status(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def idle_wait_for(service: Service, now_s: float) -> float:
    """How long the loop may sleep after an idle pass: the service's ``idle_wait_s`` (if it has one),
    clipped to [0, MAX_IDLE_WAIT_S]."""
    hint = getattr(service, "idle_wait_s", None)
    wait_s = DEFAULT_IDLE_WAIT_S if hint is None else hint(now_s)
    return min(MAX_IDLE_WAIT_S, max(0.0, wait_s))


#: the most passes one arrival runs on the receive thread before it leaves the rest to the main loop
MAX_ARRIVAL_PASSES = 8


class ArrivalPasses:
    """The arrival handler of a ``poll_on_arrival`` service (module docstring, "Passes on arrival").

    ``lock`` serialises every pass; ``deadline_s`` is the monotonic time the main loop sleeps to, set
    by the main loop under the lock; ``error`` is an exception a pass raised on the receive thread.
    """

    def __init__(self, service: Service) -> None:
        self.service: Service | None = service
        self.lock = threading.Lock()
        self.deadline_s = math.inf
        self.error: BaseException | None = None

    def __call__(self) -> bool:
        """Run passes now if no other pass is running; True when the main loop must wake."""
        service = self.service
        if service is None or not self.lock.acquire(blocking=False):
            return True
        try:
            for passes in range(MAX_ARRIVAL_PASSES):  # noqa: B007 - read after the loop
                now_s = time.monotonic()
                if not service.poll(now_s):
                    break
            else:
                return True  # still busy: the main loop carries on
            if passes == 0:
                return True  # the sample was not in its channel yet (see bus._Wakeup): the main loop looks
            if service.finished:
                return True
            return now_s + idle_wait_for(service, now_s) < self.deadline_s
        except BaseException as exc:  # noqa: BLE001 - handed to the main loop, which re-raises it
            self.error = exc
            return True
        finally:
            self.lock.release()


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


@contextlib.contextmanager
def stop_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """SIGINT and SIGTERM set ``stop`` inside the block; the previous handlers are back after it, so a
    service run inside another program (a test, a notebook) leaves that program's Ctrl-C as it was."""

    def _handler(signum, _frame):  # only sets the event: no I/O, no locks in a signal handler
        stop.set()

    previous = {signum: signal.signal(signum, _handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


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
    arrival: ArrivalPasses | None = None
    lock: contextlib.AbstractContextManager[Any] = contextlib.nullcontext()
    try:
        service = make(bus)
        bus.queryable(topics.config(service.name), lambda payload: _config_query(service, payload))
        token = bus.liveliness_token(topics.alive(service.name))
        if getattr(service, "poll_on_arrival", False):
            arrival = ArrivalPasses(service)
            lock = arrival.lock
            bus.set_arrival_handler(arrival)
        log.info("%s: up on %s", service.name, topics.prefix)
        last_query = 0.0
        while not stop.is_set() and not service.finished:
            now = time.monotonic()
            wait_s = 0.0
            with lock:
                busy = service.poll(now)
                if now - last_query >= MAX_IDLE_WAIT_S:
                    bus.poll_queries()
                    last_query = now
                if not busy:
                    wait_s = idle_wait_for(service, now)
                    if arrival is not None:
                        arrival.deadline_s = now + wait_s
            if arrival is not None and arrival.error is not None:
                raise arrival.error
            if wait_s > 0.0:
                bus.wait_activity(wait_s)
        _detach(bus, arrival)
        with lock:
            bus.poll_queries()
            token.close()
        log.info("%s: stopping (%s)", service.name, json.dumps(service.status()))
        return service
    finally:
        _detach(bus, arrival)  # also when the loop raised
        if service is not None:
            with lock:
                service.close()
        if own_bus:
            bus.close()


def _detach(bus: Bus, arrival: ArrivalPasses | None) -> None:
    """No more passes on the receive thread (idempotent): the stop's last steps run on the main thread."""
    if arrival is not None:
        bus.set_arrival_handler(None)
        arrival.service = None


def _config_query(service: Service, payload: bytes | None) -> bytes:
    """The config queryable: a read returns the status; a write (JSON object) goes to ``configure``."""
    if payload is not None:
        configure = getattr(service, "configure", None)
        if configure is None:
            raise InputError(f"{service.name} takes no runtime configuration")
        try:
            changes = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{service.name}: configuration is not JSON: {exc}") from exc
        if not isinstance(changes, dict):
            raise InputError(f"{service.name}: configuration must be a JSON object, "
                             f"got {type(changes).__name__}")
        configure(changes)
    return json.dumps(service.status()).encode()


def serve_args(args: argparse.Namespace, make: Callable[[Bus], Service]) -> int:
    """The body of every ``softsmith <service>`` command: SIGINT/SIGTERM stop the loop, the bus comes from
    the arguments and the environment, :func:`serve` runs the service. Returns the exit status (0)."""
    with stop_signals(threading.Event()) as stop:
        serve(make, bus_config=bus_config_from_args(args), robot=args.robot, stop=stop)
    return 0
