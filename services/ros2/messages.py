"""softsmith's messages as ROS 2 messages: which stream becomes which topic, and the CDR bytes of each.

The message definitions, their CDR codec (the 4-byte encapsulation header, then little-endian CDR) and their
REP 2011 type hashes (RIHS01) are rosbags' (``rosbags.typesys``, the ROS 2 Jazzy store; these types are the
same from Humble on): nothing here encodes a field by hand. The bridged topics, under ``/softsmith/<robot>/``:

==================  ===============================  ====================================================
topic               type                             from
==================  ===============================  ====================================================
``tip_pose``        ``geometry_msgs/msg/PoseStamped``   ``tracker/pose``: x_k, frame ``<robot>_base``
``tf``              ``tf2_msgs/msg/TFMessage``          ``tracker/pose``: ``<robot>_base`` -> ``<robot>_tip``
``servo_command``   ``sensor_msgs/msg/JointState``      ``servos/command``: u_k (rad), joints ``servo_0..5``
``servo_applied``   ``sensor_msgs/msg/JointState``      ``servos/applied``: the goals written (rad)
``reference``       ``geometry_msgs/msg/PointStamped``  ``controller/state``: the reference r_k tracked
``tracking_error``  ``geometry_msgs/msg/Vector3Stamped`` ``controller/state``: e_k = x_p,k - r_k (position, m)
``correction``      ``geometry_msgs/msg/PoseStamped``   ``predictor/correction``: y_hat_k ~ x_{k+D} - x_k as a
                                                        displacement (its rotation vector as a quaternion)
``reference_in``    ``geometry_msgs/msg/PointStamped``  in: a ROS 2 node's reference position (m, base frame)
==================  ===============================  ====================================================

Every header's stamp is the softsmith message's own ``stamp_ns`` (its producer's clock when it made it: the sim's,
the tracker's, the controller's wall clock), every message of tick k one sample. The reference comes in on its own
topic, not on ``reference``, which carries what the controller tracked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

import numpy as np

from common import messages as msg
from common.rotations import rotvec_to_quat_scalars

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
#: the servos' joint names in a JointState
SERVO_JOINTS = tuple(f"servo_{i}" for i in range(6))
#: the inbound topic (a ROS 2 node's reference) and its type
REFERENCE_IN, REFERENCE_IN_TYPE = "reference_in", POINT_STAMPED


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 type store (definitions, CDR codec, RIHS01 hashes)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@cache
def type_hash(ros_type: str) -> str:
    """The REP 2011 hash ``RIHS01_<sha256>`` of ``ros_type``, from rosbags' definition of it."""
    return typestore().hash_rihs01(ros_type)


def serialize(message: Any, ros_type: str) -> bytes:
    """CDR bytes (encapsulation header + little-endian CDR) of a rosbags message object."""
    return bytes(typestore().serialize_cdr(message, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    """The rosbags message object of CDR ``data``; rosbags' SerdeError when the bytes are not that type's."""
    return typestore().deserialize_cdr(data, ros_type)


def frames(robot: str) -> tuple[str, str]:
    """The robot's TF frames: (base, tip), prefixed by the robot so two robots' trees never mix."""
    return f"{robot}_base", f"{robot}_tip"


def _types() -> Any:
    return typestore().types


def header(stamp_ns: int, frame_id: str) -> Any:
    t = _types()
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                    frame_id=frame_id)


def _point(p: np.ndarray) -> Any:
    return _types()["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quaternion(q_xyzw: tuple[float, float, float, float]) -> Any:
    x, y, z, w = q_xyzw
    return _types()["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w))


def _pose_stamped(stamp_ns: int, frame: str, position: np.ndarray, q_xyzw) -> Any:
    t = _types()
    return t[POSE_STAMPED](header=header(stamp_ns, frame),
                           pose=t["geometry_msgs/msg/Pose"](position=_point(position), orientation=_quaternion(q_xyzw)))


def _joint_state(stamp_ns: int, goal_rad: np.ndarray) -> Any:
    empty = np.zeros(0)
    return _types()[JOINT_STATE](header=header(stamp_ns, ""), name=list(SERVO_JOINTS),
                                 position=np.array(goal_rad, dtype=np.float64), velocity=empty, effort=empty)


def _point_stamped(stamp_ns: int, frame: str, p: np.ndarray) -> Any:
    return _types()[POINT_STAMPED](header=header(stamp_ns, frame), point=_point(p))


def _vector3_stamped(stamp_ns: int, frame: str, v: np.ndarray) -> Any:
    t = _types()
    return t[VECTOR3_STAMPED](header=header(stamp_ns, frame),
                              vector=t["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2])))


def _tf(stamp_ns: int, base: str, tip: str, m: msg.Pose) -> Any:
    t = _types()
    p, q = m.position_m, m.orientation_xyzw
    transform = t["geometry_msgs/msg/Transform"](
        translation=t["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        rotation=_quaternion(tuple(q.tolist())))
    return t[TF_MESSAGE](transforms=[t["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, base), child_frame_id=tip, transform=transform)])


@dataclass(frozen=True)
class Bridged:
    """One outbound topic: its name under ``/softsmith/<robot>/``, its ROS 2 type, the softsmith stream it comes
    from and how one message of that stream becomes the ROS 2 message (``make(message, base, tip)``)."""

    topic: str
    ros_type: str
    stream: str
    make: Callable[[Any, str, str], Any]


def _rotation_quaternion(rotvec: np.ndarray) -> tuple[float, float, float, float]:
    return rotvec_to_quat_scalars(*(float(v) for v in rotvec))


#: every outbound topic, in the order of their streams
BRIDGED: tuple[Bridged, ...] = (
    Bridged("tip_pose", POSE_STAMPED, "pose",
            lambda m, base, tip: _pose_stamped(m.stamp_ns, base, m.position_m, tuple(m.orientation_xyzw.tolist()))),
    Bridged("tf", TF_MESSAGE, "pose", lambda m, base, tip: _tf(m.stamp_ns, base, tip, m)),
    Bridged("servo_command", JOINT_STATE, "servo_command", lambda m, base, tip: _joint_state(m.stamp_ns, m.goal_rad)),
    Bridged("servo_applied", JOINT_STATE, "servo_applied", lambda m, base, tip: _joint_state(m.stamp_ns, m.goal_rad)),
    Bridged("reference", POINT_STAMPED, "controller_state",
            lambda m, base, tip: _point_stamped(m.stamp_ns, base, m.reference[:3])),
    Bridged("tracking_error", VECTOR3_STAMPED, "controller_state",
            lambda m, base, tip: _vector3_stamped(m.stamp_ns, base, m.error[:3])),
    Bridged("correction", POSE_STAMPED, "correction",
            lambda m, base, tip: _pose_stamped(m.stamp_ns, base, m.delta_pose[:3],
                                               _rotation_quaternion(m.delta_pose[3:]))),
)

#: the softsmith streams the bridge reads, in order
SOURCE_STREAMS: tuple[str, ...] = tuple(dict.fromkeys(b.stream for b in BRIDGED))


#: why an inbound reference was refused (counted by reason)
REFUSALS = ("not_cdr", "non_finite")


class ReferenceRefused(ValueError):
    """An inbound reference that is not a finite PointStamped; ``reason`` is one of :data:`REFUSALS`."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


def reference_point(data: bytes) -> np.ndarray:
    """The position (3,) in m of an inbound PointStamped's CDR bytes; ReferenceRefused when they are not a
    PointStamped (truncated, another type, a bad encapsulation header) or a coordinate is NaN/Inf."""
    from rosbags.serde import SerdeError

    try:
        m = deserialize(data, REFERENCE_IN_TYPE)
    except (SerdeError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise ReferenceRefused("not_cdr", f"not a {REFERENCE_IN_TYPE} ({len(data)} bytes): {exc}") from exc
    point = np.array([m.point.x, m.point.y, m.point.z], dtype=np.float64)
    if not all(math.isfinite(v) for v in point.tolist()):
        raise ReferenceRefused("non_finite", f"NaN or Inf in the reference point {point.tolist()}")
    return point
