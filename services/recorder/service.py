"""``softsmith recorder`` writes every message under ``softsmith/<robot>/**`` to MCAP; ``softsmith replay``
publishes a recording again.

The recorder drains a FIFO subscription from its own loop every :data:`DRAIN_PERIOD_S`, unpacks each sample
(a softsmith message as its schema describes it goes to a JSON channel with that schema, anything else is kept
raw and counted: :mod:`services.recorder.mcap_io`; no message object is built: it would cost several times
as much per sample) and writes it with a log time taken from the message itself
(:class:`LogClock`), so a recording plays back at the speed of the run it holds:

- ``stamp`` (the default in real time): ``log_time`` = the message's ``stamp_ns``, its producer's wall clock
  when it made the message (every softsmith service stamps with ``time.time_ns()``). On several machines
  their clocks must agree (NTP/PTP) for the channels to line up; ``receive`` does not need that;
- ``tick`` (the default with ``--lockstep``): ``log_time`` = the run's start + ``tick * dt``. A lockstep run
  goes as fast as the machine allows (10 s of run in ~3 s), and its stamps follow the wall clock, so only the
  tick gives the run's own time. The start is the recorder's wall clock at the first message, less that
  message's ``tick * dt``, taken again at each run's ``RunControl("start")``;
- ``receive``: the recorder's wall clock when it drained the sample (late by up to the drain period).

``publish_time`` is always the message's ``stamp_ns``. A payload that is not a message has no time of its own:
it gets the receive time (``stamp``, ``receive``) or the last log time written (``tick``).

The subscription does not wake the loop (``wake=False``): a wake-up per sample (about five a tick), with a
callback on Zenoh's receive thread, would take CPU that the lockstep chain sim -> predictor -> controller needs
on a 2-core machine (docs/architecture.md, "Concurrency"). Its status (``recorder/config`` query) reports how many
messages it wrote, per key, so the launcher can wait until everything published has been recorded before
it stops the run.

Where a message could be lost on its way here: not in the recorder's FIFO (65 536 samples, emptied every
:data:`DRAIN_PERIOD_S`; a full Zenoh FIFO would block the session's receive thread,
not drop), but in a sender's transmission queue - the publisher's, or the router's towards the recorder -
which drops a sample (``CongestionControl.DROP``) when it has no free batch for 1 ms. ``softsmith up``
runs every process with 16 batches per priority instead of Zenoh's 2 for that reason
(``deploy.stack.TX_QUEUE_BATCHES``; docs/lab-deployment.md has the measurements).

Recovery: the subscription is a recovering one (``Bus.queue(..., recover=True)``: on Zenoh an advanced
subscriber). A router restart or a link that went down for a moment holds the later samples back while the
missing ones are fetched from their publishers' caches, so the recording has no hole; what a cache no longer
held is counted per key with the ticks it falls between (:class:`RecoveryLedger`), in the status
(``recovery``) and, when the recorder closes, in the recording itself (the MCAP metadata record
``softsmith.recording``).

A disk that fails under the recording (full, read-only, gone) or an output that cannot be created stops the
writing, not the recorder: it says so once (a warning naming the file and the error), counts per key what it
received and could not write (``unwritten`` in the status; ``write_error`` the error), and goes on answering its
status, so the run's control, which never waits for the recorder, goes on too.

Replay publishes the messages in order on their own key expressions, paced by
their log times divided by ``--speed`` (0 = as fast as possible); it reads recordings of either kind (JSON
channels, or the msgpack channels of the older format).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import Bus, Received
from common.errors import ConfigError, RecordingError
from common.messages import MessageRejected, decode_any
from common.service import Service, add_service_arguments, bus_config_from_args, serve_args, stop_signals
from common.topics import Topics
from services.recorder.mcap_io import McapRecorder, json_form, read_mcap

log = logging.getLogger("softsmith.recorder")

#: how often the loop empties the FIFO and writes (s): the resolution of the ``receive`` log time
DRAIN_PERIOD_S = 0.005
#: where a recording's log times come from (module docstring)
LOG_TIMES = ("stamp", "tick", "receive")


class LogClock:
    """The MCAP log time of each recorded message (module docstring): ``mode`` in :data:`LOG_TIMES`, ``dt_s``
    the tick period (``tick`` mode)."""

    def __init__(self, mode: str, dt_s: float = 0.02) -> None:
        if mode not in LOG_TIMES:
            raise ConfigError(f"log time {mode!r} unknown; valid: {', '.join(LOG_TIMES)}")
        if not (isinstance(dt_s, int | float) and 0 < dt_s < float("inf")):
            raise ConfigError(f"dt_s must be a positive number, got {dt_s!r}")
        self.mode = mode
        self.dt_ns = round(dt_s * 1e9)
        self._start_ns: int | None = None  # tick mode: the wall time of tick 0 of this run
        self._last_ns = 0

    def log_time_ns(self, wire: dict[str, Any] | None, receive_ns: int) -> int:
        """The log time of a message (its msgpack map ``wire``; None: not a message) received at ``receive_ns``."""
        if wire is None:
            t = self._last_ns if self.mode == "tick" and self._start_ns is not None else receive_ns
        elif self.mode == "stamp":
            t = wire["stamp_ns"]
        elif self.mode == "receive":
            t = receive_ns
        else:
            tick = wire["tick"]
            if self._start_ns is None or (wire["type"] == "RunControl" and wire.get("command") == "start"):
                self._start_ns = max(0, receive_ns - tick * self.dt_ns)
            t = self._start_ns + tick * self.dt_ns
        self._last_ns = t
        return t


#: the name of the recording's metadata record of what was recovered and missed
RECORDING_METADATA = "softsmith.recording"
#: the most gaps the status lists one by one (all are counted)
MAX_GAPS_LISTED = 100


@dataclass
class RecoveryLedger:
    """What the recovering subscription brought back and what it could not, per key: ``recovered`` samples
    that came from a publisher's cache, ``unrecovered`` samples that never came, and each gap with the ticks
    it falls between (``after_tick``: the tick of the publisher's sample before it, ``before_tick``: the one
    after; its ticks are those in between, for a stream with one sample a tick)."""

    recovered: Counter[str] = field(default_factory=Counter)
    unrecovered: Counter[str] = field(default_factory=Counter)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    gap_count: int = 0
    _last_tick: dict[str, int] = field(default_factory=dict)  # publisher -> tick of its newest sample

    def note(self, item: Received, tick: int | None) -> None:
        """One sample delivered, with its tick (None: not a message)."""
        if item.recovered:
            self.recovered[item.key] += 1
        if item.missed_before:
            self.unrecovered[item.key] += item.missed_before
            self.gap_count += 1
            if len(self.gaps) < MAX_GAPS_LISTED:
                self.gaps.append({"key": item.key, "samples": item.missed_before,
                                  "after_tick": self._last_tick.get(item.source), "before_tick": tick})
        if item.source and tick is not None:
            self._last_tick[item.source] = tick

    def as_dict(self) -> dict[str, Any]:
        return {"recovered": dict(self.recovered), "unrecovered": dict(self.unrecovered),
                "gaps": list(self.gaps), "gap_count": self.gap_count}


def _why_not(payload: bytes) -> str:
    """What the decoder says of a payload the recorder keeps raw (for its one log line per key)."""
    try:
        decode_any(payload)
    except MessageRejected as exc:
        return f"{exc.reason}: {exc}"
    return "a valid message, packed another way than softsmith's encoder packs it"


class RecorderService(Service):
    name = "recorder"

    def __init__(self, bus: Bus, path: str | Path, *, topics: Topics, log_time: str = "stamp",
                 dt_s: float = 0.02) -> None:
        self.clock = LogClock(log_time, dt_s)
        self.path = Path(path)
        self.per_key: Counter[str] = Counter()
        self.recovery = RecoveryLedger()
        #: messages received and not on disk (the writer's, plus every one when there is no file at all)
        self._no_file: Counter[str] = Counter()
        self._open_error = ""
        self._said_write_error = False
        self._warned_raw: set[str] = set()
        self._writer: McapRecorder | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = McapRecorder(self.path)
        except (OSError, RecordingError) as exc:
            self._open_error = str(exc)
            log.warning("recorder: cannot write the recording %s (%s): recording nothing; what arrives is "
                        "counted in the status", self.path, exc)
        self._queue = bus.queue(topics.all(), 65536, wake=False, recover=True)

    def poll(self, now_s: float) -> bool:
        items = self._queue.drain_received()
        receive_ns = time.time_ns()
        for item in items:
            key, payload = item.key, item.payload
            form = json_form(payload)
            wire = form[0] if form is not None else None
            if wire is None and key not in self._warned_raw:  # one line per key; the status counts them all
                self._warned_raw.add(key)
                log.warning("recorder: a payload on %s is not a softsmith message as its schema describes it, or "
                            "not canonically packed (%s): recorded raw, without a schema; further ones on this key "
                            "are only counted", key, _why_not(payload))
            self.recovery.note(item, wire["tick"] if wire is not None else None)
            self.per_key[key] += 1
            if self._writer is None:
                self._no_file[key] += 1
                continue
            stamp_ns = wire["stamp_ns"] if wire is not None else receive_ns
            self._writer.write(key, payload, self.clock.log_time_ns(wire, receive_ns), publish_time_ns=stamp_ns,
                               form=form)
            if self._writer.write_error and not self._said_write_error:
                self._said_write_error = True
                log.warning("recorder: writing %s failed (%s) at message %d (%s tick %s): the recording ends "
                            "there; what arrives from now on is counted in the status, not written", self.path,
                            self._writer.write_error, sum(self.per_key.values()), key,
                            wire["tick"] if wire is not None else "-")
        return bool(items)

    @property
    def unwritten(self) -> Counter[str]:
        """Messages received and not on disk, per key."""
        return self._no_file + (self._writer.unwritten if self._writer is not None else Counter())

    @property
    def write_error(self) -> str:
        """Why the recording is not (all) on disk ("" when it is)."""
        return self._open_error or (self._writer.write_error if self._writer is not None else "")

    def idle_wait_s(self, now_s: float) -> float:
        """Idle sleep (``common.service.serve``): one drain period (nothing wakes this loop early)."""
        return DRAIN_PERIOD_S

    def status(self) -> dict[str, Any]:
        """``messages`` / ``per_key``: received (written unless ``unwritten`` says otherwise), ``recovery``: the
        :class:`RecoveryLedger`, ``write_error`` / ``unwritten``: what a failing disk cost."""
        return {
            "service": self.name,
            "path": str(self.path),
            "messages": sum(self.per_key.values()),
            "per_key": dict(self.per_key),
            "raw": dict(self._writer.raw_written) if self._writer is not None else {},
            "log_time": self.clock.mode,
            "dropped": int(getattr(self._queue, "dropped", 0)),
            "recovery": self.recovery.as_dict(),
            "write_error": self.write_error,
            "unwritten": dict(self.unwritten),
        }

    def close(self) -> None:
        # drain what is still queued, then the account of the recovery, then the summary
        self.poll(time.monotonic())
        if self._writer is None:
            return
        if not self._writer.write_error:
            ledger = self.recovery.as_dict()
            self._writer.add_metadata(RECORDING_METADATA, {k: json.dumps(v) for k, v in ledger.items()})
        self._writer.close()
        if self._writer.write_error and not self._said_write_error:
            self._said_write_error = True
            log.warning("recorder: finishing %s failed (%s): the file ends without its footer", self.path,
                        self._writer.write_error)


def add_recorder_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="where to write the recording")
    parser.add_argument("--log-time", choices=LOG_TIMES, default=None,
                        help="MCAP log time: the messages' stamp_ns (default in real time), the run's start + "
                        "tick * dt (default with --lockstep: plays back at the run's speed), or the receive time")
    parser.add_argument("--dt", type=float, default=0.02, metavar="S",
                        help="tick period for --log-time tick, s (default 0.02)")


def recorder(args: argparse.Namespace) -> int:
    topics = Topics(args.robot)
    log_time = args.log_time or ("tick" if args.lockstep else "stamp")
    clock = LogClock(log_time, args.dt)  # a bad --dt fails here, before the bus is opened
    return serve_args(args, lambda bus: RecorderService(bus, args.out, topics=topics, log_time=clock.mode,
                                                        dt_s=args.dt))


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
    parser.add_argument("file", metavar="FILE.mcap", help="the recording to publish (written by softsmith recorder)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="time scale (2 = twice as fast, 0 = no pacing; default 1: the recording's own pace)")
    parser.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                        help="router endpoint(s) (repeatable; default $SOFTSMITH_ZENOH_CONNECT or "
                        "tcp/127.0.0.1:7447)")


def replay(args: argparse.Namespace) -> int:
    from common.bus import open_bus

    if not Path(args.file).exists():
        raise RecordingError(f"recording not found: {args.file}")
    with stop_signals(threading.Event()) as stop, open_bus(bus_config_from_args(args)) as bus:
        n = replay_into(bus, args.file, speed=args.speed, stop=stop)
    print(f"replayed {n} messages from {args.file}")
    return 0
