"""The bus interface: what a service sees of the middleware (semantics in :mod:`common.bus`)."""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from common.errors import BusError, SoftsmithError

Handler = Callable[[bytes | None], bytes]

#: longest sleep between two polls of a channel while waiting (s)
POLL_MAX_S = 0.0005
_POLL_MIN_S = 0.00005


class Publisher(ABC):
    """Publishes bytes on one key expression."""

    key: str

    @abstractmethod
    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Send ``payload`` (dropped, not blocked, under congestion); ``attachment``: bytes sent beside it (Zenoh's
        sample attachment: the ROS 2 bridge's sequence number, timestamp and publisher id)."""

    @abstractmethod
    def matched(self) -> bool:
        """Whether some subscriber currently matches this key."""

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches (so a first put is not lost), at most ``timeout_s``."""
        return poll_until(lambda: True if self.matched() else None, timeout_s) is not None

    @abstractmethod
    def close(self) -> None:
        """Undeclare the publisher."""


class Latest(ABC):
    """The newest sample on a key (older ones are overwritten)."""

    key: str

    @abstractmethod
    def take(self) -> bytes | None:
        """The newest payload not yet taken, or None; never blocks."""

    def wait(self, timeout_s: float) -> bytes | None:
        """Like :meth:`take`, but wait up to ``timeout_s`` for a payload."""
        return poll_until(self.take, timeout_s)

    @abstractmethod
    def close(self) -> None:
        """Undeclare the subscriber."""


@dataclass(frozen=True)
class Received:
    """One sample taken from a :class:`Queue` with what the bus knows of its delivery.

    ``source``: the publisher it came from (Zenoh's global id of the publisher, ``"<zid>/<eid>"``; "" when the
    sample carries none); ``recovered``: it did not arrive live but from the publisher's cache, after a gap
    (:meth:`Bus.queue` with ``recover=True``); ``missed_before``: how many samples this publisher sent between
    the previous one this queue delivered and this one that never arrived and could not be recovered (0 but
    with ``recover=True``: a plain queue does not look).
    """

    key: str
    payload: bytes
    source: str = ""
    recovered: bool = False
    missed_before: int = 0


class Queue(ABC):
    """Every sample on a key expression, in arrival order, up to ``capacity`` buffered."""

    key: str
    capacity: int
    #: samples dropped because the queue was full (MemoryBus only; Zenoh blocks instead)
    dropped: int = 0
    #: a recovering queue's samples that came from a publisher's cache, and those lost for good (Zenoh only)
    recovered: int = 0
    missed: int = 0

    @abstractmethod
    def drain(self) -> list[tuple[str, bytes]]:
        """All buffered ``(key, payload)`` (at most ``capacity``), oldest first; never blocks."""

    def drain_received(self) -> list[Received]:
        """:meth:`drain` with what the bus knows of each sample's delivery (:class:`Received`)."""
        return [Received(key, payload) for key, payload in self.drain()]

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Like :meth:`drain`, but wait up to ``timeout_s`` for at least one item ([] on timeout)."""
        return poll_until(lambda: self.drain() or None, timeout_s) or []

    @abstractmethod
    def close(self) -> None:
        """Undeclare the subscriber."""


class Token(ABC):
    """A liveliness token: alive while open."""

    key: str

    @abstractmethod
    def close(self) -> None:
        """Undeclare the token (it disappears for every observer)."""

    def __enter__(self) -> Token:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Queryable(ABC):
    """A served key: queries wait until :meth:`Bus.poll_queries` runs the handler."""

    key: str

    @abstractmethod
    def close(self) -> None:
        """Undeclare the queryable."""


class PendingQuery(ABC):
    """A query in flight; its timeout was fixed when it was sent."""

    @abstractmethod
    def result(self) -> bytes | None:
        """First successful reply, or None if none came in time; QueryError if only errors came."""


class QueryError(BusError):
    """The queryable answered with an error (its text is the message)."""


class Bus(ABC):
    """One session on the bus; its semantics are in the docstring of :mod:`common.bus`."""

    @abstractmethod
    def publisher(self, key: str, *, express: bool = False, recoverable: bool = True) -> Publisher:
        """Declare a publisher on the concrete key ``key``; ``recoverable``: its samples can be recovered by a
        recovering queue (the Zenoh bus keeps a cache and heartbeats beside ``key``); false for keys another
        protocol owns (the ROS 2 bridge's rmw_zenoh topics)."""

    @abstractmethod
    def latest(self, key: str, *, wake: bool = True) -> Latest:
        """Subscribe to ``key`` keeping only the newest sample; ``wake``: a sample ends
        :meth:`wait_activity` (see :mod:`common.bus`)."""

    @abstractmethod
    def queue(self, key: str, capacity: int, *, wake: bool = True, recover: bool = False) -> Queue:
        """Subscribe to ``key`` keeping up to ``capacity`` samples in order; ``wake`` as for
        :meth:`latest`; ``recover``: a sample that did not arrive (a router restart, a link down) is fetched
        again from its publisher's cache, and what cannot be is counted (:meth:`Queue.drain_received`)."""

    @abstractmethod
    def liveliness_token(self, key: str) -> Token:
        """Declare a liveliness token on ``key`` (normally ``Topics.alive(service)``)."""

    @abstractmethod
    def alive(self, key: str) -> bool:
        """Whether a liveliness token matching ``key`` exists now."""

    @abstractmethod
    def wait_alive(self, keys: Iterable[str], timeout_s: float) -> bool:
        """Wait until every key in ``keys`` has a matching token; False at the deadline."""

    @abstractmethod
    def queryable(self, key: str, handler: Handler) -> Queryable:
        """Serve the concrete key ``key`` with ``handler(payload or None) -> reply bytes``."""

    @abstractmethod
    def poll_queries(self) -> int:
        """Answer every waiting query of this session's queryables; return how many were served."""

    @abstractmethod
    def query(self, key: str, payload: bytes | None = None, *, timeout_s: float = 1.0) -> PendingQuery:
        """Send a query without waiting for the answer."""

    def get(self, key: str, payload: bytes | None = None, *, timeout_s: float = 1.0) -> bytes | None:
        """Query ``key`` and wait at most ``timeout_s`` for the first successful reply."""
        return self.query(key, payload, timeout_s=timeout_s).result()

    def wait_activity(self, timeout_s: float) -> bool:
        """Sleep until a sample arrives on any ``latest``/``queue`` of this session, at most
        ``timeout_s``; True if one did. The flag is cleared on return, so the pattern
        ``while ...: poll every channel; if nothing: wait_activity(t)`` never sleeps through a sample
        that arrived while the channels were being polled (it is seen by the next pass)."""
        fired = self._activity.wait(max(0.0, timeout_s))
        self._activity.clear()
        return fired

    def set_arrival_handler(self, handler: Callable[[], bool] | None) -> None:
        """Install (or with None remove) the arrival handler (:mod:`common.bus`); ZenohBus calls it."""
        self._arrival_handler = handler

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""

    @property
    @abstractmethod
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



def poll_until(fn: Callable[[], Any], timeout_s: float) -> Any:
    """Call ``fn`` until it returns non-None or ``timeout_s`` passes; backoff 50 us -> POLL_MAX_S."""
    value = fn()
    if value is not None:
        return value
    deadline = time.monotonic() + max(0.0, timeout_s)
    delay = _POLL_MIN_S
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return None
        time.sleep(min(delay, remaining))
        value = fn()
        if value is not None:
            return value
        delay = min(delay * 1.5, POLL_MAX_S)


def check_payload(payload: object) -> bytes:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    return bytes(payload)


def serve_query(key: str, handler: Handler, payload: bytes | None) -> tuple[bytes | None, str | None]:
    """Run a query handler: (reply, None) or (None, error text). Non-softsmith errors propagate
    after the caller has had the chance to reply (see ``ServeFailure``)."""
    try:
        reply = handler(payload)
    except SoftsmithError as exc:
        logging.getLogger("softsmith.bus").warning("query on %s rejected: %s", key, exc)
        return None, str(exc)
    except Exception as exc:  # a handler bug: the caller replies with an error, then re-raises it
        raise ServeFailure(exc) from exc
    if not isinstance(reply, bytes | bytearray | memoryview):
        raise ServeFailure(TypeError(f"query handler for {key} returned {type(reply).__name__}, not bytes"))
    return bytes(reply), None


class ServeFailure(Exception):
    """A handler bug: reply with an error first, then re-raise the original exception."""

    def __init__(self, original: Exception):
        super().__init__(str(original))
        self.original = original



def check_capacity(capacity: int) -> int:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or not capacity >= 1:
        raise BusError(f"queue capacity must be an integer >= 1, got {capacity!r}")
    return capacity

