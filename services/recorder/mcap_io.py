"""Record bus traffic to MCAP and read it back.

Channels and encodings. A payload that is a softsmith message as the JSON Schema of its type describes it
(:func:`services.recorder.schemas.conforms`: keys, types, shapes; not the decoder's value ranges) and packed
canonically is written as JSON on a channel with ``message_encoding="json"`` and that schema (``softsmith.Pose``,
..., schema encoding ``jsonschema``), which is what Foxglove and other MCAP tools decode. Anything else that
travelled on the bus (junk a fault test sent, a message whose msgpack is not the canonical packing, which its
JSON could not give back byte for byte) is written as received on a schema-less channel of that key,
``message_encoding="application/octet-stream"``.
So a key has one channel per encoding it was seen with. Chunks are compressed with zstd (or lz4), with
CRCs on chunks and on the whole data section.

Reading: :func:`read_mcap` yields ``(key, log_time_ns, payload)`` in the order the messages were written,
``payload`` being the msgpack bytes exactly as they travelled - from a JSON channel repacked (msgpack's
packing of a map is canonical and Python's JSON floats round-trip exactly, so the writer checks that the
repacked bytes equal the payload before it picks JSON); from a ``msgpack`` channel (recordings made before
the JSON channels) or a raw one, the stored bytes.

Times: ``log_time_ns`` and ``publish_time_ns`` are what the caller gives (the recorder service: the
message's own time, see :mod:`services.recorder.service`); ``publish_time_ns`` defaults to ``log_time_ns``.

A file the recorder never closed (crash, kill -9) has no footer: :func:`read_mcap` raises
RecordingError saying so, unless ``allow_truncated=True``, which yields every message of the
complete chunks and stops at the cut. Garbage or corrupted files raise RecordingError.

A disk that fails under the writer (full, or gone read-only) does not raise: the record whose write failed is
cut off again (the file ends at the last complete record, as a killed recorder's does), nothing more is written,
and :attr:`McapRecorder.write_error` and :attr:`McapRecorder.unwritten` (per key: the messages of the chunk that
failed and every one after it) say what happened, so a recorder can report it and go on
(:class:`_GuardedFile`). A file that cannot be created at all is a RecordingError at once.

Metadata: :meth:`McapRecorder.add_metadata` writes a named record of string pairs (the recorder's account of
what it recovered and missed, ``softsmith.recording``); :func:`read_mcap_metadata` reads them back.
"""

from __future__ import annotations

import json
import logging
import os
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.errors import RecordingError
from common.messages import MESSAGE_TYPES
from services.recorder.schemas import SCHEMA_PREFIX, conforms, schema_bytes

log = logging.getLogger("softsmith.recorder")

#: the encoding of the channels of softsmith messages, and of their schemas
JSON_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
#: payloads that are not (canonical) softsmith messages, stored as received
RAW_ENCODING = "application/octet-stream"
#: what recordings made before the JSON channels declared (read as the payload bytes)
MSGPACK_ENCODING = "msgpack"
PROFILE = "softsmith"
_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_UINT64_MAX = 2**64 - 1
# what a corrupted file can make the mcap reader and its decompressors raise; MemoryError: a corrupted length
# field of a record the reader then tries to allocate (seen in a schema record, which has no CRC of its own)
_READ_ERRORS = (McapError, struct.error, ValueError, KeyError, IndexError, RuntimeError, zstandard.ZstdError,
                MemoryError)


#: ``form`` default of :meth:`McapRecorder.write`: work it out there
CLASSIFY = object()


def json_form(payload: bytes) -> tuple[dict[str, Any], bytes] | None:
    """(msgpack map, JSON text) of a payload that is a softsmith message as its schema describes it and packed
    canonically, else None.

    Why the JSON then gives the payload back byte for byte: JSON writes every value of such a map exactly
    (strings, integers, and floats as their shortest round-trip repr; a NaN or Inf has no JSON form and makes
    it None), so the JSON loads back to the same map, and msgpack's packing of that map is this payload iff the
    payload was packed canonically (``common.messages.encode`` always is). Checking the repacked map is cheaper
    than loading the JSON back, on a path taken per message."""
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException):
        return None
    tag = wire.get("type") if type(wire) is dict else None
    cls = MESSAGE_TYPES.get(tag) if type(tag) is str else None
    if cls is None or not conforms(wire, cls) or msgpack.packb(wire, use_bin_type=True) != bytes(payload):
        return None
    try:
        return wire, json.dumps(wire, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return None


class _GuardedFile:
    """The file the MCAP writer writes to: every write whole (``os.write`` until done), and the first one that
    fails (ENOSPC, EROFS, EIO ...) undone - the file is cut back to where that write began, the end of the last
    complete record, since the writer writes whole records - after which every write is dropped. ``error`` is
    the first failure (None while all is well); :attr:`offset` what the writer believes it wrote."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.error: OSError | None = None
        #: where the write that failed began: the file's end since
        self.failed_at: int | None = None
        self.offset = 0  # bytes the writer handed over (its view of the file: mcap asks for tell())
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        start = self.offset
        self.offset += len(view)
        if self.error is not None or self._fd is None:
            return len(view)
        done = 0
        try:
            while done < len(view):
                done += os.write(self._fd, view[done:])
        except OSError as exc:
            self.error, self.failed_at = exc, start
            try:
                os.ftruncate(self._fd, start)
            except OSError as cut:  # the record stays half written; a reader stops there as at a cut
                log.warning("%s: cutting off the record that failed: %s", self.path, cut)
        return len(view)

    def tell(self) -> int:
        return self.offset

    def flush(self) -> None:
        """Nothing is buffered here (every write goes to the OS at once)."""

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError as exc:
                self.error = self.error or exc
            self._fd = None


class McapRecorder:
    """Write ``(key, payload, log_time_ns)`` to an MCAP file: softsmith messages as JSON with their schema,
    anything else as received (module docstring).

    ``compression``: "zstd" (default), "lz4" or "none". ``chunk_size_bytes``: a chunk is compressed
    and written once it holds this much; a crash loses at most the open chunk. A failing disk stops the
    writing, not the caller: :attr:`write_error` (the first OSError's text, "" while all is well) and
    :attr:`unwritten` (messages not on disk, per key) say what it cost.
    """

    def __init__(self, path: str | Path, *, compression: str = "zstd", chunk_size_bytes: int = 256 * 1024):
        if compression not in _COMPRESSIONS:
            raise RecordingError(f"compression {compression!r} not in {sorted(_COMPRESSIONS)}")
        if not chunk_size_bytes > 0:
            raise RecordingError(f"chunk_size_bytes must be > 0, got {chunk_size_bytes}")
        self.path = Path(path)
        self._channels: dict[tuple[str, str], int] = {}  # (key, schema name or "") -> channel id
        self._schemas: dict[str, int] = {}  # schema name -> schema id
        self._sequence: dict[int, int] = {}
        self.messages_written = 0
        #: payloads written raw (not a softsmith message, or not canonically packed), per key
        self.raw_written: dict[str, int] = {}
        #: messages that never reached the disk (the chunk whose write failed, and every one after), per key
        self.unwritten: Counter[str] = Counter()
        self._in_chunk: Counter[str] = Counter()  # messages since the last chunk on disk, per key
        try:
            self._file: _GuardedFile | None = _GuardedFile(self.path)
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
    def write_error(self) -> str:
        """Why the disk stopped taking the recording ("" while it takes it)."""
        error = self._file.error if self._file is not None else self._closed_error
        return "" if error is None else f"{error.strerror or error} (errno {error.errno})"

    _closed_error: OSError | None = None

    def _account(self, before: int) -> None:
        """After a call of the writer that began at offset ``before`` with the disk still good: a chunk went to
        disk (everything so far is there), or the disk failed (what was not there yet never will be). A chunk
        is written first, its message indexes after it: a failure past ``before`` came after the chunk."""
        if self._file is None:
            return
        if self._file.error is not None:
            if self._file.failed_at is None or self._file.failed_at <= before:
                self.unwritten.update(self._in_chunk)
            self._in_chunk.clear()
        elif self._file.offset != before:
            self._in_chunk.clear()

    @property
    def keys(self) -> list[str]:
        """Key expressions recorded so far, in order of first appearance."""
        return list(dict.fromkeys(key for key, _ in self._channels))

    def _channel(self, key: str, type_tag: str | None) -> int:
        name = SCHEMA_PREFIX + type_tag if type_tag is not None else ""
        channel_id = self._channels.get((key, name))
        if channel_id is None:
            if type_tag is None:
                channel_id = self._writer.register_channel(topic=key, message_encoding=RAW_ENCODING, schema_id=0)
            else:
                schema_id = self._schemas.get(name)
                if schema_id is None:
                    schema_id = self._schemas[name] = self._writer.register_schema(
                        name=name, encoding=SCHEMA_ENCODING, data=schema_bytes(type_tag))
                channel_id = self._writer.register_channel(topic=key, message_encoding=JSON_ENCODING,
                                                           schema_id=schema_id)
            self._channels[(key, name)] = channel_id
            self._sequence[channel_id] = 0
        return channel_id

    def write(
        self, key: str, payload: bytes, log_time_ns: int, *, publish_time_ns: int | None = None,
        form: tuple[dict[str, Any], bytes] | None | object = CLASSIFY,
    ) -> None:
        """Append one message on ``key`` (its channel is created on first use). ``form``: the payload's
        :func:`json_form` if the caller has it already (None: it has none, write it raw); by default it is
        worked out here."""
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
        if form is CLASSIFY:
            form = json_form(payload)
        if form is None:
            type_tag, data = None, bytes(payload)
            self.raw_written[key] = self.raw_written.get(key, 0) + 1
        elif isinstance(form, tuple) and len(form) == 2 and isinstance(form[1], bytes):
            type_tag, data = form[0]["type"], form[1]
        else:
            raise RecordingError(f"form on {key} must be json_form(payload) or None, got {type(form).__name__}")
        if self._file.error is not None:
            self.unwritten[key] += 1
            return
        before = self._file.offset
        channel_id = self._channel(key, type_tag)
        seq = self._sequence[channel_id]
        self._sequence[channel_id] = (seq + 1) % 2**32  # MCAP sequence is uint32
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=publish,
            sequence=seq,
        )
        self._in_chunk[key] += 1
        self._account(before)
        self.messages_written += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record ``name`` of string pairs (written at once, between chunks)."""
        if self._file is None:
            raise RecordingError(f"{self.path}: write after close")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise RecordingError(f"metadata {name!r}: keys and values must be strings")
        if self._file.error is None:
            before = self._file.offset
            self._writer.add_metadata(name, data)
            self._account(before)

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent). On a disk that failed, the file is
        left as it was cut (no footer: read it with ``allow_truncated``)."""
        if self._file is None:
            return
        try:
            if self._file.error is None:
                before = self._file.offset
                self._writer.finish()
                self._account(before)
        finally:
            self._file.close()
            self._closed_error = self._file.error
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


def read_mcap_metadata(path: str | Path, *, allow_truncated: bool = False) -> dict[str, dict[str, str]]:
    """Every metadata record of ``path`` (name -> its string pairs; a later record of a name replaces an earlier
    one), read as :func:`read_mcap` reads messages."""
    read_mcap(path, allow_truncated=allow_truncated)  # the same checks of the file first
    found: dict[str, dict[str, str]] = {}
    with Path(path).open("rb") as fh:
        try:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Metadata):
                    found[record.name] = dict(record.metadata)
        except (EndOfFile, *_READ_ERRORS) as exc:
            if not allow_truncated:
                raise RecordingError(f"{path}: unreadable after {len(found)} metadata records: {exc!r}") from exc
    return found


def _iter_messages(path: Path, allow_truncated: bool) -> Iterator[tuple[str, int, bytes]]:
    channels: dict[int, tuple[str, bool]] = {}  # channel id -> (key, JSON channel)
    count = 0
    size = path.stat().st_size
    with path.open("rb") as fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    channels[record.id] = (record.topic, record.message_encoding == JSON_ENCODING)
                elif isinstance(record, McapMessage):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise RecordingError(f"{path}: message on unknown channel {record.channel_id}")
                    topic, is_json = channel
                    data = bytes(record.data)
                    if is_json:
                        try:
                            data = msgpack.packb(json.loads(data), use_bin_type=True)
                        except (ValueError, TypeError) as exc:  # what a CRC cannot catch: a bad writer
                            raise RecordingError(f"{path}: message {count} on {topic} is not JSON: {exc}") from exc
                    count += 1
                    yield topic, record.log_time, data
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
