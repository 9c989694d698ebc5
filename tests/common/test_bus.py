"""The bus: ZenohBus over a Python router on loopback and MemoryBus, run through the same tests.

Free ports are picked per run; waits are on liveliness, matching status or a deadline, never a
fixed sleep. Zenoh's own KeyExpr is the oracle for the key-expression matching of MemoryBus.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from waiting import wait_for

from common import messages as m
from common.bus import (
    ENV_CONNECT,
    ENV_LISTEN,
    ENV_MODE,
    Bus,
    BusConfig,
    MemoryBus,
    MemoryHub,
    QueryError,
    check_endpoint,
    check_key,
    key_intersects,
    open_bus,
)
from common.bus.interface import POLL_MAX_S
from common.bus.zenoh_bus import ZenohBus, zenoh_config
from common.config import build
from common.errors import BusError, ConfigError
from common.topics import Topics
from deploy.router import main as router_main
from deploy.router import run_router

REPO = Path(__file__).resolve().parents[2]
T = Topics(robot="bustest")
DEADLINE_S = 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drain_until_quiet(queue, *, last: bytes, quiet_s: float = 0.5) -> list[int]:
    """Drain ``queue`` until ``last`` arrived, or nothing new came for ``quiet_s`` (a dropped last sample),
    within the deadline; the payloads as ints, in arrival order."""
    got: list[bytes] = []
    deadline = time.monotonic() + DEADLINE_S
    heard = time.monotonic()
    while time.monotonic() < deadline and not (got and got[-1] == last) and time.monotonic() - heard < quiet_s:
        new = [p for _, p in queue.drain()]
        if new:
            got += new
            heard = time.monotonic()
        time.sleep(POLL_MAX_S)
    return [int(v) for v in got]


def warm_up(pub, receive: Callable[[], object]) -> None:
    """Put probes until one arrives. ``wait_matched`` says a subscriber exists, but samples sent in
    the first moments after a fresh declaration were seen lost (Zenoh routes still settling)."""
    deadline = time.monotonic() + DEADLINE_S
    while True:
        pub.put(b"probe")
        if wait_for(receive, 0.05, poll_s=POLL_MAX_S):
            wait_for(lambda: not receive(), 0.05, poll_s=POLL_MAX_S)  # swallow duplicates of the probe
            return
        assert time.monotonic() < deadline, "no probe arrived"


@pytest.fixture(params=["zenoh", "memory"])
def new_bus(request) -> Iterator[Callable[[], Bus]]:
    """Factory of bus sessions that can talk to each other; all are closed at the end."""
    made: list[Bus] = []
    if request.param == "zenoh":
        endpoint = request.getfixturevalue("router")

        def make() -> Bus:
            made.append(ZenohBus(BusConfig(mode="client", connect=(endpoint,))))
            return made[-1]
    else:
        hub = MemoryHub()

        def make() -> Bus:
            made.append(MemoryBus(hub))
            return made[-1]

    yield make
    for bus in made:
        bus.close()


def ask(client: Bus, server: Bus, key: str, payload: bytes | None = None) -> bytes | None:
    """Query ``key`` from ``client`` while serving ``server``'s queryables from this same thread.

    Retries while the queryable is not yet known to the router (declarations propagate asynchronously).
    """
    deadline = time.monotonic() + DEADLINE_S
    while True:
        pending = client.query(key, payload, timeout_s=2.0)
        served = wait_for(server.poll_queries, 0.5, poll_s=POLL_MAX_S)
        result = pending.result()
        if served or result is not None or time.monotonic() > deadline:
            return result


# ---------------------------------------------------------------------------------------------------
# pub/sub


def test_two_sessions_exchange_messages(new_bus):
    a, b = new_bus(), new_bus()
    latest = b.latest(T.pose)
    pub = a.publisher(T.pose)
    assert pub.wait_matched(DEADLINE_S)
    warm_up(pub, latest.take)
    pose = m.Pose.from_vector(12, 240_000_000, [0.1, 0.2, 0.3, 0.0, 0.5, -0.1])
    # streams drop under congestion: on a loaded machine a single sample may be lost, so send again until one
    # arrives (bounded by the deadline); what is checked is that what arrives is exactly what was sent
    deadline = time.monotonic() + DEADLINE_S
    data, puts = None, 0
    while data is None and time.monotonic() < deadline:
        pub.put(m.encode(pose))
        puts += 1
        data = latest.wait(0.2)
    assert data is not None and m.decode(data, m.Pose) == pose
    if puts == 1:
        assert latest.take() is None  # consumed (a re-sent copy could still be in flight otherwise)


def test_wait_activity_wakes_on_a_sample_and_times_out_without_one(new_bus):
    a, b = new_bus(), new_bus()
    queue = b.queue(T.pose, 16)
    latest = b.latest(T.servo_command)
    pose_pub, command_pub = a.publisher(T.pose), a.publisher(T.servo_command)
    assert pose_pub.wait_matched(DEADLINE_S) and command_pub.wait_matched(DEADLINE_S)
    warm_up(pose_pub, queue.drain)
    warm_up(command_pub, latest.take)
    b.wait_activity(0.0)  # clear what the warm-up left set
    t0 = time.monotonic()
    assert b.wait_activity(0.05) is False  # nothing arrives: the full timeout, then False
    assert time.monotonic() - t0 >= 0.045
    for pub, take in ((pose_pub, queue.drain), (command_pub, latest.take)):  # a queue and a latest alike
        woke = False
        deadline = time.monotonic() + DEADLINE_S
        while not woke and time.monotonic() < deadline:  # a stream sample may drop under load: send again
            pub.put(b"x")
            woke = b.wait_activity(0.5)
        assert woke and wait_for(take, DEADLINE_S, poll_s=POLL_MAX_S)
        b.wait_activity(0.0)  # a re-sent copy may have set it again
    # set while nobody waits (the service was busy polling): the next wait returns at once, then clears
    pose_pub.put(b"y")
    assert wait_for(lambda: b.wait_activity(0.0) or None, DEADLINE_S, poll_s=POLL_MAX_S)
    assert b.wait_activity(0.0) is False


def test_a_non_waking_subscription_keeps_its_samples_but_does_not_end_wait_activity(new_bus):
    a, b = new_bus(), new_bus()
    quiet_queue = b.queue(T.servo_applied, 16, wake=False)
    quiet_latest = b.latest(T.servo_command, wake=False)
    applied_pub, command_pub = a.publisher(T.servo_applied), a.publisher(T.servo_command)
    assert applied_pub.wait_matched(DEADLINE_S) and command_pub.wait_matched(DEADLINE_S)
    warm_up(applied_pub, quiet_queue.drain)
    warm_up(command_pub, quiet_latest.take)
    b.wait_activity(0.0)
    applied_pub.put(b"u")
    command_pub.put(b"c")
    t0 = time.monotonic()
    assert b.wait_activity(0.1) is False  # the samples arrive, nothing wakes
    assert time.monotonic() - t0 >= 0.095
    assert [p for _, p in quiet_queue.drain()] == [b"u"]  # but they are there, in order
    assert quiet_latest.take() == b"c"
    command_pub.put(b"d")
    assert quiet_latest.wait(DEADLINE_S) == b"d"  # wait() still works (it polls)
    applied_pub.put(b"v")
    assert [p for _, p in quiet_queue.wait(DEADLINE_S)] == [b"v"]


def test_latest_returns_the_newest(new_bus):
    a, b = new_bus(), new_bus()
    latest = b.latest(T.servo_command)
    everything = b.queue(T.servo_command, 500)
    pub = a.publisher(T.servo_command, express=True)
    assert pub.wait_matched(DEADLINE_S)
    warm_up(pub, everything.drain)
    assert wait_for(latest.take, DEADLINE_S, poll_s=POLL_MAX_S) == b"probe"  # clear the probe from the ring as well
    for i in range(100):
        pub.put(str(i).encode())
        if i % 10 == 9:  # bursts of ten, each a fraction of the link: a loaded machine drops fewer of them
            time.sleep(0.002)
    values = drain_until_quiet(everything, last=b"99")
    # in order; a burst may lose samples on a loaded machine (streams use CongestionControl.DROP), the last
    # one too - a sample dropped at the sender reaches neither subscriber, so "newest" is the queue's last
    assert values == sorted(set(values)) and len(values) >= 50, values
    seen: list[int] = []
    wait_for(lambda: (v := latest.take()) is not None and seen.append(int(v)) is None and seen[-1] == values[-1],
             DEADLINE_S, poll_s=POLL_MAX_S)
    assert seen[-1] == values[-1] and seen == sorted(seen) and len(seen) <= 2  # a ring of one, not a queue
    assert latest.take() is None


def test_queue_gets_all_1000_in_order(new_bus):
    a, b = new_bus(), new_bus()
    queue = b.queue(T.all(), 2000)
    pub = a.publisher(T.arm_shape)
    assert pub.wait_matched(DEADLINE_S)
    warm_up(pub, queue.drain)
    got: list[tuple[str, bytes]] = []
    # 10 bursts of 100: a DROP publisher may drop under a burst far faster than the link (1000 puts
    # take ~1.5 ms); the queue must keep everything that arrives, in order
    for burst in range(10):
        for i in range(burst * 100, burst * 100 + 100):
            pub.put(i.to_bytes(4, "little") + bytes(196))
        wait_for(lambda n=burst * 100 + 100: got.extend(queue.wait(0.1)) or len(got) >= n, DEADLINE_S,
                 poll_s=POLL_MAX_S)
    assert len(got) == 1000
    assert all(key == T.arm_shape for key, _ in got)
    assert [int.from_bytes(p[:4], "little") for _, p in got] == list(range(1000))


def test_wildcard_subscription_and_other_robot_filtered(new_bus):
    a, b = new_bus(), new_bus()
    queue = b.queue(T.all(), 10)
    mine, other = a.publisher(T.correction), a.publisher(Topics(robot="other").correction)
    assert mine.wait_matched(DEADLINE_S)
    warm_up(mine, queue.drain)
    other.put(b"not for us")
    mine.put(b"for us")
    got = wait_for(lambda: queue.wait(0.1), DEADLINE_S, poll_s=POLL_MAX_S)
    assert got == [(T.correction, b"for us")]


def test_a_session_receives_its_own_publications(new_bus):
    a = new_bus()
    latest = a.latest(T.reference)
    a.publisher(T.reference).put(b"self")
    assert latest.wait(DEADLINE_S) == b"self"


def test_memory_queue_drops_and_counts_when_full():
    hub = MemoryHub()
    a, b = MemoryBus(hub), MemoryBus(hub)
    q = b.queue(T.pose, 3)
    pub = a.publisher(T.pose)
    for i in range(5):
        pub.put(bytes([i]))
    assert q.drain() == [(T.pose, b"\x00"), (T.pose, b"\x01"), (T.pose, b"\x02")]
    assert q.dropped == 2
    assert q.wait(0.01) == []


def test_zenoh_publishers_use_drop_and_realtime_for_express(router):
    with ZenohBus(BusConfig(connect=(router,))) as a, ZenohBus(BusConfig(connect=(router,))) as b:
        raw = b.session.declare_subscriber(T.prefix + "/qos/*", zenoh.handlers.FifoChannel(16))
        stream, command = (
            a.publisher(T.prefix + "/qos/stream"),
            a.publisher(T.prefix + "/qos/cmd", express=True),
        )
        assert stream.wait_matched(DEADLINE_S) and command.wait_matched(DEADLINE_S)
        warm_up(stream, raw.try_recv)
        warm_up(command, raw.try_recv)
        stream.put(b"s")
        command.put(b"c")
        samples: dict[str, zenoh.Sample] = {}

        def collect() -> bool:
            while (s := raw.try_recv()) is not None:
                samples[s.payload.to_bytes().decode()] = s
            return len(samples) == 2

        assert wait_for(collect, DEADLINE_S, poll_s=POLL_MAX_S)
        assert samples["s"].congestion_control == zenoh.CongestionControl.DROP
        assert samples["s"].priority == zenoh.Priority.DATA and not samples["s"].express
        assert samples["c"].congestion_control == zenoh.CongestionControl.DROP
        assert samples["c"].priority == zenoh.Priority.REAL_TIME and samples["c"].express


# ---------------------------------------------------------------------------------------------------
# liveliness


def test_liveliness_token_appears_and_disappears(new_bus):
    a, b = new_bus(), new_bus()
    key = T.alive("predictor")
    assert not b.alive(key)
    assert b.wait_alive([key], 0.05) is False
    token = a.liveliness_token(key)
    assert b.wait_alive([key], DEADLINE_S)
    assert b.alive(key) and b.alive(T.alive_all())
    assert not b.alive(T.alive("controller"))
    token.close()
    assert wait_for(lambda: not b.alive(key), DEADLINE_S, poll_s=POLL_MAX_S)


def test_liveliness_token_disappears_when_the_session_closes(new_bus):
    a, b, observer = new_bus(), new_bus(), new_bus()
    a.liveliness_token(T.alive("sim"))  # reference not kept: the bus holds it until closed
    b.liveliness_token(T.alive("controller"))
    assert observer.wait_alive([T.alive("sim"), T.alive("controller")], DEADLINE_S)
    a.close()
    assert wait_for(lambda: not observer.alive(T.alive("sim")), DEADLINE_S, poll_s=POLL_MAX_S)
    assert observer.alive(T.alive("controller"))
    assert observer.wait_alive([T.alive("sim"), T.alive("controller")], 0.05) is False


def test_wait_alive_sees_a_token_declared_while_waiting(new_bus):
    a, b = new_bus(), new_bus()
    started = threading.Event()
    result: list[bool] = []

    def waiter() -> None:
        started.set()
        result.append(b.wait_alive([T.alive("viz")], DEADLINE_S))

    thread = threading.Thread(target=waiter)
    thread.start()
    started.wait(DEADLINE_S)
    a.liveliness_token(T.alive("viz"))
    thread.join(DEADLINE_S + 1)
    assert result == [True]


# ---------------------------------------------------------------------------------------------------
# queries


def test_queryable_answers_reads_and_writes(new_bus):
    server, client = new_bus(), new_bus()
    store = {"value": b"gain=1.0"}

    def handler(payload: bytes | None) -> bytes:
        if payload is None:
            return store["value"]
        if not payload.startswith(b"gain="):
            raise ConfigError(f"bad config write {payload!r}")
        store["value"] = payload
        return b"ok"

    server.queryable(T.config("controller"), handler)
    assert ask(client, server, T.config("controller")) == b"gain=1.0"
    assert ask(client, server, T.config("controller"), b"gain=2.5") == b"ok"
    assert ask(client, server, T.config("controller")) == b"gain=2.5"
    with pytest.raises(QueryError, match="bad config write"):
        ask(client, server, T.config("controller"), b"nonsense")
    assert store["value"] == b"gain=2.5"


def test_query_without_queryable_returns_none(new_bus):
    client = new_bus()
    assert client.get(T.config("nobody"), timeout_s=1.0) is None


def test_unanswered_query_times_out_with_none(new_bus):
    server, client = new_bus(), new_bus()
    server.queryable(T.config("sim"), lambda p: b"never served")
    assert ask(client, server, T.config("sim")) == b"never served"  # visible to the client now
    pending = client.query(T.config("sim"), timeout_s=0.2)
    assert pending.result() is None  # server never polled
    # the late query is still served (and its reply dropped) without error
    assert wait_for(server.poll_queries, 1.0, poll_s=POLL_MAX_S) in (0, 1)


def test_handler_bug_replies_an_error_and_raises_in_the_server(new_bus):
    server, client = new_bus(), new_bus()

    def handler(payload: bytes | None) -> bytes:
        raise ZeroDivisionError("bug")

    server.queryable(T.config("viz"), handler)
    deadline = time.monotonic() + DEADLINE_S
    while True:  # until the queryable is visible and the query reaches it
        pending = client.query(T.config("viz"), timeout_s=2.0)
        try:
            served = wait_for(server.poll_queries, 0.5, poll_s=POLL_MAX_S)
        except ZeroDivisionError:
            break
        assert not served and time.monotonic() < deadline
        pending.result()
    with pytest.raises(QueryError, match="internal error"):
        pending.result()


def test_memory_query_can_be_served_in_one_thread():
    hub = MemoryHub()
    server, client = MemoryBus(hub), MemoryBus(hub)
    server.queryable(T.config("sim"), lambda p: b"echo:" + (p or b""))
    pending = client.query(T.config("sim"), b"x", timeout_s=1.0)
    assert server.poll_queries() == 1
    assert pending.result() == b"echo:x"
    assert server.poll_queries() == 0


# ---------------------------------------------------------------------------------------------------
# closing, keys


def test_closed_bus_raises_bus_error(new_bus):
    bus = new_bus()
    pub, latest = bus.publisher(T.pose), bus.latest(T.pose)
    bus.close()
    bus.close()  # idempotent
    assert bus.closed
    for call in (
        lambda: pub.put(b"x"),
        latest.take,
        lambda: bus.publisher(T.pose),
        lambda: bus.latest(T.pose),
        lambda: bus.liveliness_token(T.alive("sim")),
        lambda: bus.get(T.config("sim")),
    ):
        with pytest.raises(BusError):
            call()


def test_context_manager_closes(new_bus):
    with new_bus() as bus:
        assert not bus.closed
    assert bus.closed


BAD_KEYS = ["", "/a", "a/", "a//b", "a/#/b", "a?b", "a/$*", "a*b/c", "a/**/**", "a/**/*"]


@pytest.mark.parametrize("key", BAD_KEYS)
def test_bad_keys_rejected_by_both(key, new_bus):
    bus = new_bus()
    with pytest.raises(BusError):
        bus.latest(key)


def test_keys_rejected_here_that_zenoh_accepts_are_only_non_canonical_or_dsl():
    for key in BAD_KEYS:
        try:
            zenoh_ok = str(zenoh.KeyExpr(key)) == key
        except zenoh.ZError:
            zenoh_ok = False
        assert not zenoh_ok or "$" in key, key  # zenoh accepts a/$* (DSL), which we do not support


def test_keys_accepted_here_are_canonical_for_zenoh():
    for key in [
        "a",
        "a/b",
        "a/*",
        "a/**",
        "*/**",
        "a/*/c/**",
        "@a/b",
        "a/@b/*",
        "x-y_z/1.5",
        T.all(),
        T.alive_all(),
    ]:
        assert check_key(key) == key
        assert str(zenoh.KeyExpr(key)) == key
    assert check_key(T.pose, wildcards=False) == T.pose


def test_publisher_and_token_need_concrete_keys(new_bus):
    bus = new_bus()
    for call in (lambda: bus.publisher(T.all()), lambda: bus.liveliness_token(T.alive_all())):
        with pytest.raises(BusError, match="wildcards"):
            call()
    with pytest.raises(TypeError):
        bus.publisher(T.pose).put("text")  # type: ignore[arg-type]


INTERSECTION_CASES = [
    ("a/b", "a/b"),
    ("a/b", "a/c"),
    ("a/*", "a/b"),
    ("a/*", "a/b/c"),
    ("a/**", "a"),
    ("a/**", "a/b/c"),
    ("**", "x/y"),
    ("a/**/c", "a/c"),
    ("a/**/c", "a/b/d/c"),
    ("a/**/c", "a/b/d"),
    ("*/b", "a/*"),
    ("a/*/c/**", "**/b/*"),
    ("a/*", "a/@x"),
    ("a/**", "a/@x/y"),
    ("a/@x", "a/@x"),
    ("a/**/@x", "a/@x"),
    ("a/*/**", "a"),
    ("a/*/**", "a/b"),
    ("**/z", "a/**"),
    ("a/b/**", "*/c/**"),
    ("softsmith/sim0/*/alive", "softsmith/sim0/tracker/alive"),
    ("softsmith/sim0/**", "softsmith/sim1/tracker/pose"),
]


@pytest.mark.parametrize(("a", "b"), INTERSECTION_CASES)
def test_memory_key_matching_agrees_with_zenoh(a, b):
    expected = zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))
    assert key_intersects(a, b) == expected
    assert key_intersects(b, a) == expected


# ---------------------------------------------------------------------------------------------------
# configuration


def test_generated_config_has_multicast_and_gossip_off_and_explicit_endpoints():
    for cfg in (
        BusConfig(),
        BusConfig(mode="peer", connect=("tcp/127.0.0.1:7447",)),
        BusConfig(mode="router", connect=(), listen=("tcp/127.0.0.1:7448",)),
    ):
        conf = zenoh_config(cfg)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        assert json.loads(conf.get_json("mode")) == cfg.mode
        assert json.loads(conf.get_json("connect/endpoints")) == list(cfg.connect)
        # the peer/router defaults (tcp/[::]:0, tcp/[::]:7447) are replaced by what we asked for
        assert json.loads(conf.get_json("listen/endpoints")) == list(cfg.listen)
        if cfg.mode != "client":  # a peer or router links with its endpoints only: no gossip either
            assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(zenoh_config(BusConfig(connect_timeout_ms=1234)).get_json("connect/timeout_ms")) == 1234
    peer = BusConfig(mode="peer", connect=("tcp/127.0.0.1:7447",), connect_timeout_ms=300)
    assert json.loads(zenoh_config(peer).get_json("connect/timeout_ms")) == 300
    with pytest.raises(ConfigError, match="never retries"):
        BusConfig(mode="peer", connect=("tcp/127.0.0.1:7447",), connect_timeout_ms=0)
    # zenoh's own defaults, for contrast: multicast and gossip scouting are not disabled unless we say so
    assert json.loads(zenoh.Config().get_json("scouting/multicast/enabled")) in (None, True)
    assert json.loads(zenoh.Config().get_json("scouting/gossip/enabled")) in (None, True)


@pytest.mark.parametrize(
    "endpoint",
    [
        "udp/127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:0",
        "tcp/127.0.0.1:70000",
        "tcp/224.0.0.224:7446",
        "tcp/[ff02::1]:7447",
        "tcp/127.0.0.1:7447#iface=lo",
        "tcp/127.0.0.1:7447?x=1",
        "127.0.0.1:7447",
        "tcp/0.0.0.0:7447",
        "tcp/[::]:7447",
        "",
        7447,
    ],
)
def test_non_explicit_connect_endpoints_rejected(endpoint):
    with pytest.raises(ConfigError):
        BusConfig(connect=(endpoint,))


def test_endpoint_forms_accepted():
    assert check_endpoint("tcp/localhost:7447", listen=False) == "tcp/localhost:7447"
    assert check_endpoint("tcp/[::1]:7447", listen=False) == "tcp/[::1]:7447"
    assert check_endpoint("tcp/0.0.0.0:7447", listen=True) == "tcp/0.0.0.0:7447"
    with pytest.raises(ConfigError):
        check_endpoint("tcp/0.0.0.0:0", listen=True)


@pytest.mark.parametrize(
    "changes",
    [
        {"mode": "server"},
        {"connect_timeout_ms": -2},
        {"connect_timeout_ms": 1.5},
        {"connect": ()},
        {"mode": "router", "connect": (), "listen": ()},
    ],
)
def test_bus_config_validation(changes):
    with pytest.raises(ConfigError):
        BusConfig(**changes)


def test_bus_config_from_toml_mapping():
    cfg = build(
        BusConfig, {"mode": "peer", "connect": ["tcp/10.0.0.2:7447"], "listen": ["tcp/10.0.0.1:7450"]}
    )
    assert cfg.connect == ("tcp/10.0.0.2:7447",) and cfg.listen == ("tcp/10.0.0.1:7450",)
    with pytest.raises(ConfigError, match="unknown config key"):
        build(BusConfig, {"endpoints": []})


def test_environment_overrides():
    base = BusConfig(connect=("tcp/127.0.0.1:7447",))
    assert BusConfig.from_env(base, {}) == base
    env = {
        ENV_CONNECT: " tcp/10.0.0.5:7447 , tcp/10.0.0.6:7447 ",
        ENV_MODE: "peer",
        ENV_LISTEN: "tcp/10.0.0.1:7460",
    }
    cfg = BusConfig.from_env(base, env)
    assert cfg.mode == "peer"
    assert cfg.connect == ("tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447")
    assert cfg.listen == ("tcp/10.0.0.1:7460",)
    router_cfg = BusConfig.from_env(
        base, {ENV_MODE: "router", ENV_CONNECT: "", ENV_LISTEN: "tcp/127.0.0.1:7447"}
    )
    assert router_cfg.connect == () and router_cfg.mode == "router"
    with pytest.raises(ConfigError, match="from environment"):
        BusConfig.from_env(base, {ENV_CONNECT: "udp/224.0.0.224:7446"})


def test_open_bus_uses_the_environment_when_given_no_config(router):
    unreachable = BusConfig(connect=(f"tcp/127.0.0.1:{free_port()}",), connect_timeout_ms=0)
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(unreachable)
    with open_bus(environ={ENV_CONNECT: router}) as bus:
        assert bus.config.connect == (router,)
        with ZenohBus(BusConfig(connect=(router,))) as other:
            other.liveliness_token(T.alive("launcher"))
            assert bus.wait_alive([T.alive("launcher")], DEADLINE_S)
    # a config given is opened as it is: the environment was read when it was made (BusConfig.resolve)
    with pytest.raises(BusError, match="cannot open"):
        open_bus(unreachable)
    with pytest.raises(TypeError, match="not both"):
        open_bus(unreachable, environ={ENV_CONNECT: router})


# ---------------------------------------------------------------------------------------------------
# the router


def test_router_rejects_bad_or_taken_endpoints(router):
    assert router_main(["--listen", "udp/127.0.0.1:7447"]) == 2
    assert router_main(["--listen", router]) == 2  # port already taken by the module's router
    with pytest.raises(ConfigError):
        run_router(["tcp/127.0.0.1:0"], threading.Event())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_router_process_routes_and_stops_cleanly_on_signal(sig):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.router", "--listen", endpoint],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        cfg = BusConfig(connect=(endpoint,), connect_timeout_ms=int(DEADLINE_S * 1000))
        with ZenohBus(cfg) as a, ZenohBus(cfg) as b:
            a.liveliness_token(T.alive("tracker"))
            assert b.wait_alive([T.alive("tracker")], DEADLINE_S)
            latest = b.latest(T.pose)
            pub = a.publisher(T.pose)
            assert pub.wait_matched(DEADLINE_S)
            warm_up(pub, latest.take)
            pub.put(b"through the router process")
            assert latest.wait(DEADLINE_S) == b"through the router process"
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert "router closed" in out


def test_a_process_that_never_closes_its_bus_still_exits():
    """Regression: a waiting subscriber with an indirect Python callback kept the interpreter alive."""
    code = (
        "from common.bus import BusConfig\nfrom common.bus.zenoh_bus import ZenohBus\n"
        "bus = ZenohBus(BusConfig(mode='peer', connect=()))\n"
        "latest, queue = bus.latest('exit/test'), bus.queue('exit/**', 4)\n"
        "bus.publisher('exit/test').put(b'x')\n"
        "assert latest.wait(5.0) == b'x' and queue.wait(5.0)\n"
        "bus.liveliness_token('exit/alive')\n"
        "raise SystemExit(3)  # no close()\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=DEADLINE_S * 3,
    )
    assert proc.returncode == 3, proc.stderr
    assert "left open at exit" in proc.stderr
