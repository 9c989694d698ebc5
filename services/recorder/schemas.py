"""JSON Schemas of the bus messages, for MCAP channels that other tools decode (Foxglove, ``mcap`` readers).

One schema per message type, named ``softsmith.<Type>`` (e.g. ``softsmith.Pose``), written from the message
class itself (:mod:`common.messages`: its field kinds, array shapes and the fields added after the schema
version was fixed), so the schema and the codec cannot drift apart. A message's JSON is its msgpack map
(:meth:`common.messages.Message.to_wire`) written as JSON: the same keys, arrays as (nested) lists of numbers.

What a schema says: the keys, their JSON types, the array shapes, ``schema_version`` and ``type`` as
constants, ``tick`` and ``stamp_ns`` >= 0, no other keys. What only the decoder checks: unit quaternions and
the other value ranges (JSON has no NaN or Inf: a map holding one has no JSON form at all).

:func:`conforms` checks a decoded msgpack map against exactly these rules, without building the message (the
recorder does it for every message it writes, where the full decoder cost several times more).

Caveat for JavaScript viewers: ``stamp_ns`` (nanoseconds since the epoch, ~1.7e18) is beyond a double's exact
integers (2^53), so a browser shows it rounded to ~256 ns; the MCAP record's own ``publish_time`` keeps it
exact.
"""

from __future__ import annotations

import dataclasses
import json
from functools import cache
from typing import Any

from common.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message

SCHEMA_PREFIX = "softsmith."
_JSON_TYPES = {"int": "integer", "float": "number", "bool": "boolean", "str": "string"}


def schema_name(cls: type[Message]) -> str:
    """``softsmith.<Type>``: the MCAP schema name of a message class."""
    return SCHEMA_PREFIX + cls.TYPE


def _array_schema(shape: tuple[int | None, ...]) -> dict[str, Any]:
    """Nested arrays of numbers with the given shape (None = any length >= 1)."""
    node: dict[str, Any] = {"type": "number"}
    for n in reversed(shape):
        node = {"type": "array", "items": node, "minItems": 1 if n is None else n,
                **({} if n is None else {"maxItems": n})}
    return node


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message class's JSON form."""
    properties: dict[str, Any] = {
        "schema_version": {"const": SCHEMA_VERSION},
        "type": {"const": cls.TYPE},
    }
    for field, kind in cls._KINDS.items():
        if kind == "array":
            properties[field] = _array_schema(tuple(cls.ARRAYS[field]))
        else:
            properties[field] = {"type": _JSON_TYPES[kind]}
    properties["tick"] |= {"minimum": 0, "description": "control tick k (t_k = k dt)"}
    properties["stamp_ns"] |= {"minimum": 0, "description": "the producer's clock when it made the message, ns"}
    doc = (cls.__doc__ or "").strip().split("\n\n", 1)[0]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema_name(cls),
        "description": " ".join(doc.split()),
        "type": "object",
        "properties": properties,
        "required": ["schema_version", "type",
                     *(f.name for f in dataclasses.fields(cls) if f.name not in cls.ADDED_FIELDS)],
        "additionalProperties": False,
    }


def _numbers(value: Any, shape: tuple[int | None, ...]) -> bool:
    """Whether ``value`` is nested lists of JSON numbers (not bools) of ``shape`` (None = any length >= 1)."""
    n = shape[0]
    if type(value) is not list or (len(value) != n if n is not None else not value):
        return False
    if len(shape) == 1:
        return all(type(v) is float or type(v) is int for v in value)
    return all(_numbers(v, shape[1:]) for v in value)


_SCALARS = {"int": (int,), "float": (float, int), "bool": (bool,), "str": (str,)}


def conforms(wire: Any, cls: type[Message]) -> bool:
    """Whether the msgpack map ``wire`` is what :func:`message_schema` of ``cls`` allows (its JSON then
    validates against it)."""
    if type(wire) is not dict or wire.get("schema_version") != SCHEMA_VERSION or wire.get("type") != cls.TYPE:
        return False
    if type(wire["schema_version"]) is not int:
        return False
    fields = cls._KINDS
    if len(wire) - 2 > len(fields) or any(f not in wire for f in fields if f not in cls.ADDED_FIELDS):
        return False
    for key, value in wire.items():
        if key in ("schema_version", "type"):
            continue
        kind = fields.get(key)
        if kind is None:
            return False
        if kind == "array":
            if not _numbers(value, tuple(cls.ARRAYS[key])):
                return False
        elif type(value) not in _SCALARS[kind]:
            return False
    return wire["tick"] >= 0 and wire["stamp_ns"] >= 0


@cache
def schema_bytes(type_tag: str) -> bytes:
    """The schema of the message type ``type_tag`` as the bytes an MCAP schema record holds."""
    return json.dumps(message_schema(MESSAGE_TYPES[type_tag]), indent=1).encode()
