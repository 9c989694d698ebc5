"""Resident memory of the viewer's logging, paced like a live run (not part of ``python -m bench``: it takes
minutes of real time).

    python -m bench.viz_memory --source pure --footer --minutes 6        # pure rerun, footer on
    python -m bench.viz_memory --source runlogger --minutes 6            # RunLogger, as the service logs

``pure`` logs 30 scalar and 4 two-point line-strip entities per tick with ``set_time`` (no softsmith code:
a minimal reproduction of what the SDK does with such a stream); ``runlogger`` replays a recorded run's
messages (``--mcap``, ticks shifted so they keep increasing) through :class:`~services.viz.logging.RunLogger`.
Both go to a ``FileSink`` at ``--rate`` ticks/s (50 = real time: the micro-batcher then cuts the chunks a
live service cuts). Prints VmRSS every simulated minute and the growth per minute from the first minute on.

Measured (2-core VM, rerun-sdk 0.41.0, 50 ticks/s, default batcher): with the footer the RSS grows
7.8 MB/min (pure) and 8.8 MB/min (runlogger) - the footer's chunk manifest, kept until the file is
closed (the RSS drops by about as much at ``disconnect``); without it the growth stops after the
second minute (pure 155.2 -> 154.9 MB, runlogger 172.6 -> 172.8 MB from minute 2 to 4).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr

ROOT = Path(__file__).resolve().parents[1]
TICKS_PER_MIN = 3000  # at dt = 0.02 s


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def pure_ticks(rec: rr.RecordingStream):
    """Per tick: 30 scalars, 4 line strips (the shape of the viewer's stream, without softsmith)."""
    scalars = [f"s/{i}" for i in range(30)]
    strips = [f"l/{i}" for i in range(4)]
    rng = np.random.default_rng(0)

    def log(k: int) -> None:
        rec.set_time("tick", sequence=k)
        rec.set_time("time", duration=k * 0.02)
        for path in scalars:
            rec.log(path, rr.Scalars(float(np.sin(k * 0.01))))
        for path in strips:
            rec.log(path, rr.LineStrips3D([rng.random((2, 3))], radii=rr.Radius.ui_points(1.5)))

    return log


def runlogger_ticks(rec: rr.RecordingStream, mcap: Path):
    from common.messages import RunControl, decode_any
    from common.topics import Topics
    from services.recorder.mcap_io import read_mcap
    from services.viz.logging import RunLogger

    kinds = {key: name for name, key in Topics("sim0").streams().items()}
    by_tick: dict[int, list] = defaultdict(list)
    for key, _t, payload in read_mcap(mcap):
        m = decode_any(payload)
        if not isinstance(m, RunControl):
            by_tick[m.tick].append((kinds.get(key, ""), m))
    period = max(by_tick) + 1
    logger = RunLogger(rec)

    def log(k: int) -> None:
        for kind, m in by_tick.get(k % period, ()):
            logger.log(kind, dataclasses.replace(m, tick=k))

    return log


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.viz_memory", description=__doc__.splitlines()[0])
    parser.add_argument("--source", choices=("pure", "runlogger"), default="pure")
    parser.add_argument("--mcap", type=Path, default=None, help="runlogger: a run.mcap (default: the newest in runs/)")
    parser.add_argument("--footer", action="store_true", help="FileSink(write_footer=True), rerun's default")
    parser.add_argument("--minutes", type=float, default=6.0, help="simulated minutes (at 50 ticks/s)")
    parser.add_argument("--rate", type=float, default=50.0, help="ticks per second of wall time (50 = real time)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/viz_memory.rrd"))
    args = parser.parse_args(argv)
    rec = rr.RecordingStream("viz-memory")
    rec.set_sinks(rr.FileSink(args.out, write_footer=args.footer))
    if args.source == "pure":
        log = pure_ticks(rec)
    else:
        mcap = args.mcap or max((ROOT / "runs").glob("*/run.mcap"), key=os.path.getmtime)
        log = runlogger_ticks(rec, mcap)
    n = int(args.minutes * TICKS_PER_MIN)
    samples = []
    t0 = time.monotonic()
    print(f"{args.source}, footer {args.footer}, {args.rate:g} ticks/s: start {rss_mb():.1f} MB", flush=True)
    for k in range(n):
        log(k)
        if args.rate > 0:
            delay = t0 + (k + 1) / args.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if (k + 1) % TICKS_PER_MIN == 0:
            samples.append(rss_mb())
            print(f"minute {len(samples)}: {samples[-1]:.1f} MB, file {args.out.stat().st_size / 2**20:.1f} MB",
                  flush=True)
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    if len(samples) >= 2:
        print(f"growth from minute 1: {(samples[-1] - samples[0]) / (len(samples) - 1):+.2f} MB/min; "
              f"after disconnect {rss_mb():.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
