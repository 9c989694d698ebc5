"""An in-process :class:`~common.bus.interface.Bus` for unit tests (no Zenoh import).

Several :class:`MemoryBus` sessions on one :class:`MemoryHub` talk to each other, synchronously. Where it
differs from the Zenoh bus: a full ``queue`` drops the newest sample and counts it in ``Queue.dropped``
(Zenoh's FifoChannel would block the network thread instead); delivery is immediate, so declarations never
race with publications; the arrival handler is stored and never called (delivery runs in the publisher's
thread, where running the subscriber's pass would re-enter the publisher).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

from common.bus.interface import (
    Bus,
    Handler,
    Latest,
    PendingQuery,
    Publisher,
    Queryable,
    QueryError,
    Queue,
    ServeFailure,
    Token,
    check_capacity,
    check_payload,
    serve_query,
)
from common.bus.keyexpr import check_key, key_intersects
from common.errors import BusError


class MemoryHub:
    """What several :class:`MemoryBus` sessions share: subscriptions, tokens, queryables."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.subs: list[_MemorySub] = []
        self.tokens: list[_MemoryToken] = []
        self.queryables: list[_MemoryQueryable] = []

    def deliver(self, key: str, payload: bytes) -> None:
        with self.cond:
            for sub in self.subs:
                if key_intersects(sub.key, key):
                    sub.push(key, payload)
                    if sub.wake:
                        sub._bus._activity.set()
            self.cond.notify_all()

    def alive(self, key: str) -> bool:
        with self.cond:
            return any(key_intersects(t.key, key) for t in self.tokens)


class _MemorySub:
    key: str
    _bus: MemoryBus
    wake: bool = True  # whether a delivery sets the session's activity flag (Bus.latest's ``wake``)

    def push(self, key: str, payload: bytes) -> None:
        raise NotImplementedError


class _MemoryPublisher(Publisher):
    def __init__(self, bus: MemoryBus, key: str):
        self.key = key
        self._bus = bus
        self._closed = False

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:  # the attachment is not kept
        data = check_payload(payload)
        self._bus._check_open(f"put on {self.key}")
        if self._closed:
            raise BusError(f"put on {self.key}: the publisher is closed")
        self._bus.hub.deliver(self.key, data)

    def matched(self) -> bool:
        with self._bus.hub.cond:
            return any(key_intersects(s.key, self.key) for s in self._bus.hub.subs)

    def close(self) -> None:
        self._closed = True


class _MemoryLatest(Latest, _MemorySub):
    def __init__(self, bus: MemoryBus, key: str):
        self.key = key
        self._bus = bus
        self._slot: bytes | None = None

    def push(self, key: str, payload: bytes) -> None:
        self._slot = payload  # ring of one: the newest overwrites

    def take(self) -> bytes | None:
        self._bus._check_open(f"receive on {self.key}")
        with self._bus.hub.cond:
            payload, self._slot = self._slot, None
        return payload

    def wait(self, timeout_s: float) -> bytes | None:
        with self._bus.hub.cond:
            self._bus.hub.cond.wait_for(
                lambda: self._slot is not None or self._bus.closed, max(0.0, timeout_s)
            )
        return self.take()

    def close(self) -> None:
        self._bus._remove_sub(self)


class _MemoryQueue(Queue, _MemorySub):
    def __init__(self, bus: MemoryBus, key: str, capacity: int):
        self.key = key
        self.capacity = capacity
        self.dropped = 0
        self._bus = bus
        self._items: deque[tuple[str, bytes]] = deque()

    def push(self, key: str, payload: bytes) -> None:
        if len(self._items) >= self.capacity:
            self.dropped += 1
        else:
            self._items.append((key, payload))

    def drain(self) -> list[tuple[str, bytes]]:
        self._bus._check_open(f"receive on {self.key}")
        with self._bus.hub.cond:
            out = list(self._items)
            self._items.clear()
        return out

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        with self._bus.hub.cond:
            self._bus.hub.cond.wait_for(lambda: bool(self._items) or self._bus.closed, max(0.0, timeout_s))
        return self.drain()

    def close(self) -> None:
        self._bus._remove_sub(self)


class _MemoryToken(Token):
    def __init__(self, bus: MemoryBus, key: str):
        self.key = key
        self._bus = bus

    def close(self) -> None:
        hub = self._bus.hub
        with hub.cond:
            if self in hub.tokens:
                hub.tokens.remove(self)
            hub.cond.notify_all()


class _MemoryPendingQuery(PendingQuery):
    def __init__(self, hub: MemoryHub, key: str, outstanding: int, timeout_s: float):
        self._hub = hub
        self._key = key
        self._deadline = time.monotonic() + max(0.0, timeout_s)
        self.outstanding = outstanding
        self.reply: bytes | None = None
        self.error: str | None = None

    def answer(self, reply: bytes | None, error: str | None) -> None:
        """Called under the hub lock by the serving session (or its close, with both None)."""
        self.outstanding -= 1
        if reply is not None and self.reply is None:
            self.reply = reply
        if error is not None and self.error is None:
            self.error = error
        self._hub.cond.notify_all()

    def result(self) -> bytes | None:
        with self._hub.cond:
            self._hub.cond.wait_for(
                lambda: self.reply is not None or self.outstanding <= 0,
                max(0.0, self._deadline - time.monotonic()),
            )
            if self.reply is not None:
                return self.reply
            if self.outstanding <= 0 and self.error is not None:
                raise QueryError(f"query on {self._key} failed: {self.error}")
            return None


class _MemoryQueryable(Queryable):
    def __init__(self, bus: MemoryBus, key: str, handler: Handler):
        self.key = key
        self.handler = handler
        self.bus = bus
        self.inbox: deque[tuple[_MemoryPendingQuery, bytes | None]] = deque()

    def close(self) -> None:
        hub = self.bus.hub
        with hub.cond:
            if self in hub.queryables:
                hub.queryables.remove(self)
            while self.inbox:  # unanswered queries are finished without a reply
                pending, _ = self.inbox.popleft()
                pending.answer(None, None)


class MemoryBus(Bus):
    """An in-process :class:`Bus`; sessions created on the same :class:`MemoryHub` see each other.

    ``MemoryBus()`` makes a private hub; ``MemoryBus(hub)`` or ``bus.session()`` joins an existing one.
    Thread-safe: a service may run in a thread while the test talks to it from another.
    """

    def __init__(self, hub: MemoryHub | None = None):
        self.hub = hub if hub is not None else MemoryHub()
        self._activity = threading.Event()
        self._arrival_handler: Callable[[], bool] | None = None  # stored, never called (module doc)
        self._closed = False
        self._subs: list[_MemorySub] = []
        self._tokens: list[_MemoryToken] = []
        self._queryables: list[_MemoryQueryable] = []

    def session(self) -> MemoryBus:
        """A second bus on the same hub (what another process's Zenoh session would be)."""
        return MemoryBus(self.hub)

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusError(f"{what}: the bus is closed")

    def _remove_sub(self, sub: _MemorySub) -> None:
        with self.hub.cond:
            if sub in self.hub.subs:
                self.hub.subs.remove(sub)

    def _add_sub(self, sub: Any) -> Any:
        with self.hub.cond:
            self.hub.subs.append(sub)
            self._subs.append(sub)
        return sub

    def publisher(self, key: str, *, express: bool = False, recoverable: bool = True) -> Publisher:
        self._check_open(f"declare publisher {key}")
        return _MemoryPublisher(self, check_key(key, wildcards=False))

    def latest(self, key: str, *, wake: bool = True) -> Latest:
        self._check_open(f"subscribe {key}")
        sub = _MemoryLatest(self, check_key(key))
        sub.wake = wake
        return self._add_sub(sub)

    def queue(self, key: str, capacity: int, *, wake: bool = True, recover: bool = False) -> Queue:
        # recover: nothing is lost between sessions of one hub, so there is nothing to recover
        self._check_open(f"subscribe {key}")
        sub = _MemoryQueue(self, check_key(key), check_capacity(capacity))
        sub.wake = wake
        return self._add_sub(sub)

    def liveliness_token(self, key: str) -> Token:
        self._check_open(f"liveliness token {key}")
        token = _MemoryToken(self, check_key(key, wildcards=False))
        with self.hub.cond:
            self.hub.tokens.append(token)
            self._tokens.append(token)
            self.hub.cond.notify_all()
        return token

    def alive(self, key: str) -> bool:
        self._check_open(f"liveliness get {key}")
        return self.hub.alive(check_key(key))

    def wait_alive(self, keys: Iterable[str], timeout_s: float) -> bool:
        self._check_open("wait_alive")
        keys = [check_key(k) for k in keys]
        with self.hub.cond:
            return self.hub.cond.wait_for(
                lambda: all(any(key_intersects(t.key, k) for t in self.hub.tokens) for k in keys),
                max(0.0, timeout_s),
            )

    def queryable(self, key: str, handler: Handler) -> Queryable:
        self._check_open(f"queryable {key}")
        q = _MemoryQueryable(self, check_key(key, wildcards=False), handler)
        with self.hub.cond:
            self.hub.queryables.append(q)
            self._queryables.append(q)
        return q

    def poll_queries(self) -> int:
        self._check_open("poll_queries")
        served = 0
        for q in list(self._queryables):
            while True:
                with self.hub.cond:
                    if not q.inbox:
                        break
                    pending, payload = q.inbox.popleft()
                try:
                    reply, error = serve_query(q.key, q.handler, payload)  # outside the lock: user code
                except ServeFailure as failure:
                    with self.hub.cond:
                        pending.answer(None, f"internal error: {failure}")
                    raise failure.original from None
                with self.hub.cond:
                    pending.answer(reply, error)
                served += 1
        return served

    def query(self, key: str, payload: bytes | None = None, *, timeout_s: float = 1.0) -> PendingQuery:
        self._check_open(f"get {key}")
        check_key(key)
        data = check_payload(payload) if payload is not None else None
        with self.hub.cond:
            targets = [q for q in self.hub.queryables if key_intersects(q.key, key)]
            pending = _MemoryPendingQuery(self.hub, key, len(targets), timeout_s)
            for q in targets:
                q.inbox.append((pending, data))
        return pending

    def close(self) -> None:
        if self._closed:
            return
        for q in self._queryables:
            q.close()
        for t in self._tokens:
            t.close()
        with self.hub.cond:
            for s in self._subs:
                if s in self.hub.subs:
                    self.hub.subs.remove(s)
            self._closed = True
            self.hub.cond.notify_all()
        self._subs.clear()
        self._tokens.clear()
        self._queryables.clear()

    @property
    def closed(self) -> bool:
        return self._closed
