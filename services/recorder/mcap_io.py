"""Record bus traffic to MCAP and read it back.

One MCAP channel per key expression, ``message_encoding="msgpack"`` (the payload bytes exactly as they
travelled, see :mod:`common.messages`), no schema record (msgpack is self-describing), chunks
compressed with zstd (or lz4), CRCs on chunks and on the whole data section.

``log_time_ns`` is the recorder's receive time; ``publish_time_ns`` defaults to it (the source stamp
lives inside the payload). :func:`read_mcap` yields messages in the order they were written.

A file the recorder never closed (crash, kill -9) has no footer: :func:`read_mcap` raises
RecordingError saying so, unless ``allow_truncated=True``, which yields every message of the
complete chunks and stops at the cut. Garbage or corrupted files raise RecordingError.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.errors import RecordingError

log = logging.getLogger("softsmith.recorder")

MESSAGE_ENCODING = "msgpack"
PROFILE = "softsmith"
_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_UINT64_MAX = 2**64 - 1
# what a corrupted file can make the mcap reader and its decompressors raise
_READ_ERRORS = (McapError, struct.error, ValueError, KeyError, IndexError, RuntimeError, zstandard.ZstdError)


class McapRecorder:
    """Write ``(key, payload, log_time_ns)`` to an MCAP file, one channel per key expression.

    ``compression``: "zstd" (default), "lz4" or "none". ``chunk_size_bytes``: a chunk is compressed
    and written once it holds this much; a crash loses at most the open chunk.
    """

    def __init__(self, path: str | Path, *, compression: str = "zstd", chunk_size_bytes: int = 256 * 1024):
        if compression not in _COMPRESSIONS:
            raise RecordingError(f"compression {compression!r} not in {sorted(_COMPRESSIONS)}")
        if not chunk_size_bytes > 0:
            raise RecordingError(f"chunk_size_bytes must be > 0, got {chunk_size_bytes}")
        self.path = Path(path)
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages_written = 0
        try:
            self._file: IO[bytes] | None = self.path.open("wb")
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size_bytes,
                compression=_COMPRESSIONS[compression],
                enable_crcs=True,
                enable_data_crcs=True,
            )
            self._writer.start(profile=PROFILE, library="softsmith")
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc

    @property
    def keys(self) -> list[str]:
        """Key expressions recorded so far, in order of first appearance."""
        return list(self._channels)

    def write(
        self, key: str, payload: bytes, log_time_ns: int, *, publish_time_ns: int | None = None
    ) -> None:
        """Append one message on ``key`` (its channel is created on first use)."""
        if self._file is None:
            raise RecordingError(f"{self.path}: write after close")
        if not isinstance(key, str) or not key:
            raise RecordingError(f"key must be a non-empty string, got {key!r}")
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise RecordingError(f"payload on {key} must be bytes, got {type(payload).__name__}")
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        for name, t in (("log_time_ns", log_time_ns), ("publish_time_ns", publish)):
            if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= _UINT64_MAX:
                raise RecordingError(f"{name} must be an integer in [0, 2^64), got {t!r}")
        try:
            channel_id = self._channels.get(key)
            if channel_id is None:
                channel_id = self._writer.register_channel(
                    topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0
                )
                self._channels[key] = channel_id
                self._sequence[channel_id] = 0
            seq = self._sequence[channel_id]
            self._sequence[channel_id] = (seq + 1) % 2**32  # MCAP sequence is uint32
            self._writer.add_message(
                channel_id=channel_id,
                log_time=log_time_ns,
                data=bytes(payload),
                publish_time=publish,
                sequence=seq,
            )
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed: {exc}") from exc
        self.messages_written += 1

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._file is None:
            return
        try:
            self._writer.finish()
        except OSError as exc:
            raise RecordingError(f"{self.path}: finishing the recording failed: {exc}") from exc
        finally:
            self._file.close()
            self._file = None

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_mcap(path: str | Path, *, allow_truncated: bool = False) -> Iterator[tuple[str, int, bytes]]:
    """``(key, log_time_ns, payload)`` of every message in ``path``, in file (= write) order.

    The file is checked before the first message is yielded (exists, MCAP magic at both ends), so a
    non-MCAP or unclosed file fails at the call; corruption found later fails during iteration. Both
    raise RecordingError.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(len(_MAGIC))
            fh.seek(max(0, size - len(_MAGIC)))
            tail = fh.read(len(_MAGIC))
    except OSError as exc:
        raise RecordingError(f"cannot read recording {path}: {exc}") from exc
    if head != _MAGIC:
        raise RecordingError(f"{path} is not an MCAP file ({size} bytes, no MCAP magic at the start)")
    if tail != _MAGIC or size < 2 * len(_MAGIC):
        if not allow_truncated:
            raise RecordingError(
                f"{path} is truncated ({size} bytes, no MCAP footer): the recorder was not closed; "
                "read_mcap(..., allow_truncated=True) reads the complete chunks"
            )
        log.warning("%s is truncated: reading up to the cut", path)
    return _iter_messages(path, allow_truncated)


def _iter_messages(path: Path, allow_truncated: bool) -> Iterator[tuple[str, int, bytes]]:
    channels: dict[int, str] = {}
    count = 0
    size = path.stat().st_size
    with path.open("rb") as fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is None:
                        raise RecordingError(f"{path}: message on unknown channel {record.channel_id}")
                    count += 1
                    yield topic, record.log_time, bytes(record.data)
        except RecordingError:
            raise
        except (EndOfFile, *_READ_ERRORS) as exc:
            # a short read shows up as EndOfFile or as a parse error on the partial record
            if fh.tell() >= size:
                if allow_truncated:
                    log.warning("%s: stopped at the cut after %d messages", path, count)
                    return
                raise RecordingError(f"{path} is truncated after {count} messages") from exc
            raise RecordingError(f"{path} is corrupted after {count} messages: {exc!r}") from exc
