"""The bus: one small interface over Eclipse Zenoh, and an in-memory twin for unit tests.

The package in parts: :mod:`~common.bus.interface` (the abstract :class:`Bus` below),
:mod:`~common.bus.config` (:class:`BusConfig`, endpoints, environment), :mod:`~common.bus.keyexpr` (key
expressions), :mod:`~common.bus.memory` (:class:`MemoryBus`, no Zenoh) and :mod:`~common.bus.zenoh_bus`
(the only module that imports zenoh; :func:`open_bus` imports it when a bus is opened).

Services see only :class:`Bus` (payloads are ``bytes``; :mod:`common.messages` encodes them)::

    bus.publisher(key, express=False) -> Publisher      .put(payload)  .wait_matched(timeout_s)
    bus.latest(key, wake=True)        -> Latest         .take() -> bytes|None (non-blocking)
                                                        .wait(timeout_s) -> bytes|None
    bus.queue(key, capacity, wake=True, recover=False)  .drain() -> [(key, bytes)]  .wait(timeout_s)
                                      -> Queue          .drain_received() -> [Received]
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

- ``latest`` keeps only the newest sample; ``take`` consumes it, so a second ``take`` returns None until a
  newer sample arrives. ``queue`` keeps every sample in order; ``drain`` returns at most ``capacity`` items
  per call. Always drain a queue (a full Zenoh FIFO blocks the session's receive thread).
- Publishers drop rather than block under congestion (a stalled subscriber must not stall a control loop);
  ``express=True`` (for commands) sends at once, at the highest priority. On Zenoh every publisher keeps its
  last samples in a bounded cache, so a ``queue(..., recover=True)`` (the recorder's, the viewer's) fetches
  again what a router restart or a dropped link kept from it, in order, and counts what it could not
  (:class:`Received`: ``recovered``, ``missed_before``); every other subscription takes the samples as they come.
- Data and queries are received on channels and taken from the caller's thread. ``wake=False`` subscribes
  without waking :meth:`Bus.wait_activity`: for streams nobody waits on (the recorder's, the applied
  command beside the pose that follows it).
- ``set_arrival_handler(fn)``: the wake-up of a waking subscription also calls ``fn()`` on Zenoh's receive
  thread, and wakes ``wait_activity`` only when ``fn`` returns True - the one place user code runs on a
  Zenoh thread: the service loop's passes on arrival (``docs/architecture.md``, "Concurrency").
  :class:`MemoryBus` stores the handler and never calls it.
- A query whose queryable raises a :class:`~common.errors.SoftsmithError` gets an error reply with the
  text, and ``result()`` raises :class:`QueryError`; no reply within the timeout gives None.
- Key expressions follow Zenoh's rules; both implementations accept the same canonical subset (literal
  chunks, ``*`` and ``**``; no ``$`` DSL, no ``#``/``?``) and raise BusError otherwise.

:class:`BusConfig` holds the Zenoh endpoints; :meth:`BusConfig.resolve` makes a process's session from the
defaults, the environment - ``SOFTSMITH_ZENOH_MODE``, ``SOFTSMITH_ZENOH_CONNECT``, ``SOFTSMITH_ZENOH_LISTEN``
(comma-separated) and ``SOFTSMITH_ZENOH_CONFIG_FILE`` (a Zenoh JSON5 file: TLS certificates and, for the router,
the access control, written by :mod:`deploy.security`) - and the command line's ``--connect``, which wins.
:func:`open_bus` opens a config as given (the environment alone when none is given). Multicast scouting is off
unless asked for; every endpoint must be an explicit ``tcp/HOST:PORT`` or ``tls/HOST:PORT``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from common.bus.config import (
    DEFAULT_ENDPOINT,
    ENV_CONFIG_FILE,
    ENV_CONNECT,
    ENV_LISTEN,
    ENV_MODE,
    BusConfig,
    check_endpoint,
)
from common.bus.interface import Bus, Latest, PendingQuery, Publisher, Queryable, QueryError, Queue, Received, Token
from common.bus.keyexpr import check_key, key_intersects
from common.bus.memory import MemoryBus, MemoryHub

if TYPE_CHECKING:
    from common.bus.zenoh_bus import ZenohBus


def open_bus(config: BusConfig | None = None, *, environ: Mapping[str, str] | None = None) -> ZenohBus:
    """Open a Zenoh bus (zenoh is imported here, not when :mod:`common.bus` is: the memory bus and the config need
    none of it): :func:`common.bus.zenoh_bus.open_bus`."""
    from common.bus.zenoh_bus import open_bus as open_zenoh_bus

    return open_zenoh_bus(config, environ=environ)


__all__ = [
    "DEFAULT_ENDPOINT", "ENV_CONFIG_FILE", "ENV_CONNECT", "ENV_LISTEN", "ENV_MODE",
    "Bus", "BusConfig", "Latest", "MemoryBus", "MemoryHub", "PendingQuery", "Publisher", "Queryable",
    "QueryError", "Queue", "Received", "Token", "check_endpoint", "check_key", "key_intersects", "open_bus",
]
