"""``softsmith recorder`` writes every message under ``softsmith/<robot>/**`` to MCAP; ``softsmith replay``
publishes a recording again.

The recorder drains a FIFO subscription from its own loop every :data:`DRAIN_PERIOD_S` and writes each
sample with the drain time as log time (so log times are late by up to that period; each message also
carries its publisher's ``stamp_ns``). The subscription does not wake the loop (``wake=False``): waking
the recorder on each of the ~5 messages per tick, with a callback per sample on Zenoh's receive thread,
took CPU that the lockstep chain sim -> predictor -> controller needs on a 2-core machine (lockstep
~300 -> ~370 ticks/s without those wake-ups while other jobs loaded both cores). Its status (``recorder/config``
query) reports how many messages it wrote, per key, so the launcher can wait until everything published
has been recorded before it stops the run.

Where a message could be lost on its way here: not in the recorder's FIFO (65 536 samples, emptied every
:data:`DRAIN_PERIOD_S`; a full Zenoh FIFO would block the session's receive thread,
not drop), but in a sender's transmission queue - the publisher's, or the router's towards the recorder -
which drops a sample (``CongestionControl.DROP``) when it has no free batch for 1 ms. ``softsmith up``
runs every process with 16 batches per priority instead of Zenoh's 2 for that reason
(``deploy.stack.TX_QUEUE_BATCHES``; docs/lab-deployment.md has the measurements).

Replay publishes the messages in order on their own key expressions, paced by
their log times divided by ``--speed`` (0 = as fast as possible).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from common.bus import Bus
from common.errors import RecordingError
from common.service import Service, add_service_arguments, bus_config_from_args, serve_args, stop_signals
from common.topics import Topics
from services.recorder.mcap_io import McapRecorder, read_mcap

log = logging.getLogger("softsmith.recorder")

#: how often the loop empties the FIFO and writes (s): the log-time resolution
DRAIN_PERIOD_S = 0.005


class RecorderService(Service):
    name = "recorder"

    def __init__(self, bus: Bus, path: str | Path, *, topics: Topics) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = McapRecorder(self.path)
        self._queue = bus.queue(topics.all(), 65536, wake=False)
        self.per_key: Counter[str] = Counter()

    def poll(self, now_s: float) -> bool:
        items = self._queue.drain()
        stamp = time.time_ns()
        for key, payload in items:
            self._writer.write(key, payload, stamp)
            self.per_key[key] += 1
        return bool(items)

    def idle_wait_s(self, now_s: float) -> float:
        """Idle sleep (``common.service.serve``): one drain period (nothing wakes this loop early)."""
        return DRAIN_PERIOD_S

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "path": str(self.path),
            "messages": sum(self.per_key.values()),
            "per_key": dict(self.per_key),
            "dropped": int(getattr(self._queue, "dropped", 0)),
        }

    def close(self) -> None:
        # drain what is still queued, then write the summary
        self.poll(time.monotonic())
        self._writer.close()


def add_recorder_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="where to write the recording")


def recorder(args: argparse.Namespace) -> int:
    topics = Topics(args.robot)
    return serve_args(args, lambda bus: RecorderService(bus, args.out, topics=topics))


def replay_into(bus: Bus, path: str | Path, *, speed: float = 1.0, stop: threading.Event | None = None) -> int:
    """Publish every message of the recording on its key; returns how many were published."""
    stop = stop or threading.Event()
    publishers: dict[str, Any] = {}
    first_log = None
    start = time.monotonic()
    count = 0
    for key, log_time_ns, payload in read_mcap(path):
        if stop.is_set():
            break
        if speed > 0:
            first_log = log_time_ns if first_log is None else first_log
            due = start + (log_time_ns - first_log) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pub = publishers.get(key)
        if pub is None:
            pub = publishers[key] = bus.publisher(key)
        pub.put(payload)
        count += 1
    return count


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap")
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast, 0 = no pacing)")
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT")


def replay(args: argparse.Namespace) -> int:
    from common.bus import open_bus

    if not Path(args.file).exists():
        raise RecordingError(f"recording not found: {args.file}")
    with stop_signals(threading.Event()) as stop, open_bus(bus_config_from_args(args)) as bus:
        n = replay_into(bus, args.file, speed=args.speed, stop=stop)
    print(f"replayed {n} messages from {args.file}")
    return 0
