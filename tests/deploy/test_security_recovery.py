"""Recovery through the router's access control: in a secured deployment (mutual TLS, deny by default) a router
restart still leaves no hole in a recovering queue, and no party can slip samples of another's stream into it by
way of the recovery (a cache it answers from, a heartbeat that makes the subscriber ask).

A secured router in a subprocess (killed and started again, as the supervisor does), and in this process the
tracker's session publishing numbered poses, the viewer's session - an impostor - publishing poses of its own
numbered from 0 as well, and the recorder's recovering queue. Oracles: the tracker's numbers (all of them, in
order, once) and the impostor's marker (none of it).
"""

from __future__ import annotations

import threading
import time

import pytest
from waiting import wait_for

from common.bus import Received
from common.bus.zenoh_bus import ZenohBus
from common.topics import Topics
from deploy.security import make_deployment, secure_bus_config
from deploy.stack import Stack, free_port, wait_port

ROBOT = "secrec0"
T = Topics(ROBOT)
DEADLINE_S = 30.0
PERIOD_S = 0.01


@pytest.fixture
def secured(tmp_path):
    deployment = make_deployment(tmp_path / "certs", ROBOT, hosts=("127.0.0.1",), days=1)
    stack = Stack(tmp_path, free_port(), ROBOT, deployment=deployment)
    buses: list[ZenohBus] = []

    def start_router():
        child = stack.start_router()
        assert wait_port(stack.port, DEADLINE_S), "the secured router did not listen"
        return child

    def session(name: str) -> ZenohBus:
        buses.append(ZenohBus(secure_bus_config(deployment.config_files[name], connect=[stack.endpoint],
                                                connect_timeout_ms=-1)))
        return buses[-1]

    yield start_router, session
    for bus in buses:
        bus.close()
    stack.stop()


def publish(pub, prefix: bytes, stop: threading.Event, count: list[int]) -> threading.Thread:
    def run() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            pub.put(prefix + str(count[0]).encode())
            count[0] += 1
            time.sleep(max(0.0, t0 + count[0] * PERIOD_S - time.monotonic()))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_secured_router_restart_is_recovered_from_the_legitimate_publisher_only(secured):
    start_router, session = secured
    router = start_router()
    queue = session("recorder").queue(T.all(), 65536, wake=False, recover=True)
    tracker, impostor = session("tracker").publisher(T.pose), session("viz").publisher(T.pose)
    stop, sent, faked = threading.Event(), [0], [0]
    threads = [publish(tracker, b"", stop, sent), publish(impostor, b"fake ", stop, faked)]
    got: list[Received] = []

    def until(n: int) -> None:
        def done() -> bool:
            got.extend(queue.drain_received())
            return bool(got) and not got[-1].payload.startswith(b"fake") and int(got[-1].payload) >= n

        wait_for(done, DEADLINE_S, f"sample {n}", poll_s=0.01)

    try:
        until(20)
        router.proc.kill()
        router.proc.wait()
        router = start_router()
        until(sent[0] + 50)
    finally:
        stop.set()
        for t in threads:
            t.join(DEADLINE_S)
    until(sent[0] - 1)
    time.sleep(1.0)  # two heartbeat periods: an impostor's heartbeat, were it let through, would be asked about
    got.extend(queue.drain_received())
    assert faked[0] > 0 and not any(r.payload.startswith(b"fake") for r in got)  # nothing of the impostor's
    numbers = [int(r.payload) for r in got]
    assert numbers == list(range(numbers[0], sent[0]))  # every one of the tracker's, in order, once
    assert queue.missed == 0 and queue.recovered > 0  # the restart cut the stream; the cache filled it in
