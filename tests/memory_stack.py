"""A lockstep run of services on one in-memory bus, polled in a fixed order from the test's thread.

Used by the recorder, replay and reference tests: the services are the real ones (``SimService``,
``ControllerService``, ``PredictorService``, ``RecorderService``, ``ReferenceService``), only the transport is
:class:`~common.bus.MemoryBus`, so a run is deterministic and needs no network.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from common import messages as msg
from common.bus import MemoryBus, MemoryHub
from common.service import Service
from common.topics import Topics
from services.sim.service import SimService

#: the longest a lockstep run of a test may take (s)
RUN_DEADLINE_S = 120.0


def run_lockstep(
    config,
    makers: Sequence[Callable[[MemoryBus], Service]],
    *,
    topics: Topics,
    seed: int = 0,
    hub: MemoryHub | None = None,
    between: Callable[[int], None] | None = None,
) -> tuple[list[tuple[str, bytes]], list[Service]]:
    """Run the sim (first) and the services made by ``makers`` (polled in that order after it) until the sim's
    run is over; every message published, in order, and the services (closed). ``between(k)`` runs after each
    round of passes with the sim's next tick k (a test's hook to publish, or to stop publishing)."""
    hub = hub or MemoryHub()
    spy = MemoryBus(hub)
    everything = spy.queue(topics.all(), 1_000_000)
    sim = SimService(MemoryBus(hub), config, seed=seed, lockstep=True, topics=topics)
    services: list[Service] = [sim, *(make(MemoryBus(hub)) for make in makers)]
    spy.publisher(topics.run_control).put(msg.encode(msg.RunControl(0, time.time_ns(), command="start",
                                                                    run_id="test")))
    deadline = time.monotonic() + RUN_DEADLINE_S
    while not sim.done:
        assert time.monotonic() < deadline, "lockstep run stalled"
        for s in services:
            s.poll(time.monotonic())
        if between is not None:
            between(sim.k)
    for s in services[1:]:  # what the sim's last messages started
        s.poll(time.monotonic())
    for s in services:
        s.close()
    return everything.drain(), services
