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
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import msgpack
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel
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


class McapRecorder:
    """Write ``(key, payload, log_time_ns)`` to an MCAP file: softsmith messages as JSON with their schema,
    anything else as received (module docstring).

    ``compression``: "zstd" (default), "lz4" or "none". ``chunk_size_bytes``: a chunk is compressed
    and written once it holds this much; a crash loses at most the open chunk.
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
        try:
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
