"""What every ``softsmith <service>`` process shares: the service base class, its loop, arguments, signals.

A service subclasses :class:`Service`: ``poll(now_s) -> bool`` (one pass of its loop: take what arrived,
act, publish; returns whether it did anything), ``status() -> dict``, and where it needs them
``idle_wait_s(now_s)`` (how long it may sleep when nothing arrives: the time to its next deadline, e.g.
the sim's next tick), ``configure(changes)`` (runtime switches) and ``close()``. :func:`serve` runs it:

- opens the bus (:meth:`~common.bus.BusConfig.resolve`: the defaults <- ``SOFTSMITH_ZENOH_*`` <- ``--connect``), always
  closes it;
- declares the liveliness token ``softsmith/<robot>/<service>/alive`` and a queryable
  ``softsmith/<robot>/<service>/config`` answering the service's status as JSON; a ``get`` with a
  payload (a JSON object) is a write that goes to ``configure`` (the reply is the status after it);
- turns SIGINT / SIGTERM into a stop event (no work in the handler) and loops ``poll`` until it is set
  or the service says it is finished.

Idle waiting is event-driven: a pass that did nothing sleeps in :meth:`Bus.wait_activity` until a sample
arrives on a waking subscription, or until its ``idle_wait_s`` deadline (never longer than
:data:`MAX_IDLE_WAIT_S`, so config/status queries are answered within it). A service with
``poll_on_arrival = True`` (the hot path: sim, predictor, controller) has its passes run on Zenoh's receive
thread as the sample arrives (:class:`ArrivalPasses`). The concurrency model - which thread runs what,
what the locks guard, and the measurements behind the choice - is written down once, in
``docs/architecture.md`` ("Concurrency").
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from common.bus import Bus, BusConfig, Publisher, open_bus
from common.config import add_config_arguments
from common.errors import InputError
from common.topics import Topics

log = logging.getLogger("softsmith.service")

#: how long a pass that did nothing may sleep when the service names no deadline (s)
DEFAULT_IDLE_WAIT_S = 0.001
#: the longest idle sleep whatever the service says: queries wait at most this long (s)
MAX_IDLE_WAIT_S = 0.01

class CountingPublisher(Publisher):
    """A publisher that counts the payloads it sent (``count``), so a service can report what it
    published and a test can compare that with what the recorder wrote."""

    def __init__(self, publisher: Publisher) -> None:
        self.key = publisher.key
        self.count = 0
        self._publisher = publisher

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        self._publisher.put(payload, attachment=attachment)
        self.count += 1

    def matched(self) -> bool:
        return self._publisher.matched()

    def close(self) -> None:
        self._publisher.close()


class Service:
    """Base of every service run by :func:`serve` (module docstring). ``name`` names its liveliness token and
    config queryable; ``finished`` ends the loop; ``poll_on_arrival`` runs its passes on the receive thread."""

    name: str = ""
    finished: bool = False
    poll_on_arrival: bool = False

    def poll(self, now_s: float) -> bool:
        """One pass of the loop; True when it did something (the loop then passes again at once)."""
        raise NotImplementedError

    def status(self) -> dict[str, Any]:
        """The service's state and counters, as JSON-able data (the config queryable's answer)."""
        raise NotImplementedError

    def idle_wait_s(self, now_s: float) -> float:
        """How long the loop may sleep after a pass that did nothing (the time to the next deadline)."""
        return DEFAULT_IDLE_WAIT_S

    def configure(self, changes: dict[str, Any]) -> None:
        """Apply runtime settings written through the config queryable; a service without any refuses."""
        raise InputError(f"{self.name} takes no runtime configuration")

    def close(self) -> None:
        """Release what the service holds (devices, threads); the bus is closed by :func:`serve`."""


def idle_wait_for(service: Service, now_s: float) -> float:
    """How long the loop may sleep after an idle pass: ``idle_wait_s`` clipped to [0, MAX_IDLE_WAIT_S]."""
    return min(MAX_IDLE_WAIT_S, max(0.0, service.idle_wait_s(now_s)))


#: the most passes one arrival runs on the receive thread before it leaves the rest to the main loop
MAX_ARRIVAL_PASSES = 8


class ArrivalPasses:
    """The arrival handler of a ``poll_on_arrival`` service (docs/architecture.md, "Concurrency").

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
    """The arguments every service takes (the config files and overrides, the robot, the bus, the clock)."""
    add_config_arguments(parser)
    add_robot_argument(parser)
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                        help="router endpoint(s) (default $SOFTSMITH_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock (default: real time, 50 Hz)")


def add_robot_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="sim0",
                        help="robot name: the key-expression namespace softsmith/<robot> (default sim0)")


def bus_config_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> BusConfig:
    """The service's session: the defaults <- SOFTSMITH_ZENOH_* <- ``--connect`` (:meth:`BusConfig.resolve`)."""
    return BusConfig.resolve(getattr(args, "connect", None) or (), environ)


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
        # What is alive now (the imported libraries, the compiled kernels, the service) stays alive: moved out of
        # the collector's generations, so a full collection while the loop runs scans only what the loop made
        # since, not the hundreds of thousands of objects numba and scipy leave (a pass over those takes tens of
        # milliseconds, on whichever tick it falls).
        gc.collect()
        gc.freeze()
        bus.queryable(topics.config(service.name), lambda payload: _config_query(service, payload))
        token = bus.liveliness_token(topics.alive(service.name))
        if service.poll_on_arrival:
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
        try:
            changes = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{service.name}: configuration is not JSON: {exc}") from exc
        if not isinstance(changes, dict):
            raise InputError(f"{service.name}: configuration must be a JSON object, "
                             f"got {type(changes).__name__}")
        service.configure(changes)
    return json.dumps(service.status()).encode()


def serve_args(args: argparse.Namespace, make: Callable[[Bus], Service]) -> int:
    """The body of every ``softsmith <service>`` command: SIGINT/SIGTERM stop the loop, the bus comes from
    the arguments and the environment, :func:`serve` runs the service. Returns the exit status (0)."""
    with stop_signals(threading.Event()) as stop:
        serve(make, bus_config=bus_config_from_args(args), robot=args.robot, stop=stop)
    return 0
