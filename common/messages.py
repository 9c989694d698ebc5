"""Bus messages: frozen dataclasses and their one msgpack codec.

Every payload is a msgpack map::

    {"schema_version": 1, "type": "Pose", "tick": 412, "stamp_ns": 8240000000, <fields>...}

``tick`` is the control tick ``k`` (time ``t_k = k * dt``) the message belongs to, ``stamp_ns`` the
source clock of the producer when it made the message (monotonic or wall, the producer's choice; it
is never compared across machines). Arrays travel as lists of floats (2-D arrays as lists of rows),
SI units, quaternions ``x, y, z, w``.

Fields after ``tick`` and ``stamp_ns`` are keyword-only (``ServoCommand(k, stamp_ns, goal_rad=u)``), so a
call site says which array is which. Validation happens once, in the dataclass constructor, so a message
built in Python and a message decoded from the bus obey the same rules: exact shapes, finite values
(NaN/Inf rejected), exact types (``bool`` is not an ``int``; an ``int`` is accepted where a float is
expected), ranges. A violation raises :class:`MessageRejected` (a :class:`~common.errors.MessageError`) whose ``reason``
is one of :data:`REASONS`, which :class:`DecodeCounter` counts. :func:`decode` also rejects a wrong
``schema_version``, a wrong type tag, missing and unknown extra fields, and bytes that are not
msgpack. Nothing else ever escapes :func:`decode` (property-tested on random and mutated bytes).

Arrays inside a message are read-only float64 copies, so a frozen message really is immutable;
equality compares every field exactly (``np.array_equal`` for arrays). Messages are not hashable.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np
from numpy.typing import ArrayLike

from common.errors import InputError, MessageError
from common.rotations import quat_to_rotvec_scalars, rotvec_to_quat_scalars

SCHEMA_VERSION = 1

#: Rejection reasons carried by :class:`MessageRejected` and counted by :class:`DecodeCounter`.
REASONS = (
    "garbage",  # not bytes, not msgpack, or truncated
    "not_a_map",  # valid msgpack but not a map at the top level
    "version",  # schema_version missing or different from SCHEMA_VERSION
    "type_tag",  # type tag missing, unknown, or not the expected class
    "missing_field",
    "extra_field",
    "field_type",  # e.g. a string where a number is expected, a bool where an int is expected
    "shape",  # array of the wrong shape
    "non_finite",  # NaN or Inf in a float
    "value",  # out of range (negative tick, non-unit quaternion, unknown command, ...)
)

_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
# Quaternions further than this from unit norm are rejected; closer ones are normalised.
QUAT_NORM_TOLERANCE = 1e-3
#: renormalise only when |q| is off by more than this, so normalising is idempotent and a decoded
#: message equals the encoded one bit for bit
QUAT_RENORMALISE_ABOVE = 1e-12

M = TypeVar("M", bound="Message")


class MessageRejected(MessageError):
    """A message failed validation; ``reason`` is one of :data:`REASONS`, the text says what and where."""

    def __init__(self, reason: str, text: str):
        super().__init__(text)
        self.reason = reason


# ---------------------------------------------------------------------------------------------------
# field checks (shared by the constructors and therefore by the decoder)


def _check_int(cls_name: str, name: str, value: Any, lo: int = _INT64_MIN, hi: int = _INT64_MAX) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise MessageRejected(
            "field_type", f"{cls_name}.{name}: expected an integer, got {type(value).__name__}"
        )
    value = int(value)
    if not lo <= value <= hi:
        raise MessageRejected("value", f"{cls_name}.{name}: {value} outside [{lo}, {hi}]")
    return value


def _check_float(cls_name: str, name: str, value: Any) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise MessageRejected(
            "field_type", f"{cls_name}.{name}: expected a number, got {type(value).__name__}"
        )
    try:
        value = float(value)
    except OverflowError as exc:
        raise MessageRejected("non_finite", f"{cls_name}.{name}: integer too large for a float") from exc
    if not math.isfinite(value):
        raise MessageRejected("non_finite", f"{cls_name}.{name}: {value} is not finite")
    return value


def _check_bool(cls_name: str, name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise MessageRejected(
            "field_type", f"{cls_name}.{name}: expected true/false, got {type(value).__name__}"
        )
    return bool(value)


def _check_str(cls_name: str, name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise MessageRejected(
            "field_type", f"{cls_name}.{name}: expected a string, got {type(value).__name__}"
        )
    return value


def _check_numeric_tree(cls_name: str, name: str, value: Any, depth: int) -> None:
    """Raise unless ``value`` is a ``depth``-deep nest of lists/tuples of real numbers (no bools)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise MessageRejected(
                "field_type", f"{cls_name}.{name}: array of dtype {value.dtype}, expected numbers"
            )
        return
    if depth == 0:
        if isinstance(value, bool | np.bool_) or not isinstance(
            value, int | float | np.integer | np.floating
        ):
            raise MessageRejected(
                "field_type", f"{cls_name}.{name}: expected a number, got {type(value).__name__}"
            )
        return
    if not isinstance(value, list | tuple):
        raise MessageRejected("field_type", f"{cls_name}.{name}: expected a list, got {type(value).__name__}")
    for item in value:
        _check_numeric_tree(cls_name, name, item, depth - 1)


#: arrays up to this many elements are checked for NaN/Inf element by element in Python (``math.isfinite`` on
#: the same float64 values: the same verdict as ``np.isfinite``, without a ufunc call's overhead)
_SMALL_ARRAY = 16


def _check_array(cls_name: str, name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Read-only float64 copy of ``value`` with ``shape`` (``None`` = any length >= 1), all finite.

    Every message field and every decoded payload passes through here, so the common cases take a short path
    with the same verdicts: a flat list of Python floats of the right length (what msgpack decodes), a float
    ndarray (built by a service). Anything else gets the full type walk."""
    if len(shape) == 1 and type(value) is list and len(value) == shape[0] and all(type(v) is float for v in value):
        if not all(map(math.isfinite, value)):
            raise MessageRejected("non_finite", f"{cls_name}.{name}: contains NaN or Inf")
        arr = np.array(value, dtype=np.float64)
        arr.flags.writeable = False
        return arr
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        arr = np.array(value, dtype=np.float64)
    elif len(shape) == 1 and type(value) is list and all(type(v) is float for v in value):
        arr = np.array(value, dtype=np.float64)
    else:
        _check_numeric_tree(cls_name, name, value, len(shape))
        try:
            arr = np.array(value, dtype=np.float64)
        except OverflowError as exc:
            raise MessageRejected("non_finite", f"{cls_name}.{name}: integer too large for a float") from exc
        except ValueError as exc:  # ragged nesting
            raise MessageRejected("shape", f"{cls_name}.{name}: not a rectangular array ({exc})") from exc
    if arr.shape != shape and (
        arr.ndim != len(shape)
        or any((s is None and d < 1) or (s is not None and d != s) for d, s in zip(arr.shape, shape, strict=True))
    ):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise MessageRejected("shape", f"{cls_name}.{name}: expected shape {want}, got {arr.shape}")
    if not (all(map(math.isfinite, arr.ravel().tolist())) if arr.size <= _SMALL_ARRAY else np.isfinite(arr).all()):
        raise MessageRejected("non_finite", f"{cls_name}.{name}: contains NaN or Inf")
    arr.flags.writeable = False
    return arr


# ---------------------------------------------------------------------------------------------------
# the message base class


@dataclass(frozen=True, eq=False)
class Message:
    """Base of every bus message: ``tick`` (k >= 0) and ``stamp_ns`` (source clock, >= 0).

    Subclasses declare ``ARRAYS`` (field -> shape, ``None`` for a free dimension) and may add
    ``_check_values`` for range rules. Fields annotated ``int``/``float``/``bool``/``str`` are
    type-checked; fields annotated ``np.ndarray`` must appear in ``ARRAYS``.
    """

    tick: int
    stamp_ns: int

    TYPE: ClassVar[str] = ""
    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {}
    #: fields added after the schema version was fixed: they have a default and may be absent on the
    #: wire (payloads written before they existed, e.g. older recordings); every other field is required
    ADDED_FIELDS: ClassVar[frozenset[str]] = frozenset()
    _KINDS: ClassVar[dict[str, str]] = {}
    #: (field, kind, array shape or None, lowest int) per field, in order: what ``__post_init__`` checks
    _CHECKS: ClassVar[tuple[tuple[str, str, Any, int], ...]] = ()

    def __post_init__(self) -> None:
        cls = type(self)
        name = cls.__name__
        for field, kind, shape, lo in cls._CHECKS:
            value = getattr(self, field)
            if kind == "array":
                checked: Any = _check_array(name, field, value, shape)
            elif kind == "int":
                # a plain int in range (nearly always) needs no further look, nor setting again
                if type(value) is int and lo <= value <= _INT64_MAX:
                    continue
                checked = _check_int(name, field, value, lo=lo)
            elif kind == "float":
                if type(value) is float and math.isfinite(value):
                    continue
                checked = _check_float(name, field, value)
            elif kind == "bool":
                if type(value) is bool:
                    continue
                checked = _check_bool(name, field, value)
            else:
                if type(value) is str:
                    continue
                checked = _check_str(name, field, value)
            object.__setattr__(self, field, checked)
        self._check_values()

    def _check_values(self) -> None:
        """Range rules beyond types and shapes; raise MessageRejected("value", ...)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for field, kind in self._KINDS.items():
            a, b = getattr(self, field), getattr(other, field)
            if kind == "array":
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # arrays inside: equal messages need not hash alike

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map of this message (arrays as nested lists of Python floats)."""
        out: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "type": self.TYPE}
        for field, kind in self._KINDS.items():
            value = getattr(self, field)
            out[field] = value.tolist() if kind == "array" else value
        return out


_REGISTRY: dict[str, type[Message]] = {}
_KIND_OF_ANNOTATION = {int: "int", float: "float", bool: "bool", str: "str", np.ndarray: "array"}


def _register(cls: type[M]) -> type[M]:
    """Record the field kinds of a message class and its type tag (the class name)."""
    hints = typing.get_type_hints(cls)
    kinds: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        kind = _KIND_OF_ANNOTATION.get(hints[f.name])
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported annotation {hints[f.name]!r}")
        if kind == "array" and f.name not in cls.ARRAYS:
            raise TypeError(f"{cls.__name__}.{f.name}: array field without a shape in ARRAYS")
        kinds[f.name] = kind
    cls._KINDS = kinds
    cls._CHECKS = tuple((f, kind, cls.ARRAYS.get(f), 0 if f in ("tick", "stamp_ns") else _INT64_MIN)
                        for f, kind in kinds.items())
    defaulted = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
    if not cls.ADDED_FIELDS <= defaulted:
        raise TypeError(f"{cls.__name__}: ADDED_FIELDS {sorted(cls.ADDED_FIELDS - defaulted)} need defaults")
    cls.TYPE = cls.__name__
    _REGISTRY[cls.TYPE] = cls
    return cls


# ---------------------------------------------------------------------------------------------------
# the messages


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class Pose(Message):
    """Measured 6-D pose ``x_k`` of the arm tip at tick ``k`` (tracker or simulated arm).

    ``position_m`` (3,) in the tracker/base frame; ``orientation_xyzw`` (4,) unit quaternion, normalised
    on construction (and therefore on decode); one further than ``QUAT_NORM_TOLERANCE`` from unit
    norm is rejected. ``frame`` is the tracker's frame number (-1: unknown or simulated);
    ``valid=False`` marks a sample the tracker flagged (out of volume, partially occluded) - its
    numbers are still finite. By the timing convention, ``x_k`` reflects commands up to about
    ``u_{k-D}``.
    """

    position_m: np.ndarray
    orientation_xyzw: np.ndarray
    frame: int = -1
    valid: bool = True

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"position_m": (3,), "orientation_xyzw": (4,)}

    def _check_values(self) -> None:
        q = self.orientation_xyzw
        x, y, z, w = q.tolist()
        # components of a unit quaternion are <= 1; checking first keeps the norm from overflowing
        norm = math.sqrt(x * x + y * y + z * z + w * w) if max(abs(x), abs(y), abs(z), abs(w)) <= 2.0 else math.inf
        if not abs(norm - 1.0) <= QUAT_NORM_TOLERANCE:
            raise MessageRejected(
                "value", f"Pose.orientation_xyzw: norm {norm:.6g} is not 1 within {QUAT_NORM_TOLERANCE}"
            )
        if abs(norm - 1.0) > QUAT_RENORMALISE_ABOVE:
            unit = q / norm
            unit.flags.writeable = False
            object.__setattr__(self, "orientation_xyzw", unit)

    @classmethod
    def from_vector(
        cls, tick: int, stamp_ns: int, x6: ArrayLike, *, frame: int = -1, valid: bool = True
    ) -> Pose:
        """Pose from ``x6 = [position_m (3), rotation vector rad (3)]`` (the controller's state vector)."""
        vec = _check_array("Pose", "x6", x6, (6,))
        quat = np.array(rotvec_to_quat_scalars(*vec[3:].tolist()))
        return cls(tick, stamp_ns, position_m=vec[:3], orientation_xyzw=quat, frame=frame, valid=valid)

    def to_vector(self) -> np.ndarray:
        """``[position_m, rotation vector rad]`` (6,), rotation vector with norm <= pi."""
        return np.concatenate([self.position_m, quat_to_rotvec_scalars(*self.orientation_xyzw.tolist())])


def pose_vector_as_transmitted(x6: np.ndarray) -> np.ndarray:
    """``x6`` after a round trip through a :class:`Pose` message: ``Pose.from_vector(k, t, x6).to_vector()``
    after encode and decode (msgpack carries float64 exactly), with the same arithmetic - rotation vector to
    quaternion, renormalised only when its norm is off by more than :data:`QUAT_RENORMALISE_ABOVE` - but
    without building the message. The in-process loop feeds its controller this, so it sees bit for bit what
    the distributed controller decodes (``tests/deploy/test_up_integration.py``)."""
    px, py, pz, rx, ry, rz = np.asarray(x6, dtype=np.float64).tolist()  # Python floats: no (3,) temporaries
    if not (math.isfinite(rx) and math.isfinite(ry) and math.isfinite(rz)):
        raise InputError("rotvec_rad: contains NaN or Inf")
    x, y, z, w = rotvec_to_quat_scalars(rx, ry, rz)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > QUAT_RENORMALISE_ABOVE:
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array([px, py, pz, *quat_to_rotvec_scalars(x, y, z, w)])


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class ServoCommand(Message):
    """Servo goal positions ``u_k`` (6,) in rad, computed at tick ``k`` from ``x_k``."""

    goal_rad: np.ndarray

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"goal_rad": (6,)}


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class ServoApplied(Message):
    """Goals actually written to the servos for tick ``k`` (after the safety clamp), rad (6,).

    These, not the commands, feed the predictor's history features (the window ending at ``u_{k-1}``).
    """

    goal_rad: np.ndarray

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"goal_rad": (6,)}


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class ServoState(Message):
    """Servo feedback read at tick ``k``: present positions rad (6,), torque state, fault text ("" = none)."""

    present_rad: np.ndarray
    torque_on: bool
    fault: str

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"present_rad": (6,)}


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class Correction(Message):
    """Predictor output for the pose of tick ``k``: ``y_hat_k ~ x_{k+D} - x_k``.

    ``delta_pose`` (6,) = [m (3), rotation vector rad (3)]; ``variance`` (6,) its predictive variance in
    the same units squared; ``healthy=False`` tells the controller not to trust it (the predictor
    still answers so the controller need not time out).
    """

    delta_pose: np.ndarray
    variance: np.ndarray
    healthy: bool

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"delta_pose": (6,), "variance": (6,)}


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class ControllerState(Message):
    """Controller state at tick ``k``: reference ``r_k``, error ``e_k = x_p,k - r_k``, ``x_p,k``, mode.

    All (6,) in [m, rotation vector rad]. ``mode`` says which correction was used (e.g. "fresh",
    "stale", "none", "baseline").
    """

    reference: np.ndarray
    error: np.ndarray
    predicted_pose: np.ndarray
    mode: str

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {
        "reference": (6,),
        "error": (6,),
        "predicted_pose": (6,),
    }


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class Reference(Message):
    """External reference for tick ``k``: ``pose`` (6,) [m, rotvec rad] and its ``rate`` (6,) per second."""

    pose: np.ndarray
    rate: np.ndarray

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"pose": (6,), "rate": (6,)}


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class PredictorStats(Message):
    """Predictor health after tick ``k``: dictionary size, training lag (ticks), mean predictive
    variance, number of model updates, of rejected training pairs and of relearns (the model was found
    diverged and emptied) so far."""

    dictionary_size: int
    training_lag_ticks: int
    mean_variance: float
    updates: int
    rejected: int
    relearns: int = 0

    ADDED_FIELDS: ClassVar[frozenset[str]] = frozenset({"relearns"})

    def _check_values(self) -> None:
        for name in ("dictionary_size", "training_lag_ticks", "updates", "rejected", "relearns"):
            if getattr(self, name) < 0:
                raise MessageRejected(
                    "value", f"PredictorStats.{name}: must be >= 0, got {getattr(self, name)}"
                )


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class ArmShape(Message):
    """Backbone of the (simulated) arm at tick ``k``: ``points_m`` (n, 3), n >= 1, base to tip."""

    points_m: np.ndarray

    ARRAYS: ClassVar[Mapping[str, tuple[int | None, ...]]] = {"points_m": (None, 3)}


RUN_COMMANDS = ("start", "stop")


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class RunControl(Message):
    """Launcher command: ``command`` in ``RUN_COMMANDS`` for run ``run_id``; ``tick`` is the first (start)
    or last (stop) tick of the run."""

    command: str
    run_id: str

    def _check_values(self) -> None:
        if self.command not in RUN_COMMANDS:
            raise MessageRejected("value", f"RunControl.command: {self.command!r} not in {RUN_COMMANDS}")


#: what happened to a supervised service (deploy.supervision)
SUPERVISION_EVENTS = ("exited", "restarted", "alive", "stopping", "finished")


@_register
@dataclass(frozen=True, eq=False, kw_only=True)
class SupervisionEvent(Message):
    """``softsmith up``'s supervisor: ``service`` ``event`` (one of ``SUPERVISION_EVENTS``; ``finished``: a
    service that may end by itself did, with exit status 0, e.g. the reference publisher at the end of its CSV;
    ``stopping``: the launcher stops the run, ``service`` is the one that made it) with a one-line ``detail``
    (exit code, backoff, reason); ``tick`` is the newest tick of the run the launcher had seen."""

    service: str
    event: str
    detail: str

    def _check_values(self) -> None:
        if self.event not in SUPERVISION_EVENTS:
            raise MessageRejected("value", f"SupervisionEvent.event: {self.event!r} not in {SUPERVISION_EVENTS}")


#: type tag -> message class
MESSAGE_TYPES: Mapping[str, type[Message]] = dict(_REGISTRY)


# ---------------------------------------------------------------------------------------------------
# codec


def encode(msg: Message) -> bytes:
    """msgpack bytes of ``msg`` (already validated by its constructor)."""
    if not isinstance(msg, Message) or type(msg).TYPE not in MESSAGE_TYPES:
        raise MessageError(f"encode: not a softsmith message: {type(msg).__name__}")
    return msgpack.packb(msg.to_wire(), use_bin_type=True)


def _unpack(data: Any) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageRejected("garbage", f"payload must be bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except (ValueError, msgpack.UnpackException) as exc:
        raise MessageRejected("garbage", f"payload is not valid msgpack ({len(data)} bytes): {exc}") from exc
    if not isinstance(obj, dict):
        raise MessageRejected("not_a_map", f"payload is a msgpack {type(obj).__name__}, expected a map")
    version = obj.get("schema_version")
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        raise MessageRejected("version", f"schema_version {version!r}, this build reads {SCHEMA_VERSION}")
    return obj


def _from_wire(obj: dict[str, Any], cls: type[M]) -> M:
    fields = cls._KINDS
    # the usual payload: every field and the two header keys, nothing else (checked by _unpack and the tag)
    if len(obj) == len(fields) + 2 and all(f in obj for f in fields):
        return cls(**{f: obj[f] for f in fields})
    missing = [f for f in fields if f not in obj and f not in cls.ADDED_FIELDS]
    if missing:
        raise MessageRejected("missing_field", f"{cls.TYPE}: missing field(s) {', '.join(missing)}")
    extra = sorted(set(obj) - set(fields) - {"schema_version", "type"})
    if extra:
        raise MessageRejected("extra_field", f"{cls.TYPE}: unknown field(s) {', '.join(extra)}")
    return cls(**{f: obj[f] for f in fields if f in obj})


def decode(data: bytes, cls: type[M]) -> M:
    """Decode ``data`` as message class ``cls``; anything that does not fit raises MessageRejected."""
    obj = _unpack(data)
    tag = obj.get("type")
    if tag != cls.TYPE:
        raise MessageRejected("type_tag", f"expected a {cls.TYPE} message, got type {tag!r}")
    return _from_wire(obj, cls)


def decode_any(data: bytes) -> Message:
    """Decode a message of any registered type, chosen by its type tag."""
    obj = _unpack(data)
    tag = obj.get("type")
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise MessageRejected("type_tag", f"unknown message type {tag!r}; known: {', '.join(MESSAGE_TYPES)}")
    return _from_wire(obj, cls)


class DecodeCounter:
    """Decode and count: returns the message or None, and counts each rejection by its reason.

    A service keeps one per input and logs ``counts`` from time to time; it never dies on a bad
    message. ``last_error`` holds the text of the most recent rejection.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Zero all counts."""
        self.accepted = 0
        self.counts: dict[str, int] = dict.fromkeys(REASONS, 0)
        self.last_error = ""

    @property
    def rejected(self) -> int:
        """Total rejections over all reasons."""
        return sum(self.counts.values())

    def _rejected(self, exc: MessageRejected) -> None:
        self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
        self.last_error = str(exc)

    def decode(self, data: bytes, cls: type[M]) -> M | None:
        """:func:`decode`, with a rejection counted and turned into None."""
        try:
            msg = decode(data, cls)
        except MessageRejected as exc:
            self._rejected(exc)
            return None
        self.accepted += 1
        return msg

    def decode_any(self, data: bytes) -> Message | None:
        """:func:`decode_any`, with a rejection counted and turned into None."""
        try:
            msg = decode_any(data)
        except MessageRejected as exc:
            self._rejected(exc)
            return None
        self.accepted += 1
        return msg
