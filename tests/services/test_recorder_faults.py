"""The recorder against what it cannot help: samples that never came (its account of the recovery, per key with
the ticks of each gap) and a disk that stops taking the recording (full, read-only) - it says so once, counts
what it could not write, and goes on.

Oracles: the scripted deliveries (which samples came from a cache, which were missed before which); for the
disk, what the file holds afterwards (read back to where it was cut) against what was published, in order, and
the counts the status gives against that difference. The disks are real: a tmpfs of a few hundred KiB that
fills, and one mounted read-only (root and ``mount`` needed; skipped with the reason otherwise).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter

import numpy as np
from mounts import tmpfs

from common import messages as m
from common.bus import MemoryBus, MemoryHub, Received
from common.bus.interface import Queue
from common.topics import Topics
from services.recorder.mcap_io import read_mcap, read_mcap_metadata
from services.recorder.service import RECORDING_METADATA, RecorderService

T = Topics("rfault")
RNG = np.random.default_rng(11)


class ScriptedQueue(Queue):
    """A queue that hands out a script of :class:`Received` items, a batch per drain."""

    def __init__(self, key: str, batches: list[list[Received]]) -> None:
        self.key = key
        self.capacity = 1 << 16
        self.batches = list(batches)

    def drain(self):
        return [(r.key, r.payload) for r in self.drain_received()]

    def drain_received(self):
        return self.batches.pop(0) if self.batches else []

    def close(self) -> None:
        pass


class ScriptedBus(MemoryBus):
    def __init__(self, batches: list[list[Received]]) -> None:
        super().__init__(MemoryHub())
        self.batches = batches
        self.recover_asked: bool | None = None

    def queue(self, key, capacity, *, wake=True, recover=False):
        self.recover_asked = recover
        return ScriptedQueue(key, self.batches)


def pose(k: int) -> bytes:
    return m.encode(m.Pose.from_vector(k, 1_700_000_000_000_000_000 + k * 20_000_000, RNG.normal(size=6) * 0.01))


def command(k: int) -> bytes:
    return m.encode(m.ServoCommand(k, 1_700_000_000_000_000_000 + k * 20_000_000, goal_rad=RNG.normal(size=6)))


def test_the_recorder_accounts_for_what_was_recovered_and_what_was_missed(tmp_path):
    """Poses 0-39 from one tracker, commands 0-39 from one controller. Ticks 10-19 of the poses came back from
    the cache; of the commands, 12-17 never came (6 missed before tick 18) and 30-31 neither (2 before 32)."""
    poses = [Received(T.pose, pose(k), "trk/1", recovered=10 <= k < 20) for k in range(40)]
    commands = [Received(T.servo_command, command(k), "ctl/1", missed_before={18: 6, 32: 2}.get(k, 0))
                for k in range(40) if not (12 <= k < 18 or 30 <= k < 32)]
    delivered = poses[:20] + commands[:20] + poses[20:] + commands[20:]
    bus = ScriptedBus([delivered[:25], delivered[25:]])
    path = tmp_path / "run.mcap"
    rec = RecorderService(bus, path, topics=T)
    assert bus.recover_asked is True  # the recorder asks for a recovering subscription
    while rec.poll(time.monotonic()):
        pass
    status = rec.status()
    assert status["recovery"] == {
        "recovered": {T.pose: 10}, "unrecovered": {T.servo_command: 8}, "gap_count": 2,
        "gaps": [{"key": T.servo_command, "samples": 6, "after_tick": 11, "before_tick": 18},
                 {"key": T.servo_command, "samples": 2, "after_tick": 29, "before_tick": 32}]}
    assert status["messages"] == len(delivered) and status["unwritten"] == {} and status["write_error"] == ""
    rec.close()
    assert [(k, p) for k, _t, p in read_mcap(path)] == [(r.key, r.payload) for r in delivered]
    meta = read_mcap_metadata(path)[RECORDING_METADATA]
    assert {k: json.loads(v) for k, v in meta.items()} == status["recovery"]


# --- disks that fail -------------------------------------------------------------------------------


def publish_run(bus_pub, ticks: range, rec: RecorderService) -> list[tuple[str, bytes]]:
    """Poses and commands of ``ticks`` on the bus, the recorder passing after each tick; what was sent."""
    pose_pub, command_pub = bus_pub.publisher(T.pose), bus_pub.publisher(T.servo_command, express=True)
    sent = []
    for k in ticks:
        for pub, payload in ((pose_pub, pose(k)), (command_pub, command(k))):
            pub.put(payload)
            sent.append((pub.key, payload))
        rec.poll(time.monotonic())
    return sent


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "softsmith.recorder" and r.levelno >= logging.WARNING]


def test_a_disk_that_fills_ends_the_recording_once_and_the_rest_is_counted(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="softsmith.recorder")
    with tmpfs(tmp_path / "disk", "size=256k") as disk:
        hub = MemoryHub()
        rec = RecorderService(MemoryBus(hub), disk / "run.mcap", topics=T)
        sent = publish_run(MemoryBus(hub), range(3000), rec)  # ~1.5 MB of messages for 256 KiB
        status = rec.status()
        assert "No space left on device" in status["write_error"]
        assert status["messages"] == len(sent)  # every message was still received ...
        still = publish_run(MemoryBus(hub), range(3000, 3010), rec)  # ... and still is: the recorder goes on
        assert rec.status()["messages"] == len(sent) + len(still)
        rec.close()
        status = rec.status()
        kept = [(k, p) for k, _t, p in read_mcap(disk / "run.mcap", allow_truncated=True)]
        everything = sent + still
        assert 0 < len(kept) < len(everything) and kept == everything[:len(kept)]  # the file: a prefix, intact
        lost = Counter(k for k, _ in everything[len(kept):])
        assert status["unwritten"] == dict(lost)  # counted per key: exactly what is not in the file
    said = [w for w in warnings_of(caplog) if "failed" in w]
    assert len(said) == 1 and "run.mcap" in said[0] and "No space left on device" in said[0]


def test_an_output_that_cannot_be_written_is_said_once_and_everything_is_counted(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="softsmith.recorder")
    with tmpfs(tmp_path / "ro", "ro,size=64k") as disk:
        hub = MemoryHub()
        rec = RecorderService(MemoryBus(hub), disk / "run.mcap", topics=T)
        sent = publish_run(MemoryBus(hub), range(50), rec)
        rec.close()
        status = rec.status()
        assert "Read-only file system" in status["write_error"]
        assert status["messages"] == len(sent) == 100
        assert status["unwritten"] == {T.pose: 50, T.servo_command: 50}
        assert not (disk / "run.mcap").exists()
    said = warnings_of(caplog)
    assert len(said) == 1 and "cannot write the recording" in said[0] and "Read-only file system" in said[0]
