"""The recovery cache of the Zenoh bus's publishers (:data:`common.bus.zenoh_bus.CACHE_SAMPLES`): its bound, its
memory, and what a put costs with it.

    python -m bench recovery                                   # the defaults below
    python -m bench.bench_recovery --publishers 10 --payload 256 --caches 0 64 512 2048

1. **Bound.** A publisher that has put N samples answers a query of its cache - the query a recovering subscriber
   sends after a gap, ``<key>/@adv/**`` - with the newest min(N, cache) of them. Checked for N below and above
   the bound.
2. **Memory.** Resident memory (VmRSS) of a fresh process that declares ``--publishers`` publishers (a stack has
   about ten: one per stream and publisher) with a cache of C samples and puts 2 C + 100 payloads of
   ``--payload`` bytes on each (the recorded messages are 110-660 bytes, the pose 160, the controller state
   270), minus the same with plain publishers (C = 0), each in its own subprocess, ``--repeats`` times (the
   median is printed): the cost per publisher and per cached sample.
3. **Put.** The median time of one ``Publisher.put`` of ``--payload`` bytes through the bus wrapper, with the cache
   against plain, in alternating blocks (no subscriber: the cache and the numbering are the difference). The
   hot path's own figure with and without it is ``python -m bench loop`` on the two trees.

A single isolated peer session (no router, no endpoint). Timings on a shared machine scatter; the memory does not
depend on the load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from common.bus import BusConfig
from common.bus.zenoh_bus import CACHE_SAMPLES, ZenohBus

KEY = "bench/recovery/stream"


def isolated_bus(cache_samples: int) -> ZenohBus:
    bus = ZenohBus(BusConfig(mode="peer", connect=()))
    bus.cache_samples = cache_samples
    return bus


def rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def cached_replies(bus: ZenohBus, key: str, most: int) -> list[int]:
    """The sample numbers (payload prefixes) the publishers' caches on ``key`` answer with, in reply order (at
    most ``most``: a local queryable replies before ``get`` returns, so the channel must hold them all)."""
    got = []
    # as the advanced subscriber asks: every reply kept (not consolidated), and its key is the stream's own
    replies = bus.session.get(f"{key}/@adv/**", zenoh.handlers.FifoChannel(most + 16), timeout=5.0,
                              consolidation=zenoh.ConsolidationMode.NONE, accept_replies=zenoh.ReplyKeyExpr.ANY)
    for reply in replies:
        if reply.ok is not None:
            got.append(int(reply.ok.payload.to_bytes().split(b" ", 1)[0]))
    return got


def check_bound(cache: int) -> dict[str, object]:
    """Put cache // 2 samples, then 3 * cache: what the cache answers each time."""
    with isolated_bus(cache) as bus:
        pub = bus.publisher(KEY)
        sent = 0
        answers = {}
        for total in (cache // 2, 3 * cache):
            while sent < total:
                pub.put(f"{sent} ".encode())
                sent += 1
            answers[total] = cached_replies(bus, KEY, 3 * cache)
    ok = all(got == list(range(max(0, n - cache), n)) for n, got in answers.items())
    return {"cache": cache, "answers": {n: (len(g), g[0] if g else None, g[-1] if g else None)
                                        for n, g in answers.items()}, "bound_holds": ok}


def child_memory(cache: int, publishers: int, payload: int) -> dict[str, int]:
    """(in the subprocess) VmRSS before the publishers, and after their puts."""
    with isolated_bus(cache) as bus:
        data = bytes(payload)
        time.sleep(0.2)  # the session's threads started
        before = rss_kib()
        pubs = [bus.publisher(f"{KEY}/{i}") for i in range(publishers)]
        for _ in range(2 * cache + 100):
            for pub in pubs:
                pub.put(data)
        after = rss_kib()
    return {"before_kib": before, "after_kib": after}


def memory(cache: int, publishers: int, payload: int) -> int:
    """RSS growth (KiB) of a fresh process declaring and filling the publishers."""
    out = subprocess.run([sys.executable, "-m", "bench.bench_recovery", "--child", str(cache), str(publishers),
                          str(payload)], capture_output=True, text=True, check=True, timeout=120)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    return got["after_kib"] - got["before_kib"]


def put_times(payload: int, blocks: int = 6, per_block: int = 3000) -> dict[str, float]:
    """Median put time (us) with the cache and without, in alternating blocks."""
    times: dict[str, list[float]] = {"advanced": [], "plain": []}
    buses = {"advanced": isolated_bus(CACHE_SAMPLES), "plain": isolated_bus(0)}
    try:
        pubs = {name: bus.publisher(KEY) for name, bus in buses.items()}
        data = bytes(payload)
        for _ in range(blocks):
            for name, pub in pubs.items():
                for _ in range(per_block):
                    t0 = time.perf_counter_ns()
                    pub.put(data)
                    times[name].append((time.perf_counter_ns() - t0) / 1e3)
    finally:
        for bus in buses.values():
            bus.close()
    return {name: statistics.median(v) for name, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_recovery", description=__doc__.splitlines()[0])
    parser.add_argument("--publishers", type=int, default=10)
    parser.add_argument("--payload", type=int, default=256, metavar="BYTES")
    parser.add_argument("--caches", type=int, nargs="+", default=[64, CACHE_SAMPLES, 2048], metavar="N")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", type=int, nargs=3, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child_memory(*args.child)))
        return 0
    for cache in sorted({c for c in args.caches if c > 0} | {CACHE_SAMPLES}):
        print(f"bound: {json.dumps(check_bound(cache))}", flush=True)
    plain = statistics.median(memory(0, args.publishers, args.payload) for _ in range(args.repeats))
    print(f"memory: {args.publishers} plain publishers, {args.payload} B payloads: +{plain} KiB", flush=True)
    for cache in sorted(c for c in args.caches if c > 0):
        grown = statistics.median(memory(cache, args.publishers, args.payload) for _ in range(args.repeats))
        extra = grown - plain
        print(f"memory: cache {cache} (shipped {CACHE_SAMPLES}): +{grown} KiB, {extra} KiB over plain = "
              f"{extra / args.publishers:.0f} KiB per publisher, {extra * 1024 / (args.publishers * cache):.0f} B "
              f"per cached {args.payload} B sample", flush=True)
    put = put_times(args.payload)
    print(f"put of {args.payload} B (median, no subscriber): advanced {put['advanced']:.2f} us, plain "
          f"{put['plain']:.2f} us", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
