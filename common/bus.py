"""The bus: one small interface over Eclipse Zenoh, and an in-memory twin for unit tests.

Services see only :class:`Bus` (payloads are ``bytes``; :mod:`common.messages` encodes them)::

    bus.publisher(key, express=False) -> Publisher      .put(payload)  .wait_matched(timeout_s)
    bus.latest(key, wake=True)        -> Latest         .take() -> bytes|None (non-blocking)
                                                        .wait(timeout_s) -> bytes|None
    bus.queue(key, capacity, wake=True) -> Queue        .drain() -> [(key, bytes)]  .wait(timeout_s)
    bus.liveliness_token(key)         -> Token          (key = topics.alive(service))
    bus.alive(key) -> bool            bus.wait_alive(keys, timeout_s) -> bool
    bus.queryable(key, handler)       -> Queryable      handler(payload|None) -> bytes, run by
    bus.poll_queries() -> int                           poll_queries() from the service's own loop
    bus.query(key, payload, timeout_s) -> PendingQuery  .result() -> bytes|None
    bus.get(key, payload, timeout_s)   -> bytes|None    (= query(...).result())
    bus.wait_activity(timeout_s) -> bool                sleep until any waking latest/queue of the
                                                        session receives (the service loop's idle wait)
    bus.set_arrival_handler(fn | None)                  fn() -> bool run on arrival (Zenoh only, below)
    bus.close()                                         (also a context manager)

Semantics (both implementations):

- ``latest`` keeps only the newest sample (Zenoh ``RingChannel(1)``); ``take`` consumes it, so a second
  ``take`` returns None until a newer sample arrives. ``queue`` keeps every sample in order
  (``FifoChannel(capacity)``); ``drain`` returns at most ``capacity`` items per call.
- Publishers use ``CongestionControl.DROP`` (a stalled subscriber must not stall a control loop);
  ``express=True`` (for commands) adds ``Priority.REAL_TIME`` and express (no batching).
- No user code runs on a Zenoh thread: data and queries are received on channels and taken from
  the caller's thread. Zenoh's channel ``recv()`` has no timeout, so ``Latest.wait``/``Queue.wait``
  sleep on a ``threading.Event`` that a second, callback subscriber on the same key sets (its
  callback only sets the event; an idle waiter wakes only every 50 ms); ``wait_alive`` and
  ``wait_matched`` poll with a backoff from 50 us to :data:`POLL_MAX_S`. Measured with
  ``bench/bench_bus.py`` (raw and wrapper interleaved): the round trip is 1.6-1.8x raw zenoh's
  blocking ``recv()`` at p50, about +150 us, mostly the Python-side wake-up; polling was 2.5-4.9x.
- ``wake=False`` declares the channel without the callback subscriber: no per-sample work on Zenoh's
  receive thread and no wake-up of the service loop; the samples are taken when the loop passes anyway
  (another subscription woke it, or its ``idle_wait_s`` deadline), and ``wait`` polls. For streams
  nobody waits on: the recorder's (it writes in batches every few ms), the applied command beside the
  pose that follows it. Measured in lockstep (``softsmith up --lockstep``, recorder on) while other jobs
  loaded both cores: the recorder alone without wake-ups took the stack from ~300 to ~370 ticks/s (on a
  quiet machine the gain is smaller: see ``common.service``).
- ``set_arrival_handler(fn)`` (ZenohBus): the wake-up callback of a waking subscription also calls
  ``fn()`` on Zenoh's receive thread, and sets the activity flag only when ``fn`` returns True. This is
  the one exception to "no user code on a Zenoh thread": :func:`common.service.serve` uses it to run a
  hot-path service's pass right where the sample arrives (see there why and what it guards).
  :class:`MemoryBus` stores the handler and never calls it (its delivery runs in the publisher's
  thread, where running the subscriber's pass would re-enter the publisher).
- Always ``drain`` a queue: a full ``FifoChannel`` blocks the session's receive thread, which
  stalls every subscription of that session (reproduced), not just the full one.
- ``wait_matched`` says a matching subscriber is declared; samples put in the first moments after
  a fresh declaration were still seen lost while Zenoh's routes settle (tests warm up with a probe).
- Liveliness (Zenoh): the first ``alive``/``wait_alive`` on a key declares a liveliness subscriber
  with history that the bus keeps, so later answers are event-driven and instant; while it has
  heard nothing, ``alive`` also asks a liveliness get (which alone misses a live token now and then).
- A query whose queryable raises a :class:`~common.errors.SoftsmithError` gets an error reply with
  the text, and ``result()`` raises :class:`QueryError`; no reply within the timeout gives None.
- Key expressions follow Zenoh's rules; both implementations accept the same canonical subset
  (literal chunks, ``*`` and ``**``; no ``$`` DSL, no ``#``/``?``) and raise BusError otherwise.

Differences of :class:`MemoryBus` (in-process, for service unit tests; several ``MemoryBus``
sessions on one :class:`MemoryHub` talk to each other, synchronously): a full ``queue`` drops the
newest sample and counts it in ``Queue.dropped`` (Zenoh's FifoChannel would block the network
thread instead); delivery is immediate, so declarations never race with publications.

:class:`BusConfig` holds the Zenoh endpoints; :func:`open_bus` applies the environment overrides
``SOFTSMITH_ZENOH_MODE``, ``SOFTSMITH_ZENOH_CONNECT``, ``SOFTSMITH_ZENOH_LISTEN`` (comma-separated)
and opens a :class:`ZenohBus`. Multicast scouting is off unless asked for; every endpoint must be an
explicit ``tcp/HOST:PORT`` or ``tls/HOST:PORT``. A TLS deployment also names a Zenoh JSON5 file
(``BusConfig.zenoh_config_file``, env ``SOFTSMITH_ZENOH_CONFIG_FILE``) holding the certificate paths
(and, for the router, the access control); :mod:`common.security` writes those files.

Always close a bus (``with open_bus(cfg) as bus:``): a Zenoh session left open can hang the process at
exit. Never fork after opening one (use subprocesses with spawn).
"""

from __future__ import annotations

import atexit
import dataclasses
import ipaddress
import json
import logging
import os
import re
import threading
import time
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import zenoh

from common.errors import BusError, ConfigError, SoftsmithError

log = logging.getLogger("softsmith.bus")

ENV_MODE = "SOFTSMITH_ZENOH_MODE"
ENV_CONNECT = "SOFTSMITH_ZENOH_CONNECT"
ENV_LISTEN = "SOFTSMITH_ZENOH_LISTEN"
ENV_CONFIG_FILE = "SOFTSMITH_ZENOH_CONFIG_FILE"
MODES = ("client", "peer", "router")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: longest sleep between two polls of a channel while waiting (s)
POLL_MAX_S = 0.0005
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

Handler = Callable[[bytes | None], bytes]

# ---------------------------------------------------------------------------------------------------
# configuration

_ENDPOINT_RE = re.compile(
    r"(?P<proto>tcp|tls)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*):(?P<port>[0-9]{1,5})"
)


def check_endpoint(endpoint: object, *, listen: bool) -> str:
    """Return ``endpoint`` if it is an explicit ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (port 1-65535),
    else ConfigError.

    Rejected: other protocols, a missing or zero port (a random port is not explicit), Zenoh endpoint
    metadata (``?``/``#``), multicast addresses, and the unspecified address (``0.0.0.0``, ``[::]``)
    as a connect target. (A TLS client checks the router's certificate against the HOST it connects
    to, so a ``tls/`` HOST must be a name or address the router's certificate carries.)
    """
    if not isinstance(endpoint, str):
        raise ConfigError(f"endpoint {endpoint!r} must be a string like {DEFAULT_ENDPOINT!r}")
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ConfigError(
            f"endpoint {endpoint!r} is not an explicit tcp/HOST:PORT or tls/HOST:PORT "
            f"like {DEFAULT_ENDPOINT!r}"
        )
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"endpoint {endpoint!r}: port must be 1-65535 (a random port 0 is not explicit)")
    host = m["host"].strip("[]")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return endpoint  # a host name
    if addr.is_multicast:
        raise ConfigError(f"endpoint {endpoint!r}: multicast addresses are not allowed")
    if addr.is_unspecified and not listen:
        raise ConfigError(f"endpoint {endpoint!r}: cannot connect to the unspecified address")
    return endpoint


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session parameters.

    ``mode``: "client" (default; talks through a router), "peer" or "router". ``connect``/``listen``:
    explicit ``tcp/HOST:PORT`` (or ``tls/HOST:PORT``) endpoints. ``connect_timeout_ms``: how long a client
    waits for its router at open (-1 = forever, 0 = fail at once). ``multicast_scouting`` stays False
    except on purpose. ``zenoh_config_file``: a Zenoh JSON5 config read first (TLS certificates, access
    control); the keys above are set over it. Any ``tls/`` endpoint needs one.
    """

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_ms: int = 5000
    zenoh_config_file: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"bus.mode {self.mode!r} not in {MODES}")
        for e in self.connect:
            check_endpoint(e, listen=False)
        for e in self.listen:
            check_endpoint(e, listen=True)
        if isinstance(self.connect_timeout_ms, bool) or not isinstance(self.connect_timeout_ms, int):
            raise ConfigError(f"bus.connect_timeout_ms must be an integer, got {self.connect_timeout_ms!r}")
        if not (self.connect_timeout_ms == -1 or self.connect_timeout_ms >= 0):
            raise ConfigError(f"bus.connect_timeout_ms must be -1 or >= 0, got {self.connect_timeout_ms}")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ConfigError("bus: a client needs at least one connect endpoint")
        if self.mode == "router" and not self.listen:
            raise ConfigError("bus: a router needs at least one listen endpoint")
        if not isinstance(self.zenoh_config_file, str):
            raise ConfigError(f"bus.zenoh_config_file must be a path string, got {self.zenoh_config_file!r}")
        tls = [e for e in (*self.connect, *self.listen) if e.startswith("tls/")]
        if tls and not self.zenoh_config_file:
            raise ConfigError(
                f"bus: tls endpoints {tls} need bus.zenoh_config_file (the certificates; see common.security)"
            )

    @classmethod
    def from_env(cls, base: BusConfig | None = None, environ: Mapping[str, str] | None = None) -> BusConfig:
        """``base`` with SOFTSMITH_ZENOH_MODE / _CONNECT / _LISTEN (comma-separated; an empty value means
        no endpoints) and SOFTSMITH_ZENOH_CONFIG_FILE applied where set."""
        base = base if base is not None else cls()
        env = os.environ if environ is None else environ
        changes: dict[str, Any] = {}
        if ENV_MODE in env:
            changes["mode"] = env[ENV_MODE].strip()
        if ENV_CONNECT in env:
            changes["connect"] = _split_endpoints(env[ENV_CONNECT])
        if ENV_LISTEN in env:
            changes["listen"] = _split_endpoints(env[ENV_LISTEN])
        if ENV_CONFIG_FILE in env:
            changes["zenoh_config_file"] = env[ENV_CONFIG_FILE].strip()
        try:
            return dataclasses.replace(base, **changes)
        except ConfigError as exc:
            raise ConfigError(f"from environment ({', '.join(sorted(changes))}): {exc}") from exc


def _split_endpoints(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def zenoh_config_entries(config: BusConfig) -> dict[str, Any]:
    """The Zenoh config keys softsmith sets (key -> JSON value), over Zenoh's defaults."""
    entries: dict[str, Any] = {
        "mode": config.mode,
        "connect/endpoints": list(config.connect),
        # peers and routers listen on tcp/[::]:0 / tcp/[::]:7447 by default: be explicit instead
        "listen/endpoints": list(config.listen),
        "scouting/multicast/enabled": config.multicast_scouting,
    }
    if config.mode == "client":
        entries["connect/timeout_ms"] = config.connect_timeout_ms
    return entries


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


# ---------------------------------------------------------------------------------------------------
# key expressions (the canonical subset both implementations accept)

_FORBIDDEN_KEY_CHARS = set("#?$")


@lru_cache(maxsize=1024)
def _chunks(key: str, wildcards: bool) -> tuple[str, ...]:
    if not isinstance(key, str) or not key:
        raise BusError(f"key expression {key!r} must be a non-empty string")
    if key.startswith("/") or key.endswith("/") or "//" in key:
        raise BusError(f"key expression {key!r}: no leading/trailing '/' and no empty chunk '//'")
    bad = _FORBIDDEN_KEY_CHARS.intersection(key)
    if bad:
        raise BusError(f"key expression {key!r}: characters {''.join(sorted(bad))!r} are not allowed")
    chunks = tuple(key.split("/"))
    for i, c in enumerate(chunks):
        if "*" in c:
            if c not in ("*", "**"):
                raise BusError(f"key expression {key!r}: '*' must be a whole chunk ('*' or '**')")
            if not wildcards:
                raise BusError(f"key expression {key!r}: wildcards are not allowed here")
            if c == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                raise BusError(f"key expression {key!r} is not canonical ('**/*' -> '*/**', '**/**' -> '**')")
    return chunks


def check_key(key: str, *, wildcards: bool = True) -> str:
    """Return ``key`` if it is a canonical key expression of the supported subset, else BusError."""
    _chunks(key, wildcards)
    return key


def key_intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both key expressions (Zenoh's ``KeyExpr.intersects``).

    ``*`` matches one chunk, ``**`` zero or more; neither matches a verbatim chunk (starting ``@``).
    """
    return _intersects(_chunks(a, True), _chunks(b, True))


@lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    x, y = a[0], b[0]
    if x == "**":
        # ** matches nothing more, or swallows b's first chunk (unless verbatim) and stays
        return _intersects(a[1:], b) or (not y.startswith("@") and _intersects(a, b[1:]))
    if y == "**":
        return _intersects(a, b[1:]) or (not x.startswith("@") and _intersects(a[1:], b))
    if x == y or (x == "*" and not y.startswith("@")) or (y == "*" and not x.startswith("@")):
        return _intersects(a[1:], b[1:])
    return False


# ---------------------------------------------------------------------------------------------------
# the interface


class Publisher(ABC):
    """Publishes bytes on one key expression."""

    key: str

    @abstractmethod
    def put(self, payload: bytes) -> None:
        """Send ``payload`` (dropped, not blocked, under congestion)."""

    @abstractmethod
    def matched(self) -> bool:
        """Whether some subscriber currently matches this key."""

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches (so a first put is not lost), at most ``timeout_s``."""
        return _poll(lambda: True if self.matched() else None, timeout_s) is not None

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
        return _poll(self.take, timeout_s)

    @abstractmethod
    def close(self) -> None:
        """Undeclare the subscriber."""


class Queue(ABC):
    """Every sample on a key expression, in arrival order, up to ``capacity`` buffered."""

    key: str
    capacity: int
    #: samples dropped because the queue was full (MemoryBus only; Zenoh blocks instead)
    dropped: int = 0

    @abstractmethod
    def drain(self) -> list[tuple[str, bytes]]:
        """All buffered ``(key, payload)`` (at most ``capacity``), oldest first; never blocks."""

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Like :meth:`drain`, but wait up to ``timeout_s`` for at least one item ([] on timeout)."""
        return _poll(lambda: self.drain() or None, timeout_s) or []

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
    """One session on the bus. See the module docstring for the semantics."""

    @abstractmethod
    def publisher(self, key: str, *, express: bool = False) -> Publisher:
        """Declare a publisher on the concrete key ``key``."""

    @abstractmethod
    def latest(self, key: str, *, wake: bool = True) -> Latest:
        """Subscribe to ``key`` keeping only the newest sample; ``wake``: a sample ends
        :meth:`wait_activity` (see the module docstring)."""

    @abstractmethod
    def queue(self, key: str, capacity: int, *, wake: bool = True) -> Queue:
        """Subscribe to ``key`` keeping up to ``capacity`` samples in order; ``wake`` as for
        :meth:`latest`."""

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
        """Install (or with None remove) the arrival handler (module docstring); ZenohBus calls it."""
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


# ---------------------------------------------------------------------------------------------------
# helpers shared by both implementations


def _poll(fn: Callable[[], Any], timeout_s: float) -> Any:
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


def _check_payload(payload: object) -> bytes:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    return bytes(payload)


def _serve(key: str, handler: Handler, payload: bytes | None) -> tuple[bytes | None, str | None]:
    """Run a query handler: (reply, None) or (None, error text). Non-softsmith errors propagate
    after the caller has had the chance to reply (see ``_ServeFailure``)."""
    try:
        reply = handler(payload)
    except SoftsmithError as exc:
        log.warning("query on %s rejected: %s", key, exc)
        return None, str(exc)
    except Exception as exc:  # a handler bug: the caller replies with an error, then re-raises it
        raise _ServeFailure(exc) from exc
    if not isinstance(reply, bytes | bytearray | memoryview):
        raise _ServeFailure(TypeError(f"query handler for {key} returned {type(reply).__name__}, not bytes"))
    return bytes(reply), None


class _ServeFailure(Exception):
    """A handler bug: reply with an error first, then re-raise the original exception."""

    def __init__(self, original: Exception):
        super().__init__(str(original))
        self.original = original


# ---------------------------------------------------------------------------------------------------
# Zenoh implementation


class _ZenohPublisher(Publisher):
    def __init__(self, bus: ZenohBus, key: str, express: bool):
        self.key = key
        self._bus = bus
        kwargs: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.DROP}
        if express:
            kwargs.update(priority=zenoh.Priority.REAL_TIME, express=True)
        self._pub = bus._call(f"declare publisher {key}", bus._session.declare_publisher, key, **kwargs)

    def put(self, payload: bytes) -> None:
        data = _check_payload(payload)
        self._bus._call(f"put on {self.key}", self._pub.put, data)

    def matched(self) -> bool:
        return bool(self._bus._call(f"matching status of {self.key}", lambda: self._pub.matching_status))

    def close(self) -> None:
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
        return _poll(fn, timeout_s)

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
            return _poll(self.take, timeout_s)
        return self._wakeup.wait(self.take, timeout_s)

    def close(self) -> None:
        if self._wakeup is not None:
            self._bus._undeclare(self._wakeup)
        self._bus._undeclare(self._sub, self)


class _ZenohQueue(Queue):
    def __init__(self, bus: ZenohBus, key: str, capacity: int, wake: bool = True):
        self.key = key
        self.capacity = capacity
        self.dropped = 0
        self._bus = bus
        self._sub = bus._call(
            f"subscribe {key}", bus._session.declare_subscriber, key, zenoh.handlers.FifoChannel(capacity)
        )
        # declared after the channel: see _Wakeup._after_wakeup
        self._wakeup = _Wakeup(bus, key) if wake else None

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        if self._wakeup is None:
            return _poll(lambda: self.drain() or None, timeout_s) or []
        return self._wakeup.wait(lambda: self.drain() or None, timeout_s) or []

    def drain(self) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        while len(out) < self.capacity:
            sample = self._bus._call(f"receive on {self.key}", self._sub.try_recv)
            if sample is None:
                break
            if sample.kind == zenoh.SampleKind.PUT:
                out.append((str(sample.key_expr), sample.payload.to_bytes()))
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
                    reply, error = _serve(self.key, self.handler, payload)
                except _ServeFailure as failure:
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
    def publisher(self, key: str, *, express: bool = False) -> Publisher:
        return self._declared(_ZenohPublisher(self, check_key(key, wildcards=False), express))

    def latest(self, key: str, *, wake: bool = True) -> Latest:
        return self._declared(_ZenohLatest(self, check_key(key), wake))

    def queue(self, key: str, capacity: int, *, wake: bool = True) -> Queue:
        return self._declared(_ZenohQueue(self, check_key(key), _check_capacity(capacity), wake))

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
            return _poll(lambda: True if watch.any_alive() else None, _ALIVE_SETTLE_S) is not None
        return watch.any_alive()

    def wait_alive(self, keys: Iterable[str], timeout_s: float) -> bool:
        watches = [self._watch(check_key(k))[0] for k in keys]
        return _poll(lambda: True if all(w.any_alive() for w in watches) else None, timeout_s) is not None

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
            kwargs["payload"] = _check_payload(payload)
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


def _check_capacity(capacity: int) -> int:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or not capacity >= 1:
        raise BusError(f"queue capacity must be an integer >= 1, got {capacity!r}")
    return capacity


def open_bus(config: BusConfig | None = None, *, environ: Mapping[str, str] | None = None) -> ZenohBus:
    """Open a :class:`ZenohBus` with ``config`` plus the SOFTSMITH_ZENOH_* environment overrides."""
    return ZenohBus(BusConfig.from_env(config, environ))


# ---------------------------------------------------------------------------------------------------
# in-memory implementation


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

    def put(self, payload: bytes) -> None:
        data = _check_payload(payload)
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
        """Another session on the same hub."""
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

    def publisher(self, key: str, *, express: bool = False) -> Publisher:
        self._check_open(f"declare publisher {key}")
        return _MemoryPublisher(self, check_key(key, wildcards=False))

    def latest(self, key: str, *, wake: bool = True) -> Latest:
        self._check_open(f"subscribe {key}")
        sub = _MemoryLatest(self, check_key(key))
        sub.wake = wake
        return self._add_sub(sub)

    def queue(self, key: str, capacity: int, *, wake: bool = True) -> Queue:
        self._check_open(f"subscribe {key}")
        sub = _MemoryQueue(self, check_key(key), _check_capacity(capacity))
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
                    reply, error = _serve(q.key, q.handler, payload)  # outside the lock: user code
                except _ServeFailure as failure:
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
        data = _check_payload(payload) if payload is not None else None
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
