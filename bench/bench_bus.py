"""Round-trip latency of a 200-byte msgpack message over a local Python Zenoh router.

Figures, all measured in this run on loopback:

- ``wrapper``: ``ZenohBus`` publisher -> router -> echo process (``ZenohBus.latest().wait()`` then
  ``put``) -> router -> ``latest().wait()`` here. This is what the services do.
- ``raw`` (the baseline): the same path with plain zenoh sessions, ``FifoChannel`` subscribers and a
  blocking ``recv()`` on both ends, no wrapper.
- ``memory``: ``MemoryBus`` round trip to an echo thread in this process (no network; for scale).

The router and both echoes run in their own processes (``subprocess``; no fork after a session is
open). Raw and wrapper round trips are measured in alternating blocks, so a change of machine load
during the run (2 shared cores) hits both alike. Prints p50/p99 in microseconds and the
wrapper/raw ratio.

    .venv/bin/python bench/bench_bus.py [--n 2000]      or      python -m bench bus
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from common.bus import BusConfig, MemoryBus  # noqa: E402
from common.bus.zenoh_bus import ZenohBus, zenoh_config  # noqa: E402

KEYS = {mode: (f"softsmith/bench/{mode}/ping", f"softsmith/bench/{mode}/pong") for mode in ("raw", "wrapper")}
ALIVE = {mode: f"softsmith/bench/{mode}/alive" for mode in ("raw", "wrapper")}
STOP = b"stop"
SIZE_BYTES = 200
BLOCKS = 8


def payload(seq: int) -> bytes:
    """A msgpack map of exactly SIZE_BYTES bytes carrying ``seq``."""
    base = len(msgpack.packb({"seq": seq, "pad": b""}))  # bin8 header is 2 bytes for 0..255 bytes
    data = msgpack.packb({"seq": seq, "pad": bytes(SIZE_BYTES - base)})
    assert len(data) == SIZE_BYTES, len(data)
    return data


def seq_of(data: bytes) -> int:
    return int(msgpack.unpackb(data)["seq"])


# ---------------------------------------------------------------------------------------------------
# echo processes


def echo_wrapper(endpoint: str) -> None:
    ping_key, pong_key = KEYS["wrapper"]
    with ZenohBus(BusConfig(connect=(endpoint,))) as bus:
        ping, pong = bus.latest(ping_key), bus.publisher(pong_key)
        bus.liveliness_token(ALIVE["wrapper"])
        while True:
            data = ping.wait(1.0)
            if data == STOP:
                return
            if data is not None:
                pong.put(data)


def echo_raw(endpoint: str) -> None:
    ping_key, pong_key = KEYS["raw"]
    with zenoh.open(zenoh_config(BusConfig(connect=(endpoint,)))) as session:
        sub = session.declare_subscriber(ping_key, zenoh.handlers.FifoChannel(64))
        pub = session.declare_publisher(pong_key, congestion_control=zenoh.CongestionControl.DROP)
        token = session.liveliness().declare_token(ALIVE["raw"])
        while True:
            data = sub.recv().payload.to_bytes()
            if data == STOP:
                break
            pub.put(data)
        token.undeclare()


def start(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=env)


# ---------------------------------------------------------------------------------------------------
# measurement: each side returns ``one(seq) -> round trip ns`` and a ``stop()``


def wrapper_side(bus: ZenohBus) -> tuple[Callable[[int], int], Callable[[], None]]:
    ping_key, pong_key = KEYS["wrapper"]
    pub, pong = bus.publisher(ping_key), bus.latest(pong_key)
    assert pub.wait_matched(10.0) and bus.wait_alive([ALIVE["wrapper"]], 10.0), "wrapper echo not reachable"

    def one(seq: int) -> int:
        data = payload(seq)
        t0 = time.perf_counter_ns()
        pub.put(data)
        while True:
            reply = pong.wait(0.1)
            if reply is not None and seq_of(reply) == seq:
                return time.perf_counter_ns() - t0
            if reply is None:  # a lost ping (DROP, or routes still settling) is sent again
                pub.put(data)

    return one, lambda: pub.put(STOP)


def raw_side(session: zenoh.Session) -> tuple[Callable[[int], int], Callable[[], None]]:
    ping_key, pong_key = KEYS["raw"]
    sub = session.declare_subscriber(pong_key, zenoh.handlers.FifoChannel(64))
    pub = session.declare_publisher(ping_key, congestion_control=zenoh.CongestionControl.DROP)
    deadline = time.monotonic() + 10.0
    while not list(session.liveliness().get(ALIVE["raw"], timeout=1.0)) or not pub.matching_status:
        assert time.monotonic() < deadline, "raw echo not reachable"
        time.sleep(0.01)
    # the first samples after a declaration can be lost: make sure the path works before timing
    # with blocking recv() (which has no timeout)
    while True:
        pub.put(payload(0))
        time.sleep(0.01)
        if sub.try_recv() is not None:
            break
        assert time.monotonic() < deadline, "raw echo does not answer"
    while sub.try_recv() is not None:
        pass

    def one(seq: int) -> int:
        data = payload(seq)
        t0 = time.perf_counter_ns()
        pub.put(data)
        while seq_of(sub.recv().payload.to_bytes()) != seq:
            pass
        return time.perf_counter_ns() - t0

    return one, lambda: pub.put(STOP)


def round_trips_memory(n: int, warmup: int) -> np.ndarray:
    main_bus = MemoryBus()
    echo_bus = main_bus.session()
    ping, pong_pub = echo_bus.latest("m/ping"), echo_bus.publisher("m/pong")

    def echo() -> None:
        while (data := ping.wait(5.0)) != STOP:
            if data is not None:
                pong_pub.put(data)

    thread = threading.Thread(target=echo)
    thread.start()
    try:
        pub, pong = main_bus.publisher("m/ping"), main_bus.latest("m/pong")
        out = []
        for i in range(n + warmup):
            t0 = time.perf_counter_ns()
            pub.put(payload(i))
            while (reply := pong.wait(1.0)) is None or seq_of(reply) != i:
                pass
            if i >= warmup:
                out.append(time.perf_counter_ns() - t0)
        pub.put(STOP)
    finally:
        thread.join(5.0)
        main_bus.close()
        echo_bus.close()
    return np.array(out) / 1e3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def summary(name: str, us: np.ndarray) -> tuple[float, float]:
    p50, p99 = float(np.percentile(us, 50)), float(np.percentile(us, 99))
    print(f"{name:8s} n={len(us):5d}  p50 {p50:8.1f} us   p99 {p99:8.1f} us   max {us.max():8.1f} us")
    return p50, p99


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="round trips per figure (default 2000)")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--echo", choices=["wrapper", "raw"], help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = parser.parse_args([] if argv is None else argv)  # python -m bench calls main() bare
    if args.echo == "wrapper":
        echo_wrapper(args.endpoint)
        return 0
    if args.echo == "raw":
        echo_raw(args.endpoint)
        return 0

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [start(["-m", "deploy.router", "--listen", endpoint, "--log-level", "WARNING"])]
    times: dict[str, list[int]] = {"raw": [], "wrapper": []}
    try:
        cfg = BusConfig(connect=(endpoint,), connect_timeout_ms=10_000)
        print(f"router: python -m deploy.router on {endpoint}; payload {SIZE_BYTES} B msgpack; loopback")
        with ZenohBus(cfg) as bus, zenoh.open(zenoh_config(cfg)) as session:
            procs += [
                start([__file__, "--echo", mode, "--endpoint", endpoint]) for mode in ("raw", "wrapper")
            ]
            sides = {"raw": raw_side(session), "wrapper": wrapper_side(bus)}
            for one, _ in sides.values():
                for i in range(args.warmup):
                    one(i)
            block = max(1, args.n // BLOCKS)
            seq = args.warmup
            for _ in range(BLOCKS):
                for mode, (one, _) in sides.items():
                    for _ in range(block):
                        times[mode].append(one(seq))
                        seq += 1
            for _, stop in sides.values():
                stop()
            for p in procs[1:]:
                p.wait(10)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    memory = round_trips_memory(args.n, args.warmup)

    raw50, raw99 = summary("raw", np.array(times["raw"]) / 1e3)
    w50, w99 = summary("wrapper", np.array(times["wrapper"]) / 1e3)
    summary("memory", memory)
    print(f"ratio wrapper/raw (baseline: raw zenoh, same router, this run): p50 {w50 / raw50:.2f}x", end="")
    print(f"  p99 {w99 / raw99:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
