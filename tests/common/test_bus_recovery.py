"""Recovery on the Zenoh bus (``zenoh.ext``): a ``queue(..., recover=True)`` gets back, from the publishers'
caches, what a router restart kept from it, in order; what the cache no longer holds is counted, never silent.

A router in a subprocess (killed with SIGKILL and started again on the same port, as the supervisor of
``softsmith up`` does), a publisher and three subscribers in this process, each a client of the router. The
publisher numbers its payloads 0, 1, 2, ... every 10 ms. Oracles: those numbers (every one must arrive, in order;
a hole must be exactly what ``missed_before`` says), and a plain queue beside the recovering one on the same
publisher, which shows what the outage lost.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from waiting import wait_for

from common.bus import BusConfig, Received
from common.bus.zenoh_bus import CACHE_SAMPLES, ZenohBus
from common.topics import Topics
from deploy.stack import Stack, free_port, wait_port

T = Topics("recover0")
PERIOD_S = 0.01
DEADLINE_S = 30.0


class Rig:
    """The router (a subprocess of a :class:`Stack`), sessions on it, and a numbered stream."""

    def __init__(self, tmp_path: Path) -> None:
        self.stack = Stack(tmp_path, free_port(), "recover0")
        self.router = self.start_router()
        self.buses: list[ZenohBus] = []
        self.stop = threading.Event()
        self.sent = 0
        self._thread: threading.Thread | None = None

    def start_router(self):
        child = self.stack.start("router", ["router", "--listen", self.stack.endpoint])
        assert wait_port(self.stack.port, DEADLINE_S), "the router did not listen"
        return child

    def bus(self) -> ZenohBus:
        self.buses.append(ZenohBus(BusConfig(connect=(self.stack.endpoint,), connect_timeout_ms=-1)))
        return self.buses[-1]

    def publish(self, pub) -> None:
        def run() -> None:
            t0 = time.monotonic()
            while not self.stop.is_set():
                pub.put(str(self.sent).encode())
                self.sent += 1
                time.sleep(max(0.0, t0 + self.sent * PERIOD_S - time.monotonic()))

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def restart_router(self) -> None:
        """SIGKILL the router, then start a new one on the same port (the sessions reconnect on their own)."""
        self.router.proc.kill()
        self.router.proc.wait()
        self.router = self.start_router()

    def end(self) -> int:
        """Stop publishing; the number of samples sent."""
        self.stop.set()
        if self._thread is not None:
            self._thread.join(DEADLINE_S)
        return self.sent

    def close(self) -> None:
        self.end()
        for bus in self.buses:
            bus.close()
        self.stack.stop()


@pytest.fixture
def rig(tmp_path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    yield r
    r.close()


def collect(queue, into: list[Received], until_number: int) -> None:
    """Drain ``queue`` into ``into`` until the sample numbered ``until_number`` is there (or the deadline)."""
    def done() -> bool:
        into.extend(r for r in queue.drain_received() if r.payload != b"probe")
        return bool(into) and int(into[-1].payload) >= until_number

    wait_for(done, DEADLINE_S, f"sample {until_number} on {queue.key}", poll_s=0.01)


def run_outage(rig: Rig, recovering, plain) -> tuple[list[Received], list[Received], int]:
    """Publish, restart the router mid-stream, publish on until both sessions are back; what each queue got and
    how many were sent."""
    pub = rig.bus().publisher(T.pose)
    got, plain_got = [], []
    rig.publish(pub)
    collect(recovering, got, 20)  # the stream flows through the first router
    rig.restart_router()
    mark = rig.sent
    collect(recovering, got, mark + 50)  # ... and through the new one
    collect(plain, plain_got, mark + 50)
    sent = rig.end()
    collect(recovering, got, sent - 1)
    collect(plain, plain_got, sent - 1)
    return got, plain_got, sent


def numbers(received: list[Received]) -> list[int]:
    return [int(r.payload) for r in received]


def test_a_router_restart_leaves_no_hole_in_a_recovering_queue(rig):
    recovering = rig.bus().queue(T.all(), 65536, wake=False, recover=True)
    plain = rig.bus().queue(T.all(), 65536, wake=False)
    got, plain_got, sent = run_outage(rig, recovering, plain)
    first = numbers(got)[0]  # the subscriber may have come after the first samples: not a hole
    lost = sorted(set(range(first, sent)) - set(numbers(plain_got)))
    assert lost, "the router restart lost nothing on the plain queue: no outage to recover from"
    assert numbers(got) == list(range(first, sent))  # every one, in order, none twice
    assert recovering.missed == 0 and all(r.missed_before == 0 for r in got)
    recovered = [int(r.payload) for r in got if r.recovered]
    # what came from the cache is what the outage took from the plain queue (a sample the heartbeat found
    # late rather than lost may come from the cache too: the recovered ones include the lost ones)
    assert set(lost) <= set(recovered) and recovering.recovered == len(recovered)
    assert len({r.source for r in got}) == 1 and got[0].source
    assert lost[-1] - lost[0] + 1 < CACHE_SAMPLES  # the outage fitted in the cache, as it must to be recovered
    print(f"\nrouter restart: {len(lost)} samples lost on the plain queue ({lost[0]}-{lost[-1]}), "
          f"{len(recovered)} recovered, 0 missed")


def test_what_the_cache_no_longer_holds_is_counted_where_it_was(rig):
    """A cache of 5 samples against an outage of tens: the recovering queue gets the last 5 of the gap back and
    reports the rest as ``missed_before`` on the first sample after it - exactly the numbers that never came."""
    publisher_bus = rig.bus()
    publisher_bus.cache_samples = 5
    recovering = rig.bus().queue(T.all(), 65536, wake=False, recover=True)
    plain = rig.bus().queue(T.all(), 65536, wake=False)
    pub = publisher_bus.publisher(T.pose)
    got, plain_got = [], []
    rig.publish(pub)
    collect(recovering, got, 20)
    rig.restart_router()
    mark = rig.sent
    collect(recovering, got, mark + 50)
    sent = rig.end()
    collect(recovering, got, sent - 1)
    collect(plain, plain_got, sent - 1)
    values = numbers(got)
    assert values == sorted(set(values))  # in order, none twice
    first = values[0]
    holes = sorted(set(range(first, sent)) - set(values))
    assert len(holes) > 5, "the outage was not longer than the cache"
    # each hole is announced, with its size, by the sample that follows it
    announced = {int(r.payload): r.missed_before for r in got if r.missed_before}
    expected: dict[int, int] = {}
    for n in holes:
        after = next(v for v in values if v > n)
        expected[after] = expected.get(after, 0) + 1
    assert announced == expected
    assert recovering.missed == len(holes)
    lost_live = set(range(first, sent)) - set(numbers(plain_got))
    assert set(holes) <= lost_live  # only what the outage took can be missing
