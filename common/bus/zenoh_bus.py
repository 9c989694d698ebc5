"""The :class:`~common.bus.interface.Bus` on Eclipse Zenoh: the one module that imports zenoh.

How the interface maps onto Zenoh (semantics in :mod:`common.bus`):

- ``latest`` is a ``RingChannel(1)`` subscriber, ``queue`` a ``FifoChannel(capacity)`` one; samples are taken
  from the caller's thread (``try_recv``). Zenoh's ``recv()`` has no timeout, so ``wait`` sleeps on a
  ``threading.Event`` that a second, callback subscriber on the same key sets (:class:`_Wakeup`; it also
  sets the session's activity flag and calls the arrival handler). ``wake=False`` declares no such callback.
- Publishers are declared with the QoS of :mod:`common.bus.qos`: ``DATA`` (``CongestionControl.DROP``,
  ``Priority.DATA``), or with ``express=True`` ``EXPRESS`` (express, ``Priority.REAL_TIME``, ``DROP``).
- Recovery (``zenoh.ext``): every publisher is an *advanced publisher* - it numbers its samples (sample-miss
  detection), keeps its last :data:`CACHE_SAMPLES` in a cache that answers queries, and sends a heartbeat with its
  newest number every :data:`HEARTBEAT_S` when that changed. A ``queue(..., recover=True)`` is an *advanced
  subscriber* with heartbeat recovery: a gap in a publisher's numbers (a router restart, a link down, a
  stopped router whose queues overflowed) holds the later samples back, asks the publisher's cache for the
  missing ones and delivers everything in order; what the cache no longer holds is delivered as a gap, which
  :meth:`_ZenohQueue.drain_received` counts from the numbers (``missed_before``). A sample that came from the
  cache is told by its congestion control: the cache replies with ``BLOCK`` (Zenoh's default for replies, set
  explicitly), live samples are sent with ``DROP`` (both QoS). Plain subscriptions (the hot path's) see the
  live samples only, as before. Cost and bound: ``python -m bench recovery``, docs/lab-deployment.md.
- Always ``drain`` a queue: a full ``FifoChannel`` blocks the session's receive thread, which stalls every
  subscription of that session (reproduced), not just the full one.
- ``wait_matched`` says a matching subscriber is declared; samples put in the first moments after a fresh
  declaration were still seen lost while Zenoh's routes settle (tests warm up with a probe).
- Liveliness: the first ``alive``/``wait_alive`` on a key declares a liveliness subscriber with history that
  the bus keeps, so later answers are event-driven and instant; while it has heard nothing, ``alive`` also
  asks a liveliness get (which alone misses a live token now and then).
- Errors from Zenoh become :class:`~common.errors.BusError` naming what failed.

Always close a bus (``with open_bus(cfg) as bus:``): a Zenoh session left open can hang the process at
exit; a bus left open is closed at exit (atexit). Never fork after opening one (use subprocesses).
"""

from __future__ import annotations

import atexit
import json
import logging
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import zenoh
import zenoh.ext as zext

from common.bus.config import BusConfig, zenoh_config_entries
from common.bus.interface import (
    Bus,
    Handler,
    Latest,
    PendingQuery,
    Publisher,
    Queryable,
    QueryError,
    Queue,
    Received,
    ServeFailure,
    Token,
    check_capacity,
    check_payload,
    poll_until,
    serve_query,
)
from common.bus.keyexpr import check_key
from common.bus.qos import qos_of
from common.errors import BusError, ConfigError

log = logging.getLogger("softsmith.bus")

# a waiter woken by a notification polls this long for the sample to show up in the channel (s)
_WAKE_RACE_S = 0.002
# a waiter re-checks its channel at least this often, notification or not (s)
_RECHECK_S = 0.05
# GIL yields a woken waiter tries before backing off
_WAKE_SPINS = 20
_POLL_MIN_S = 0.00005
# capacity of the channel a queryable's queries wait in until poll_queries()
_QUERY_CHANNEL_CAPACITY = 64
# bound of a liveliness get() in alive()
_ALIVE_GET_TIMEOUT_S = 1.0
# how long the first alive(key) waits for the liveliness history after an empty get
_ALIVE_SETTLE_S = 0.02
_LIVELINESS_CHANNEL_CAPACITY = 1024
# marks error replies made by a softsmith queryable (Zenoh's own timeout replies are zenoh/bytes)
_ERR_ENCODING = "text/plain;softsmith-error"
#: samples each publisher keeps for a recovering subscriber (its cache's bound, per publisher): 10.24 s of a
#: 50 Hz stream, several times the outage of a router restart (about 1 s) or a 2 s link loss; what it costs in
#: memory: ``python -m bench recovery`` (docs/lab-deployment.md)
CACHE_SAMPLES = 512
#: a publisher's heartbeat period (s): its newest sample number, sent when it changed, so a recovering
#: subscriber also finds out that the *last* samples of a stream that went quiet were lost
HEARTBEAT_S = 0.5
# the congestion control of the samples a publisher's cache replies with (what tells them from live ones)
_RECOVERED_CC = zenoh.CongestionControl.BLOCK


def zenoh_config(config: BusConfig) -> zenoh.Config:
    """A ``zenoh.Config`` for ``config`` (inspect with ``get_json(key)``): ``zenoh_config_file`` if set
    (a missing or invalid file is a ConfigError), then :func:`zenoh_config_entries` over it."""
    if config.zenoh_config_file:
        try:
            conf = zenoh.Config.from_file(config.zenoh_config_file)
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ConfigError(f"bus.zenoh_config_file {config.zenoh_config_file!r}: {exc}") from exc
    else:
        conf = zenoh.Config()
    for key, value in zenoh_config_entries(config).items():
        conf.insert_json5(key, json.dumps(value))
    return conf




class _ZenohPublisher(Publisher):
    """An advanced publisher (module docstring: recovery) with the QoS of ``express``; with
    ``cache_samples == 0`` a plain one (what a bench compares the cache with)."""

    def __init__(self, bus: ZenohBus, key: str, express: bool, cache_samples: int):
        self.key = key
        self._bus = bus
        self._probe: Any = None
        qos = qos_of(express)
        options = dict(congestion_control=getattr(zenoh.CongestionControl, qos.congestion_control.upper()),
                       priority=getattr(zenoh.Priority, qos.priority.upper()), express=qos.express)
        if cache_samples > 0:
            self._pub = bus._call(
                f"declare publisher {key}", zext.declare_advanced_publisher, bus._session, key, **options,
                cache=zext.CacheConfig(cache_samples,
                                       replies_config=zext.RepliesConfig(congestion_control=_RECOVERED_CC)),
                sample_miss_detection=zext.MissDetectionConfig(sporadic_heartbeat=HEARTBEAT_S))
        else:
            self._pub = bus._call(f"declare publisher {key}", bus._session.declare_publisher, key, **options)

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        data = check_payload(payload)
        if attachment is None:
            self._bus._call(f"put on {self.key}", self._pub.put, data)
        else:
            self._bus._call(f"put on {self.key}", self._pub.put, data, attachment=check_payload(attachment))

    def matched(self) -> bool:
        # zenoh-python's advanced publisher reports no matching status: a plain publisher on the same key (never
        # put on; declared at the first question) answers the same one
        if self._probe is None and not hasattr(self._pub, "matching_status"):
            self._probe = self._bus._call(f"declare publisher {self.key}", self._bus._session.declare_publisher,
                                          self.key)
        source = self._probe if self._probe is not None else self._pub
        return bool(self._bus._call(f"matching status of {self.key}", lambda: source.matching_status.matching))

    def close(self) -> None:
        if self._probe is not None:
            self._bus._undeclare(self._probe)
        self._bus._undeclare(self._pub, self)


class _Wakeup:
    """A second subscriber on the same key whose only job is to set an Event, so a waiting thread
    wakes when a sample arrives instead of polling. The data itself stays in the channel; the
    callback calls no Zenoh API and does not block, and runs no user code except the bus's arrival
    handler, if one is installed (``Bus.set_arrival_handler``; it must not block or raise).

    It runs directly on Zenoh's receive thread (``indirect=False``): the default indirect callback
    runs on a Python thread that keeps the interpreter from exiting when a session is left open
    (reproduced: a crashing service hung at exit). The cost is that delivery to this session waits
    for the GIL while another thread of the process runs Python (at most the 5 ms switch interval).
    Should a wake-up find no data yet, the waiter yields and then polls for up to ``_WAKE_RACE_S``;
    it also re-checks every ``_RECHECK_S``, notification or not.
    """

    def __init__(self, bus: ZenohBus, key: str):
        self.event = threading.Event()
        self._bus = bus
        self._activity = bus._activity
        self._sub = bus._call(
            f"subscribe {key}",
            bus._session.declare_subscriber,
            key,
            zenoh.handlers.Callback(self._notify, indirect=False),
        )

    def _notify(self, _sample: Any) -> None:
        self.event.set()
        handler = self._bus._arrival_handler
        if handler is None or handler():
            self._activity.set()

    def wait(self, fn: Callable[[], Any], timeout_s: float) -> Any:
        """Call ``fn`` until it returns non-None, sleeping on the event in between, up to ``timeout_s``."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            self.event.clear()  # clear before checking, so a sample arriving now is not missed
            value = fn()
            if value is not None:
                return value
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            if self.event.wait(min(remaining, _RECHECK_S)):
                value = self._after_wakeup(fn, min(_WAKE_RACE_S, max(0.0, deadline - time.monotonic())))
                if value is not None:
                    return value

    @staticmethod
    def _after_wakeup(fn: Callable[[], Any], timeout_s: float) -> Any:
        """The channel subscriber is declared first, so Zenoh has normally pushed the sample before
        it calls the notifier (2000 of 2000 found at once here); if not, yield the GIL a few times
        (``sleep(0)``) so the receive thread can finish, then back off."""
        for _ in range(_WAKE_SPINS):
            value = fn()
            if value is not None:
                return value
            time.sleep(0)
        return poll_until(fn, timeout_s)

    def undeclare(self) -> None:
        self._sub.undeclare()


class _ZenohLatest(Latest):
    def __init__(self, bus: ZenohBus, key: str, wake: bool = True):
        self.key = key
        self._bus = bus
        self._sub = bus._call(
            f"subscribe {key}", bus._session.declare_subscriber, key, zenoh.handlers.RingChannel(1)
        )
        # declared after the channel: see _Wakeup._after_wakeup
        self._wakeup = _Wakeup(bus, key) if wake else None

    def take(self) -> bytes | None:
        sample = self._bus._call(f"receive on {self.key}", self._sub.try_recv)
        if sample is None or sample.kind != zenoh.SampleKind.PUT:
            return None
        return sample.payload.to_bytes()

    def wait(self, timeout_s: float) -> bytes | None:
        if self._wakeup is None:
            return poll_until(self.take, timeout_s)
        return self._wakeup.wait(self.take, timeout_s)

    def close(self) -> None:
        if self._wakeup is not None:
            self._bus._undeclare(self._wakeup)
        self._bus._undeclare(self._sub, self)


class _ZenohQueue(Queue):
    """A FIFO subscriber; with ``recover`` an advanced subscriber with heartbeat recovery (module docstring),
    whose samples :meth:`drain_received` checks against each publisher's numbers. ``recovered`` and ``missed``
    count, over the queue's life, the samples that came from a publisher's cache and those lost for good."""

    def __init__(self, bus: ZenohBus, key: str, capacity: int, wake: bool = True, recover: bool = False):
        self.key = key
        self.capacity = capacity
        self.dropped = 0
        self.recover = recover
        self.recovered = 0
        self.missed = 0
        self._bus = bus
        self._last_sn: dict[str, int] = {}  # publisher -> the number of the newest sample delivered
        channel = zenoh.handlers.FifoChannel(capacity)
        if recover:
            self._sub = bus._call(f"subscribe {key} (recovering)", zext.declare_advanced_subscriber, bus._session,
                                  key, channel, recovery=zext.RecoveryConfig(heartbeat=True))
        else:
            self._sub = bus._call(f"subscribe {key}", bus._session.declare_subscriber, key, channel)
        # declared after the channel: see _Wakeup._after_wakeup
        self._wakeup = _Wakeup(bus, key) if wake else None

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        if self._wakeup is None:
            return poll_until(lambda: self.drain() or None, timeout_s) or []
        return self._wakeup.wait(lambda: self.drain() or None, timeout_s) or []

    def _samples(self) -> list[Any]:
        out: list[Any] = []
        while len(out) < self.capacity:
            sample = self._bus._call(f"receive on {self.key}", self._sub.try_recv)
            if sample is None:
                break
            if sample.kind == zenoh.SampleKind.PUT:
                out.append(sample)
        return out

    def drain(self) -> list[tuple[str, bytes]]:
        if self.recover:
            return [(r.key, r.payload) for r in self.drain_received()]
        return [(str(s.key_expr), s.payload.to_bytes()) for s in self._samples()]

    def drain_received(self) -> list[Received]:
        out: list[Received] = []
        for sample in self._samples():
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            info = sample.source_info if self.recover else None
            if info is None:
                out.append(Received(key, payload))
                continue
            source = f"{info.source_id.zid}/{info.source_id.eid}"
            sn = int(info.source_sn)
            last = self._last_sn.get(source)
            # the advanced subscriber delivers each publisher's samples in order, recovered ones included: a
            # number skipped is a sample that neither came live nor from the cache
            missed = sn - last - 1 if last is not None and sn > last + 1 else 0
            self._last_sn[source] = sn if last is None else max(last, sn)
            recovered = sample.congestion_control == _RECOVERED_CC
            self.missed += missed
            self.recovered += recovered
            out.append(Received(key, payload, source, recovered, missed))
        return out

    def close(self) -> None:
        if self._wakeup is not None:
            self._bus._undeclare(self._wakeup)
        self._bus._undeclare(self._sub, self)


class _ZenohToken(Token):
    def __init__(self, bus: ZenohBus, key: str):
        self.key = key
        self._bus = bus
        self._token = bus._call(f"liveliness token {key}", bus._session.liveliness().declare_token, key)

    def close(self) -> None:
        self._bus._undeclare(self._token, self)


class _ZenohQueryable(Queryable):
    def __init__(self, bus: ZenohBus, key: str, handler: Handler):
        self.key = key
        self.handler = handler
        self._bus = bus
        self._q = bus._call(
            f"queryable {key}",
            bus._session.declare_queryable,
            key,
            zenoh.handlers.FifoChannel(_QUERY_CHANNEL_CAPACITY),
        )

    def serve_pending(self) -> int:
        served = 0
        while (query := self._bus._call(f"receive query on {self.key}", self._q.try_recv)) is not None:
            with query:  # drops (finalises) the query on exit, so the querier is not left waiting
                payload = query.payload.to_bytes() if query.payload is not None else None
                try:
                    reply, error = serve_query(self.key, self.handler, payload)
                except ServeFailure as failure:
                    query.reply_err(f"internal error: {failure}", encoding=_ERR_ENCODING)
                    raise failure.original from None
                try:
                    if error is None:
                        query.reply(self.key, reply)
                    else:
                        query.reply_err(error, encoding=_ERR_ENCODING)
                except zenoh.ZError as exc:  # e.g. the querier gave up; nothing else to do
                    log.warning("reply on %s not sent: %s", self.key, exc)
            served += 1
        return served

    def close(self) -> None:
        self._bus._undeclare(self._q, self)
        self._bus._forget_queryable(self)


class _LivelinessWatch:
    """Which tokens matching ``key`` are alive, from a liveliness subscriber with history.

    Kept for the life of the bus once a key has been asked about (alive, wait_alive): the
    subscriber's PUT/DELETE stream is the reliable source (0 misses in 1000 trials here, where a
    liveliness get missed 7 in 2000). Liveliness events are rare, so the FIFO never fills.
    """

    def __init__(self, bus: ZenohBus, key: str):
        self.key = key
        self._bus = bus
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self.seen_events = False
        self._sub = bus._call(
            f"liveliness subscribe {key}",
            bus._session.liveliness().declare_subscriber,
            key,
            zenoh.handlers.FifoChannel(_LIVELINESS_CHANNEL_CAPACITY),
            history=True,
        )

    def any_alive(self) -> bool:
        with self._lock:  # events must be applied in order even if two threads ask at once
            while (s := self._bus._call(f"liveliness receive {self.key}", self._sub.try_recv)) is not None:
                self.seen_events = True
                if s.kind == zenoh.SampleKind.PUT:
                    self._alive.add(str(s.key_expr))
                else:
                    self._alive.discard(str(s.key_expr))
            return bool(self._alive)


class _ZenohPendingQuery(PendingQuery):
    def __init__(self, key: str, replies: Any):
        self._key = key
        self._replies = replies

    def result(self) -> bytes | None:
        error: str | None = None
        # iterating blocks until a reply arrives or the query is finished (answered or timed out)
        for reply in self._replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            err = reply.err
            if str(err.encoding) == _ERR_ENCODING:
                error = error or err.payload.to_bytes().decode("utf-8", "replace")
            else:  # Zenoh's own error replies (timeout): no answer
                log.debug("query on %s: %s", self._key, err.payload.to_bytes()[:200])
        if error is not None:
            raise QueryError(f"query on {self._key} failed: {error}")
        return None


class ZenohBus(Bus):
    """A :class:`Bus` on one Zenoh session opened with ``config`` (used as given; see :func:`open_bus`)."""

    def __init__(self, config: BusConfig | None = None):
        self.config = config if config is not None else BusConfig()
        #: each publisher's cache bound (:data:`CACHE_SAMPLES`); 0 declares plain publishers (benches)
        self.cache_samples = CACHE_SAMPLES
        self._lock = threading.Lock()
        self._activity = threading.Event()  # set by every subscription's wake-up callback
        self._arrival_handler: Callable[[], bool] | None = None
        self._closed = False
        self._queryables: list[_ZenohQueryable] = []
        self._entities: list[Any] = []
        self._watches: dict[str, _LivelinessWatch] = {}
        try:
            self._session = zenoh.open(zenoh_config(self.config))
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot open a Zenoh {self.config.mode} session (connect={list(self.config.connect)}, "
                f"listen={list(self.config.listen)}): {exc}"
            ) from exc
        _OPEN_BUSES.add(self)

    # -- plumbing
    def _call(self, what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        if self._closed:
            raise BusError(f"{what}: the bus is closed")
        try:
            return fn(*args, **kwargs)
        except zenoh.ZError as exc:
            raise BusError(f"{what}: {exc}") from exc

    def _declared(self, entity: Any) -> Any:
        # the bus holds every entity until it is closed, so a dropped reference does not undeclare it
        # (Zenoh undeclares on drop); MemoryBus behaves the same
        with self._lock:
            self._entities.append(entity)
        return entity

    def _undeclare(self, zenoh_entity: Any, wrapper: Any = None) -> None:
        with self._lock:
            if wrapper is not None and wrapper in self._entities:
                self._entities.remove(wrapper)
        if self._closed:
            return  # closing the session undeclared it already
        try:
            zenoh_entity.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare: %s", exc)

    def _forget_queryable(self, q: _ZenohQueryable) -> None:
        with self._lock:
            if q in self._queryables:
                self._queryables.remove(q)

    # -- interface
    def publisher(self, key: str, *, express: bool = False, recoverable: bool = True) -> Publisher:
        cache = self.cache_samples if recoverable else 0
        return self._declared(_ZenohPublisher(self, check_key(key, wildcards=False), express, cache))

    def latest(self, key: str, *, wake: bool = True) -> Latest:
        return self._declared(_ZenohLatest(self, check_key(key), wake))

    def queue(self, key: str, capacity: int, *, wake: bool = True, recover: bool = False) -> Queue:
        return self._declared(_ZenohQueue(self, check_key(key), check_capacity(capacity), wake, recover))

    def liveliness_token(self, key: str) -> Token:
        return self._declared(_ZenohToken(self, check_key(key, wildcards=False)))

    def _watch(self, key: str) -> tuple[_LivelinessWatch, bool]:
        """The liveliness watch of ``key`` and whether it was just created."""
        with self._lock:
            watch = self._watches.get(key)
            if watch is not None:
                return watch, False
        watch = _LivelinessWatch(self, key)
        with self._lock:
            self._watches[key] = watch
        return watch, True

    def alive(self, key: str) -> bool:
        watch, new = self._watch(check_key(key))
        if watch.any_alive():
            return True
        if watch.seen_events:
            return False  # the subscriber is in sync and saw the token go (or never come back)
        # The subscriber has heard nothing yet: no token, or its history is still on the way (seen
        # late by a few ms). A liveliness get has a definite end, so ask it too - alone it was
        # seen to miss a live token ~0.3% of the time through a router.
        replies = self._call(
            f"liveliness get {key}", self._session.liveliness().get, key, timeout=_ALIVE_GET_TIMEOUT_S
        )
        if any(r.ok is not None for r in replies):
            return True
        if new:
            return poll_until(lambda: True if watch.any_alive() else None, _ALIVE_SETTLE_S) is not None
        return watch.any_alive()

    def wait_alive(self, keys: Iterable[str], timeout_s: float) -> bool:
        watches = [self._watch(check_key(k))[0] for k in keys]
        return poll_until(lambda: True if all(w.any_alive() for w in watches) else None, timeout_s) is not None

    def queryable(self, key: str, handler: Handler) -> Queryable:
        q = _ZenohQueryable(self, check_key(key, wildcards=False), handler)
        with self._lock:
            self._queryables.append(q)
        return self._declared(q)

    def poll_queries(self) -> int:
        with self._lock:
            queryables = list(self._queryables)
        return sum(q.serve_pending() for q in queryables)

    def query(self, key: str, payload: bytes | None = None, *, timeout_s: float = 1.0) -> PendingQuery:
        check_key(key)
        kwargs: dict[str, Any] = {"timeout": max(1e-3, float(timeout_s))}
        if payload is not None:
            kwargs["payload"] = check_payload(payload)
        return _ZenohPendingQuery(key, self._call(f"get {key}", self._session.get, key, **kwargs))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queryables.clear()
            self._entities.clear()
            self._watches.clear()
        _OPEN_BUSES.discard(self)
        try:
            self._session.close()
        except zenoh.ZError as exc:
            log.warning("closing the Zenoh session: %s", exc)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def session(self) -> zenoh.Session:
        """The underlying Zenoh session (for what the interface does not cover; prefer the interface)."""
        return self._session


# Close whatever a crashing service left open: its liveliness tokens then vanish at once, and no
# session is left to hold up interpreter shutdown.
_OPEN_BUSES: weakref.WeakSet[ZenohBus] = weakref.WeakSet()


@atexit.register
def _close_open_buses() -> None:
    for bus in list(_OPEN_BUSES):
        log.warning("closing a Zenoh bus left open at exit")
        bus.close()


def open_bus(config: BusConfig | None = None, *, environ: Mapping[str, str] | None = None) -> ZenohBus:
    """Open a :class:`ZenohBus` with ``config`` as given - it was resolved from the environment and the command
    line already (:meth:`BusConfig.resolve`) - or, when none is given, with the defaults and the SOFTSMITH_ZENOH_*
    environment (``environ``: instead of ``os.environ``). Giving both is an error: the environment never
    overrides a config given."""
    if config is not None and environ is not None:
        raise TypeError("open_bus: give a config or an environment, not both")
    return ZenohBus(config if config is not None else BusConfig.from_env(environ=environ))
