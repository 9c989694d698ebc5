"""``softsmith ros2``: the ROS 2 face of a run - its public streams as a ROS 2 node that ``ros2 node list``,
``ros2 topic echo`` and rviz2 see over rmw_zenoh, with no ROS installed here, and a reference taken from ROS 2.

    softsmith ros2 --robot sim0                     # /softsmith/sim0/tip_pose, tf, servo_command, ...
    softsmith ros2 --robot sim0 --take-reference    # also: /softsmith/sim0/reference_in drives the controller

Outbound, per message of the run (every tick, 50 Hz in real time): the topics of
:data:`services.ros2.messages.BRIDGED`, each sample put on its rmw_zenoh key with its rmw_zenoh attachment
(:mod:`services.ros2.wire`). The node is ``/softsmith/<robot>/bridge`` in ROS 2 domain ``--domain-id``
(default ``$ROS_DOMAIN_ID``, else 0); its liveliness tokens - the node's, then one per publisher and subscription -
are what rmw_zenoh's graph cache reads (``ros2 node list``, ``ros2 topic list``). Its subscriptions to the run's
streams wake nothing: the bridge drains them every few milliseconds, as the recorder does, off the hot path.

Inbound (``--take-reference``): each ``geometry_msgs/msg/PointStamped`` on ``/softsmith/<robot>/reference_in`` (a
position in m in the robot's base frame, ``<robot>_base``) is published at once on ``controller/reference`` - the
stream ``softsmith reference`` publishes, for a controller with ``--external-reference`` - as the reference of the
tick after the newest pose the bridge has seen: a ROS 2 node answering the pose of tick k gives the reference of
tick k + 1, in time for the controller (a second point before the next pose is that tick's again, and the controller
keeps the newer). Its orientation is the run's first pose's, its rate the backward difference
from the previous point sent (:func:`services.reference.service.point_reference`, the rule of ``softsmith
reference --stdin``); the header's stamp is not used. A point that is not a PointStamped's CDR (truncated, another
type, a bad header) or has a NaN/Inf coordinate is dropped and counted by reason (``reference_refused``), with one
warning for the first of a run of refusals; the run goes on. A point before the first pose waits for it (only the
newest is kept). ``RunControl("start")`` starts over. The bridge ignores its own samples (Zenoh's local origin).
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import time
from typing import Any

import numpy as np

from common import config as cfg
from common import dataflow
from common import messages as msg
from common.bus import Bus
from common.errors import ConfigError
from common.service import CountingPublisher, Service, add_service_arguments, serve_args
from common.topics import Topics
from core.run.config import run_config
from services.reference.service import point_reference
from services.ros2 import messages as rosmsg
from services.ros2 import wire

log = logging.getLogger("softsmith.ros2")

SERVICE = "ros2"
NODE_NAME = "bridge"
#: how often the main loop drains the run's streams when nothing wakes it (s)
DRAIN_PERIOD_S = 0.005
ENV_DOMAIN_ID = "ROS_DOMAIN_ID"


def namespace(robot: str) -> str:
    """The bridge's ROS 2 namespace: ``/softsmith/<robot>``."""
    return f"/softsmith/{wire.check_ros_name(robot, 'robot')}"


def domain_id_from(value: int | None, environ: dict[str, str] | None = None) -> int:
    """``--domain-id`` when given, else ``$ROS_DOMAIN_ID``, else 0; ConfigError outside 0-232 (the ids a ROS 2 domain
    may have on DDS, where the id picks UDP ports; rmw_zenoh puts it in its keys, the bridge keeps to the same)."""
    env = os.environ if environ is None else environ
    if value is None:
        text = env.get(ENV_DOMAIN_ID, "").strip() or "0"
        try:
            value = int(text)
        except ValueError as exc:
            raise ConfigError(f"{ENV_DOMAIN_ID}={text!r} is not a domain id (0-232)") from exc
    if not 0 <= value <= 232:
        raise ConfigError(f"ROS 2 domain id {value} outside 0-232")
    return value


class _Outbound:
    """One bridged topic: its publisher, liveliness token, GID and next sequence number."""

    def __init__(self, bus: Bus, node: wire.Node, entity_id: int, bridged: rosmsg.Bridged) -> None:
        self.bridged = bridged
        self.topic = f"{node.namespace}/{bridged.topic}"
        type_hash = rosmsg.type_hash(bridged.ros_type)
        self.key = wire.topic_key(node.domain_id, self.topic, bridged.ros_type, type_hash)
        self.token_key = node.entity_token(entity_id, wire.PUBLISHER, self.topic, bridged.ros_type, type_hash,
                                           wire.qos_keyexpr())
        self.gid = wire.gid(self.token_key)
        # a plain publisher: rmw_zenoh's keys carry no softsmith recovery cache or heartbeats beside them
        self.publisher = CountingPublisher(bus.publisher(self.key, recoverable=False))
        self.token = bus.liveliness_token(self.token_key)
        self.sequence_number = 1  # rmw_zenoh's first (PublisherData's constructor)

    def put(self, ros_message: Any) -> None:
        data = rosmsg.serialize(ros_message, self.bridged.ros_type)
        self.publisher.put(data, attachment=wire.attachment(self.sequence_number, time.time_ns(), self.gid))
        self.sequence_number += 1


class Ros2Bridge(Service):
    """The ROS 2 node of one robot's run (module docstring). ``zid``: the Zenoh session's id as hex (the
    liveliness tokens carry it); ``dt_s``: the run's tick (the inbound reference's rate)."""

    name = SERVICE

    def __init__(self, bus: Bus, *, topics: Topics, zid: str, dt_s: float, domain_id: int = 0,
                 take_reference: bool = False) -> None:
        self.topics = topics
        self.dt_s = dt_s
        self.node = wire.Node(domain_id, zid, 0, namespace(topics.robot), NODE_NAME)
        self.base_frame, self.tip_frame = rosmsg.frames(topics.robot)
        self.decode = msg.DecodeCounter()
        self._node_token = bus.liveliness_token(self.node.token())
        self.outbound = [_Outbound(bus, self.node, i, b) for i, b in enumerate(rosmsg.BRIDGED, start=1)]
        # each source stream's topics, looked up once per message
        self._outbound_of = {name: [o for o in self.outbound if o.bridged.stream == name]
                             for name in rosmsg.SOURCE_STREAMS}
        streams = topics.streams()
        self._sources = {name: bus.queue(streams[name], 4096, wake=False) for name in rosmsg.SOURCE_STREAMS}
        self._classes = {name: dataflow.stream(name).message for name in rosmsg.SOURCE_STREAMS}
        self.take_reference = take_reference
        # passes on arrival of a ROS 2 reference: it must be out before the next pose
        self.poll_on_arrival = take_reference
        self.reference_refused: dict[str, int] = dict.fromkeys(rosmsg.REFUSALS, 0)
        self.references_sent = 0
        self._refusing = False
        self._new_run()
        if take_reference:
            in_topic = f"{self.node.namespace}/{rosmsg.REFERENCE_IN}"
            in_hash = rosmsg.type_hash(rosmsg.REFERENCE_IN_TYPE)
            self.reference_in_key = wire.topic_key(domain_id, in_topic, rosmsg.REFERENCE_IN_TYPE, in_hash)
            self._references_in = bus.queue(self.reference_in_key, 256)
            self._sub_token = bus.liveliness_token(self.node.entity_token(
                len(self.outbound) + 1, wire.SUBSCRIPTION, in_topic, rosmsg.REFERENCE_IN_TYPE, in_hash,
                wire.qos_keyexpr()))
            self._control = bus.queue(topics.run_control, 64, wake=False)
            self._reference_pub = CountingPublisher(bus.publisher(topics.reference))

    def _new_run(self) -> None:
        self._last_pose_tick: int | None = None
        self._centre: np.ndarray | None = None  # the run's first pose (6,): the reference's orientation
        self._pending: np.ndarray | None = None  # a point that came before the first pose
        self._last_point: tuple[int, np.ndarray] | None = None  # (tick, position) of the newest point sent
        self._earlier_point: tuple[int, np.ndarray] | None = None  # ... and of the one sent for an earlier tick

    def poll(self, now_s: float) -> bool:
        busy = False
        if self.take_reference:
            for _key, payload in self._control.drain():
                m = self.decode.decode(payload, msg.RunControl)
                if m is not None and m.command == "start":
                    self._new_run()
            for _key, payload in self._references_in.drain():  # before the poses: they answer the poses seen
                self._take_point(payload)
                busy = True
        for name, queue in self._sources.items():
            for _key, payload in queue.drain():
                m = self.decode.decode(payload, self._classes[name])
                if m is None:
                    continue
                busy = True
                if name == "pose":
                    self._on_pose(m)
                for out in self._outbound_of[name]:
                    out.put(out.bridged.make(m, self.base_frame, self.tip_frame))
        return busy

    def _on_pose(self, pose: msg.Pose) -> None:
        if self._last_pose_tick is not None and pose.tick < self._last_pose_tick:
            self._new_run()  # ticks went back: a new run
        if self._centre is None:
            self._centre = pose.to_vector()
        self._last_pose_tick = pose.tick if self._last_pose_tick is None else max(self._last_pose_tick, pose.tick)
        if self._pending is not None and self.take_reference:
            point, self._pending = self._pending, None
            self._send_reference(point)

    def _take_point(self, payload: bytes) -> None:
        try:
            point = rosmsg.reference_point(payload)
        except rosmsg.ReferenceRefused as exc:
            self.reference_refused[exc.reason] += 1
            if not self._refusing:
                log.warning("ros2: refused a reference on %s: %s (further refusals are counted until a good one)",
                            rosmsg.REFERENCE_IN, exc)
            self._refusing = True
            return
        self._refusing = False
        if self._centre is None:
            self._pending = point
            return
        self._send_reference(point)

    def _send_reference(self, point: np.ndarray) -> None:
        assert self._centre is not None and self._last_pose_tick is not None
        k = self._last_pose_tick + 1
        if self._last_point is None or self._last_point[0] != k:
            self._earlier_point = self._last_point  # the point of the previous tick sent: the rate is from it
        # a second point before the next pose is the same tick's again: the controller keeps the newer one
        r, r_dot = point_reference(k, point, self._centre, self._earlier_point, self.dt_s)
        self._last_point = (k, point)
        self._reference_pub.put(msg.encode(msg.Reference(k, time.time_ns(), pose=r, rate=r_dot)))
        self.references_sent += 1

    def idle_wait_s(self, now_s: float) -> float:
        return DRAIN_PERIOD_S

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "service": self.name,
            "node": f"{self.node.namespace}/{self.node.name}",
            "domain_id": self.node.domain_id,
            "published": {o.topic: o.publisher.count for o in self.outbound},
            "rejected_messages": self.decode.rejected,
        }
        if self.take_reference:
            out |= {"references_sent": self.references_sent, "reference_refused": dict(self.reference_refused)}
        return out


def session_zid(bus: Bus) -> str:
    """The Zenoh session's id as Zenoh prints it (hex); a random one for a bus without a session (the memory bus)."""
    session = getattr(bus, "session", None)
    return str(session.zid()) if session is not None else secrets.token_hex(16)


def add_ros2_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--domain-id", type=int, default=None, metavar="N",
                        help=f"the ROS 2 domain (default ${ENV_DOMAIN_ID}, else 0)")
    parser.add_argument("--take-reference", action="store_true",
                        help=f"publish the PointStamped of /softsmith/<robot>/{rosmsg.REFERENCE_IN} on "
                        "controller/reference (for a controller with --external-reference)")


def ros2(args: argparse.Namespace) -> int:
    config = run_config(cfg.read_tables(args.config, args.overrides))
    topics = Topics(args.robot)
    namespace(args.robot)  # a robot name that is no ROS 2 name fails before the bus opens
    domain_id = domain_id_from(args.domain_id)
    return serve_args(args, lambda bus: Ros2Bridge(bus, topics=topics, zid=session_zid(bus), dt_s=config.arm.dt_s,
                                                   domain_id=domain_id, take_reference=args.take_reference))
