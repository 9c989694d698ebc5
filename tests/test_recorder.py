"""MCAP record/read: exact round trip (oracle: the mcap library's own indexed reader), truncation, garbage."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from common import messages as m
from common.errors import RecordingError
from common.topics import Topics
from services.recorder.mcap_io import McapRecorder, read_mcap

T = Topics()
RNG = np.random.default_rng(7)


def _traffic(n: int = 3000) -> list[tuple[str, int, bytes]]:
    """n messages over 5 keys: real encoded messages plus arbitrary bytes, non-decreasing log times."""
    out: list[tuple[str, int, bytes]] = []
    t_ns = 1_700_000_000_000_000_000
    for k in range(n):
        kind = k % 5
        if kind == 0:
            key, payload = T.pose, m.encode(m.Pose.from_vector(k, t_ns, RNG.normal(size=6) * 0.1))
        elif kind == 1:
            key, payload = T.servo_command, m.encode(m.ServoCommand(k, t_ns, goal_rad=RNG.normal(size=6)))
        elif kind == 2:
            key, payload = T.correction, m.encode(m.Correction(k, t_ns, delta_pose=RNG.normal(size=6),
                                                               variance=np.ones(6), healthy=True))
        elif kind == 3:
            key, payload = T.arm_shape, m.encode(m.ArmShape(k, t_ns, points_m=RNG.normal(size=(1 + k % 30, 3))))
        else:
            key, payload = T.alive("viz"), RNG.bytes(int(RNG.integers(0, 300)))  # any bytes, even empty
        out.append((key, t_ns, payload))
        t_ns += int(RNG.integers(0, 3)) * 1_000_000  # repeated timestamps included
    return out


TRAFFIC = _traffic()


def _record(path, traffic=TRAFFIC, **kwargs) -> None:
    with McapRecorder(path, **kwargs) as rec:
        for key, t, payload in traffic:
            rec.write(key, payload, t)
        assert rec.messages_written == len(traffic)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip_of_3000_messages_is_exact(tmp_path, compression):
    path = tmp_path / "run.mcap"
    _record(path, compression=compression, chunk_size_bytes=32 * 1024)
    assert list(read_mcap(path)) == TRAFFIC


def test_file_layout_seen_by_the_mcap_library(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path)
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == sorted({k for k, _, _ in TRAFFIC})  # one channel per key
        assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert summary.statistics.message_count == len(TRAFFIC)
        assert reader.get_header().profile == "softsmith"
        # the library's indexed reader gives the same messages (in log-time order)
        theirs = [
            (c.topic, msg.log_time, msg.data) for _, c, msg in reader.iter_messages(log_time_order=False)
        ]
    assert sorted(theirs, key=lambda x: x[1]) == sorted(TRAFFIC, key=lambda x: x[1])
    # per-channel sequence numbers count up from 0
    with path.open("rb") as fh:
        seqs: dict[str, list[int]] = {}
        for _, c, msg in make_reader(fh).iter_messages(log_time_order=False):
            seqs.setdefault(c.topic, []).append(msg.sequence)
    assert all(s == list(range(len(s))) for s in seqs.values())


def test_recorded_messages_decode(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, TRAFFIC[:50])
    types = T.message_types()
    for key, _, payload in read_mcap(path):
        if key in types:
            assert isinstance(m.decode(payload, types[key]), types[key])


def _messages_in_complete_chunks(data: bytes, cut: float) -> int:
    summary = make_reader(io.BytesIO(data)).get_summary()
    count = 0
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.chunk_start_offset + ci.chunk_length > int(cut):
            break
        stream = io.BytesIO(data)
        stream.seek(ci.chunk_start_offset + 1 + 8)  # skip the record's opcode and length
        chunk = Chunk.read(ReadDataStream(stream))
        count += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
    return count


@pytest.mark.parametrize("keep", [0.999, 0.75, 0.5, 0.1])
def test_truncated_file_raises_and_can_be_salvaged(tmp_path, keep):
    path = tmp_path / "run.mcap"
    _record(path, chunk_size_bytes=16 * 1024)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(RecordingError, match="truncated"):
        read_mcap(cut)
    salvaged = list(read_mcap(cut, allow_truncated=True))
    assert salvaged == TRAFFIC[: len(salvaged)]  # a clean prefix: complete chunks only
    # exactly the messages of the chunks that end before the cut, counted with the mcap library
    assert len(salvaged) == _messages_in_complete_chunks(data, len(data) * keep)
    if keep > 0.99:
        assert len(salvaged) == len(TRAFFIC)  # only the summary section was cut


def test_recorder_that_never_closed(tmp_path):
    """A killed recorder leaves chunks without a footer; the complete chunks are readable."""
    path = tmp_path / "crash.mcap"
    rec = McapRecorder(path, chunk_size_bytes=8 * 1024)
    for key, t, payload in TRAFFIC[:1000]:
        rec.write(key, payload, t)
    rec._file.flush()  # what the OS holds when the process dies; no finish()
    with pytest.raises(RecordingError, match="not closed"):
        read_mcap(path)
    salvaged = list(read_mcap(path, allow_truncated=True))
    assert 0 < len(salvaged) < 1000 and salvaged == TRAFFIC[: len(salvaged)]
    rec.close()
    assert list(read_mcap(path)) == TRAFFIC[:1000]


@pytest.mark.parametrize(
    "content",
    [b"", b"\x89MCAP0\r\n", b"not an mcap file at all", bytes(range(256)) * 10],
    ids=["empty", "magic-only", "text", "binary"],
)
def test_garbage_files_raise(tmp_path, content):
    path = tmp_path / "junk.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError):
        list(read_mcap(path))


def test_garbage_between_valid_magics_raises(tmp_path):
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + RNG.bytes(4000) + b"\x89MCAP0\r\n")
    with pytest.raises(RecordingError):
        list(read_mcap(path))


def test_corrupted_bytes_raise_or_change_nothing(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, TRAFFIC[:600], chunk_size_bytes=4 * 1024)
    data = path.read_bytes()
    raised = 0
    for pos in np.linspace(8, len(data) - 9, 60).astype(int):
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        path.write_bytes(bytes(bad))
        try:
            got = list(read_mcap(path))
        except RecordingError:
            raised += 1
            continue
        assert got == TRAFFIC[:600]  # never silently different data (chunk and data CRCs)
    assert raised >= 30


def test_missing_file_and_bad_arguments(tmp_path):
    with pytest.raises(RecordingError, match="cannot read"):
        read_mcap(tmp_path / "nope.mcap")
    with pytest.raises(RecordingError, match="cannot create"):
        McapRecorder(tmp_path / "no-such-dir" / "x.mcap")
    with pytest.raises(RecordingError, match="compression"):
        McapRecorder(tmp_path / "x.mcap", compression="gzip")
    rec = McapRecorder(tmp_path / "x.mcap")
    for args in (
        (T.pose, "text", 0),
        ("", b"x", 0),
        (T.pose, b"x", -1),
        (T.pose, b"x", 1.5),
        (T.pose, b"x", 2**64),
    ):
        with pytest.raises(RecordingError):
            rec.write(*args)
    rec.write(T.pose, b"x", 5)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecordingError, match="after close"):
        rec.write(T.pose, b"y", 6)
    assert list(read_mcap(tmp_path / "x.mcap")) == [(T.pose, 5, b"x")]
