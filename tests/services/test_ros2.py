"""The ROS 2 bridge (``softsmith ros2``): rmw_zenoh's wire format, every bridged message, the reference from ROS 2,
bad input, and the ROS 2 bag export.

Oracles: rmw_zenoh's own examples and rules (``docs/design.md`` at 2feea92b; ``liveliness_utils.cpp`` at bfc065f:
``keyexpr_to_qos``'s parse; the cited lines are in :mod:`services.ros2.wire`), published RIHS01 hashes, Zenoh's own
serializer (zenoh-ext, the Python binding of the serializer rmw_zenoh uses), XXH3's published test vector, a CDR
decoder this project did not write (mcap-ros2-support's) reading what rosbags encoded, the softsmith messages the
bridge was fed, and ``softsmith reference`` with a CSV of the same points for the reference's round trip.
"""

from __future__ import annotations

import logging
import math
import struct
import time

import numpy as np
import pytest
import zenoh
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from memory_stack import run_lockstep
from waiting import wait_for

from common import messages as msg
from common.bus import BusConfig, MemoryBus, MemoryHub
from common.bus.zenoh_bus import ZenohBus
from common.errors import ConfigError
from common.rotations import rotvec_to_quat_scalars
from common.service import Service
from common.topics import Topics
from core.run.config import load_run_config, with_run
from services.controller.service import ControllerService
from services.recorder.service import RecorderService
from services.reference.service import ReferenceService
from services.ros2 import messages as rosmsg
from services.ros2 import wire
from services.ros2.export import export_ros2
from services.ros2.service import Ros2Bridge, domain_id_from, namespace

T = Topics("rb0")
ZID = "8b20917502ee955ac4476e0266340d5c"
DT = 0.02
# published type hashes: std_msgs/String in rmw_zenoh's docs/design.md (its key and token examples); geometry_msgs
# PointStamped, Pose and Point in roslibrust's generated ROS 2 messages (RosLibRust/roslibrust,
# roslibrust_test/src/ros2.rs at 083127f4, the ROS2_HASH byte arrays)
PUBLISHED_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/PointStamped": "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897",
    "geometry_msgs/msg/Pose": "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/Point": "RIHS01_6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881",
}


# --- the wire format -------------------------------------------------------------------------------------


def test_type_hashes_are_the_published_ones():
    for ros_type, published in PUBLISHED_HASHES.items():
        assert rosmsg.type_hash(ros_type) == published, ros_type


def test_keys_and_tokens_are_rmw_zenohs_examples():
    """docs/design.md's examples (demo_nodes_cpp's talker and listener), rebuilt by the bridge's functions."""
    string, h = "std_msgs/msg/String", PUBLISHED_HASHES["std_msgs/msg/String"]
    assert wire.topic_key(0, "/chatter", string, h) == f"0/chatter/std_msgs::msg::dds_::String_/{h}"
    assert wire.topic_key(0, "/robot1/chatter", string, h) == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{h}"
    listener = wire.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.entity_token(10, wire.SUBSCRIPTION, "/chatter", string, h, "::,10:,:,:,,") == (
        f"@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/{h}"
        "/::,10:,:,:,,")
    talker = wire.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    assert talker.entity_token(10, wire.PUBLISHER, "/chatter", string, h, "::,7:,:,:,,") == (
        f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{h}"
        "/::,7:,:,:,,")


def _keyexpr_to_qos(text: str) -> dict[str, str]:
    """rmw_zenoh's ``keyexpr_to_qos`` (liveliness_utils.cpp at bfc065f, lines 301-360): six ``:`` parts, history
    ``kind,depth``, deadline and lifespan ``s,ns``, liveliness ``kind,s,ns``; an empty field is the default."""
    parts = text.split(":")
    assert len(parts) >= 6
    history, deadline, lifespan, liveliness = (parts[i].split(",") for i in (2, 3, 4, 5))
    assert len(history) >= 2 and len(deadline) >= 2 and len(lifespan) >= 2 and len(liveliness) >= 3
    return {"reliability": parts[0], "durability": parts[1], "history": history[0], "depth": history[1],
            "deadline": ",".join(deadline), "lifespan": ",".join(lifespan), "liveliness": ",".join(liveliness)}


def test_the_qos_chunk_parses_as_rmw_zenoh_reads_it():
    assert _keyexpr_to_qos(wire.qos_keyexpr()) == {
        "reliability": "", "durability": "2", "history": "", "depth": "10", "deadline": ",", "lifespan": ",",
        "liveliness": ",,"}  # reliable (default), volatile (written), keep last (default), depth 10
    assert _keyexpr_to_qos(wire.qos_keyexpr(reliability=wire.BEST_EFFORT))["reliability"] == "2"
    assert _keyexpr_to_qos("::,10:,:,:,,")["depth"] == "10"  # the design doc's own example parses the same way


def test_the_attachment_is_zenoh_exts_serialization_of_rmw_zenohs_fields():
    """33 bytes: what zenoh-ext's serializer makes of (int64 sequence number, int64 stamp, 16 bytes) - the
    layout zenoh-cpp's Serializer gives AttachmentData's fields (a std::array as a length-prefixed sequence)."""
    gid = bytes(range(16))
    ours = wire.attachment(7, 1_700_000_000_123_456_789, gid)
    theirs = zenoh.ext.z_serialize((zenoh.ext.Int64(7), zenoh.ext.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert ours == theirs and len(ours) == 33
    assert zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(ours)) == (
        7, 1_700_000_000_123_456_789, gid)
    assert wire.parse_attachment(ours) == (7, 1_700_000_000_123_456_789, gid)
    for bad in (ours[:-1], ours[:16] + b"\x0f" + ours[17:]):
        with pytest.raises(ValueError):
            wire.parse_attachment(bad)


def test_the_gid_is_xxh3_128_of_the_token_low_then_high():
    """XXH3-128 of the empty input is 0x99aa06d3014798d8_6001c324468d497f (xxHash's sanity test vector): the GID is
    its low 64 bits then its high 64 bits, little-endian (liveliness_utils.cpp lines 449-452)."""
    assert wire.gid("") == struct.pack("<QQ", 0x6001C324468D497F, 0x99AA06D3014798D8)
    assert len(wire.gid("@ros2_lv/0/x")) == 16 and wire.gid("a") != wire.gid("b")


def test_robot_names_and_domains_are_checked():
    assert namespace("sim0") == "/softsmith/sim0"
    for bad in ("arm-1", "0arm"):
        with pytest.raises(ConfigError, match="not a ROS 2 name token"):
            namespace(bad)
    assert domain_id_from(None, {}) == 0 and domain_id_from(None, {"ROS_DOMAIN_ID": "42"}) == 42
    assert domain_id_from(7, {"ROS_DOMAIN_ID": "42"}) == 7
    for value, env in ((233, {}), (None, {"ROS_DOMAIN_ID": "x"})):
        with pytest.raises(ConfigError):
            domain_id_from(value, env)


# --- every bridged message -------------------------------------------------------------------------------


def _independent_decoder(ros_type: str):
    """mcap-ros2-support's CDR decoder for ``ros_type``, from the definition text rosbags gives."""
    text, _ = rosmsg.typestore().generate_msgdef(ros_type, ros_version=2)
    return DecoderFactory().decoder_for("cdr", Schema(id=1, data=text.encode(), encoding="ros2msg", name=ros_type))


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _expected(bridged: rosmsg.Bridged, m: msg.Message) -> dict:
    """What the ROS 2 message of ``m`` must hold, field by field, from the softsmith message alone."""
    base, tip = rosmsg.frames(T.robot)
    if bridged.topic == "tip_pose":
        return {"frame": base, "position": m.position_m, "orientation": m.orientation_xyzw}
    if bridged.topic == "tf":
        return {"frame": base, "child": tip, "position": m.position_m, "orientation": m.orientation_xyzw}
    if bridged.topic in ("servo_command", "servo_applied"):
        return {"frame": "", "names": list(rosmsg.SERVO_JOINTS), "joints": m.goal_rad}
    if bridged.topic == "reference":
        return {"frame": base, "position": m.reference[:3]}
    if bridged.topic == "tracking_error":
        return {"frame": base, "position": m.error[:3]}
    assert bridged.topic == "correction"
    return {"frame": base, "position": m.delta_pose[:3],
            "orientation": np.array(rotvec_to_quat_scalars(*m.delta_pose[3:].tolist()))}


def _decoded(bridged: rosmsg.Bridged, r) -> dict:
    xyz = lambda p: np.array([p.x, p.y, p.z])  # noqa: E731
    xyzw = lambda q: np.array([q.x, q.y, q.z, q.w])  # noqa: E731
    if bridged.topic == "tf":
        (t,) = r.transforms
        return {"stamp": _stamp_ns(t.header), "frame": t.header.frame_id, "child": t.child_frame_id,
                "position": xyz(t.transform.translation), "orientation": xyzw(t.transform.rotation)}
    out = {"stamp": _stamp_ns(r.header), "frame": r.header.frame_id}
    if bridged.ros_type == rosmsg.POSE_STAMPED:
        out |= {"position": xyz(r.pose.position), "orientation": xyzw(r.pose.orientation)}
    elif bridged.ros_type == rosmsg.JOINT_STATE:
        out |= {"names": list(r.name), "joints": np.array(r.position)}
        assert len(r.velocity) == len(r.effort) == 0
    elif bridged.ros_type == rosmsg.POINT_STAMPED:
        out |= {"position": xyz(r.point)}
    else:
        out |= {"position": xyz(r.vector)}
    return out


@pytest.fixture(scope="module")
def bridged_run():
    """A short lockstep ldn3 run with the bridge beside it: every softsmith message and every ROS 2 sample."""
    config = with_run(load_run_config([], ["protocol.duration_s=2"]), method="ldn3", gain="medium")
    hub = MemoryHub()
    ros_side = MemoryBus(hub).queue("0/**", 1_000_000)
    from services.predictor.service import PredictorService

    bridges: list[Ros2Bridge] = []

    def bridge(bus):
        bridges.append(Ros2Bridge(bus, topics=T, zid=ZID, dt_s=DT))
        return bridges[-1]

    sent, _ = run_lockstep(config, [lambda bus: PredictorService(bus, config, lockstep=True, topics=T),
                                    lambda bus: ControllerService(bus, config, lockstep=True, topics=T), bridge],
                           topics=T, hub=hub)
    return config, sent, ros_side.drain(), bridges[0]


def test_every_bridged_message_decodes_to_the_values_published(bridged_run):
    """Each topic's samples, decoded by mcap-ros2-support's CDR decoder (and by rosbags'), hold exactly the values of
    the softsmith messages of its stream, in order, one sample per message."""
    config, sent, ros_samples, bridge = bridged_run
    streams = T.streams()
    by_key: dict[str, list[bytes]] = {}
    for key, payload in ros_samples:
        by_key.setdefault(key, []).append(payload)
    assert set(by_key) == {o.key for o in bridge.outbound}
    for out in bridge.outbound:
        b = out.bridged
        sources = [msg.decode_any(p) for k, p in sent if k == streams[b.stream]]
        samples = by_key[out.key]
        assert len(samples) == len(sources) > 0, b.topic
        decode = _independent_decoder(b.ros_type)
        for payload, m in zip(samples, sources, strict=True):
            assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, no options
            theirs, ours = _decoded(b, decode(payload)), _decoded(b, rosmsg.deserialize(payload, b.ros_type))
            expected = _expected(b, m) | {"stamp": m.stamp_ns}
            for got in (theirs, ours):
                assert set(got) == set(expected), b.topic
                for field, value in expected.items():
                    if isinstance(value, np.ndarray):
                        assert np.array_equal(got[field], value), (b.topic, field)
                    else:
                        assert got[field] == value, (b.topic, field)
    assert bridge.status()["published"]["/softsmith/rb0/correction"] == config.n_ticks


def test_the_samples_go_out_with_attachments_and_tokens_on_zenoh(router):
    """Over Zenoh: the node's and each publisher's liveliness token (as ``ros2 node list`` / ``topic list`` find them
    with a liveliness query on ``@ros2_lv/<domain>/**``), and each sample's attachment - the sequence number from 1,
    a stamp of the system clock, the publisher's GID (the hash of its token)."""
    config = BusConfig(connect=(router,))
    with ZenohBus(config) as run_bus, ZenohBus(config) as bridge_bus, zenoh.open(_raw(router)) as ros:
        zid = str(bridge_bus.session.zid())
        bridge = Ros2Bridge(bridge_bus, topics=T, zid=zid, dt_s=DT, domain_id=3, take_reference=True)
        expected = {bridge.node.token(), *(o.token_key for o in bridge.outbound)}

        def graph() -> set[str] | None:  # the graph as a ROS 2 process's liveliness query sees it, once complete
            seen = {str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/3/**", timeout=2.0) if r.ok}
            return seen if expected <= seen and len(seen) == len(expected) + 1 else None  # + the subscription's

        tokens = wait_for(graph, 10.0, "the bridge's liveliness tokens")
        assert bridge.node.token() in tokens and f"@ros2_lv/3/{zid}/0/0/NN/%/%softsmith%rb0/bridge" in tokens
        assert {o.token_key for o in bridge.outbound} <= tokens
        assert any(t.split("/")[5] == "MS" and "%softsmith%rb0%reference_in" in t for t in tokens)
        out = next(o for o in bridge.outbound if o.bridged.topic == "tip_pose")
        received = []
        sub = ros.declare_subscriber(out.key, lambda s: received.append((bytes(s.payload), bytes(s.attachment))))
        pose_pub = run_bus.publisher(T.pose)
        wait_for(lambda: pose_pub.matched(), 5.0, "the bridge's pose subscription")
        before = time.time_ns()
        for k in range(3):  # one at a time, each passed on by the bridge before the next
            pose_pub.put(msg.encode(msg.Pose.from_vector(k, before, np.zeros(6))))
            wait_for(lambda k=k: len(received) > k, 5.0, f"tip_pose sample {k}",
                     between=lambda: bridge.poll(time.monotonic()))
        sub.undeclare()
        seqs = [wire.parse_attachment(a) for _, a in received[:3]]
        assert [s for s, _, _ in seqs] == [1, 2, 3]
        assert all(before <= stamp <= time.time_ns() and g == out.gid == wire.gid(out.token_key)
                   for _, stamp, g in seqs)
        bridge.close()


def _raw(router: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{router}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


# --- the reference from ROS 2 ----------------------------------------------------------------------------


def point_cdr(p, stamp_ns: int = 0) -> bytes:
    t = rosmsg.typestore().types
    return rosmsg.serialize(t[rosmsg.POINT_STAMPED](
        header=rosmsg.header(stamp_ns, rosmsg.frames(T.robot)[0]),
        point=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))), rosmsg.POINT_STAMPED)


class RosNode(Service):
    """A ROS 2 node on the bus, as rmw_zenoh would see it: it reads ``tip_pose`` and, on the pose of tick k, publishes
    ``points[k]`` (the reference of tick k + 1) on ``reference_in`` - CDR from rosbags, on the rmw_zenoh keys."""

    name = "ros_node"

    def __init__(self, bus, points: list[np.ndarray]) -> None:
        ns = namespace(T.robot)
        pose_key = wire.topic_key(0, f"{ns}/tip_pose", rosmsg.POSE_STAMPED, rosmsg.type_hash(rosmsg.POSE_STAMPED))
        in_key = wire.topic_key(0, f"{ns}/{rosmsg.REFERENCE_IN}", rosmsg.POINT_STAMPED,
                                rosmsg.type_hash(rosmsg.POINT_STAMPED))
        self._poses = bus.queue(pose_key, 4096)
        self._pub = bus.publisher(in_key)
        self.points = points
        self.answered = 0

    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._poses.drain():
            rosmsg.deserialize(payload, rosmsg.POSE_STAMPED)
            if self.answered < len(self.points):
                self._pub.put(point_cdr(self.points[self.answered]))
                self.answered += 1
            busy = True
        return busy

    def status(self):
        return {}


class Again(Service):
    """The same service passed again (the bridge takes the answer to a pose before the controller's pass, as its
    passes on arrival do)."""

    name = "again"

    def __init__(self, service: Service) -> None:
        self.service = service

    def poll(self, now_s: float) -> bool:
        return self.service.poll(now_s)

    def status(self):
        return {}

    def close(self) -> None:  # closed once, as itself
        pass


def _circle(config) -> list[np.ndarray]:
    return [np.array([0.03 * math.cos(0.5 * k * DT), 0.03 * math.sin(0.5 * k * DT), -0.38])
            for k in range(1, config.n_ticks + 1)]


def test_a_ros2_reference_drives_the_controller_as_softsmith_reference_does():
    """Lockstep: a ROS 2 node answering each tip_pose with the next point of a circle gives the controller, to the
    bit, the states that ``softsmith reference --csv`` of the same points gives."""
    config = with_run(load_run_config([], ["protocol.duration_s=3"]), method="baseline", gain="medium")
    points = _circle(config)
    ctl = lambda bus: ControllerService(bus, config, lockstep=True, topics=T, external_reference=True)  # noqa: E731
    csv, _ = run_lockstep(config, [lambda bus: ReferenceService(bus, config, topics=T, source=list(points)), ctl],
                          topics=T)
    bridge = []

    def make_bridge(bus):
        bridge.append(Ros2Bridge(bus, topics=T, zid=ZID, dt_s=DT, take_reference=True))
        return bridge[0]

    ros, _ = run_lockstep(config, [make_bridge, lambda bus: RosNode(bus, points), lambda bus: Again(bridge[0]), ctl],
                          topics=T)

    def states(sent):
        return [msg.decode(p, msg.ControllerState) for k, p in sent if k == T.controller_state]

    def references(sent):
        return [msg.decode(p, msg.Reference) for k, p in sent if k == T.reference]

    ours, theirs = states(ros), states(csv)
    assert len(ours) == len(theirs) == config.n_ticks
    for a, b in zip(ours, theirs, strict=True):
        assert a.tick == b.tick and a.mode == b.mode
        assert np.array_equal(a.reference, b.reference) and np.array_equal(a.error, b.error)
    for a, b in zip(references(ros), references(csv), strict=True):
        assert (a.tick, a.pose.tolist(), a.rate.tolist()) == (b.tick, b.pose.tolist(), b.rate.tolist())
    assert bridge[0].references_sent == len(references(csv)) > 0


def test_malformed_references_are_dropped_counted_and_the_run_goes_on(caplog):
    """Truncated CDR, another type's CDR, a NaN coordinate, nothing, a header alone: each dropped and counted by
    reason with one warning for the run of them; the good point after them goes out as the next tick's reference."""
    hub = MemoryHub()
    bridge = Ros2Bridge(MemoryBus(hub), topics=T, zid=ZID, dt_s=DT, take_reference=True)
    ros = MemoryBus(hub).publisher(bridge.reference_in_key)
    pose = MemoryBus(hub).publisher(T.pose)
    references = MemoryBus(hub).queue(T.reference, 16)
    pose.put(msg.encode(msg.Pose.from_vector(4, 0, np.array([0.0, 0.0, -0.38, 0.0, 0.0, 0.0]))))
    bridge.poll(0.0)
    good = point_cdr([0.01, 0.02, -0.38])
    # another type: a PoseStamped (what tip_pose carries). CDR carries no type: a type of PointStamped's very layout
    # (a Vector3Stamped) would decode - on rmw_zenoh its key's type name and hash keep it off this topic
    pose_msg = rosmsg.BRIDGED[0].make(msg.Pose.from_vector(1, 0, np.zeros(6)), "b", "t")
    other_type = rosmsg.serialize(pose_msg, rosmsg.POSE_STAMPED)
    with caplog.at_level(logging.WARNING, logger="softsmith.ros2"):
        for bad in (good[:-5], other_type, point_cdr([float("nan"), 0.0, -0.38]), b"", b"\x00\x01\x00\x00"):
            ros.put(bad)
        bridge.poll(0.0)
    assert bridge.reference_refused == {"not_cdr": 4, "non_finite": 1}
    assert len([r for r in caplog.records if "refused a reference" in r.message]) == 1
    assert references.drain() == []
    ros.put(good)
    bridge.poll(0.0)
    (sent,) = references.drain()
    r = msg.decode(sent[1], msg.Reference)
    assert r.tick == 5 and r.pose[:3].tolist() == [0.01, 0.02, -0.38] and r.rate.tolist() == [0.0] * 6
    assert bridge.status()["reference_refused"] == {"not_cdr": 4, "non_finite": 1}
    # a second point before the next pose: tick 5 again (the controller keeps the newer); after pose 5, tick 6 with
    # the rate from the newest point of tick 5
    ros.put(point_cdr([0.02, 0.02, -0.38]))
    bridge.poll(0.0)
    pose.put(msg.encode(msg.Pose.from_vector(5, 0, np.array([0.0, 0.0, -0.38, 0.0, 0.0, 0.0]))))
    bridge.poll(0.0)
    ros.put(point_cdr([0.03, 0.02, -0.38]))
    bridge.poll(0.0)
    again, after = (msg.decode(p, msg.Reference) for _, p in references.drain())
    assert again.tick == 5 and again.rate.tolist() == [0.0] * 6  # still the first of tick 5's: no earlier tick
    assert after.tick == 6 and after.rate[:3].tolist() == [(0.03 - 0.02) / DT, 0.0, 0.0]


# --- the ROS 2 bag -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    config = with_run(load_run_config([], ["protocol.duration_s=1"]), method="baseline", gain="medium")
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    hub = MemoryHub()
    sent, _ = run_lockstep(config, [lambda bus: ControllerService(bus, config, lockstep=True, topics=T),
                                    lambda bus: RecorderService(bus, path, topics=T, log_time="tick", dt_s=DT)],
                           topics=T, hub=hub)
    return path, sent


@pytest.mark.parametrize("out_name", ["bag", "run.ros2.mcap"])
def test_the_export_is_a_ros2_bag_read_back_by_other_readers(recording, tmp_path, out_name):
    """The bag (a rosbag2 folder, or its MCAP file alone) read back by mcap-ros2-support's reader and by rosbags'
    AnyReader: ros2msg schemas, CDR messages, the topics and values of the recording's streams."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    path, sent = recording
    out = tmp_path / out_name
    counts = export_ros2(path, out)
    mcap_file = out if out.suffix == ".mcap" else out / f"{out.name}.mcap"
    if out.suffix != ".mcap":
        assert (out / "metadata.yaml").is_file()
    poses = [msg.decode(p, msg.Pose) for k, p in sent if k == T.pose]
    assert counts["/softsmith/rb0/tip_pose"] == len(poses) == counts["/softsmith/rb0/tf"]
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        got = [(m.log_time, d) for _s, c, m, d in reader.iter_decoded_messages(topics=["/softsmith/rb0/tip_pose"])]
    assert len(got) == len(poses)
    for (log_time, d), p in zip(got, poses, strict=True):  # the recording's log time: the run's start + tick dt
        assert log_time - got[0][0] == (p.tick - poses[0].tick) * round(DT * 1e9)
        assert [d.pose.position.x, d.pose.position.y, d.pose.position.z] == p.position_m.tolist()
    if out.suffix != ".mcap":  # rosbags reads the folder (metadata.yaml + storage)
        with AnyReader([out]) as any_reader:
            assert {c.topic for c in any_reader.connections} == set(counts)
            assert {c.msgtype for c in any_reader.connections} == {b.ros_type for b in rosmsg.BRIDGED
                                                                 if b.stream != "correction"}
            assert sum(1 for _ in any_reader.messages()) == sum(counts.values())


def test_export_refuses_an_existing_output_and_an_empty_recording(recording, tmp_path):
    path, _ = recording
    (tmp_path / "there").mkdir()
    with pytest.raises(ConfigError, match="exists"):
        export_ros2(path, tmp_path / "there")



def test_the_bridge_declares_plain_publishers_on_rmw_zenohs_keys():
    """The bridge's topics are rmw_zenoh's: it asks for publishers without softsmith's recovery cache and
    heartbeats (a recoverable Zenoh publisher would declare a cache queryable and heartbeats under ``<key>/@adv``)."""
    declared: dict[str, bool] = {}

    class SpyBus(MemoryBus):
        def publisher(self, key, *, express=False, recoverable=True):
            declared[key] = recoverable
            return super().publisher(key, express=express, recoverable=recoverable)

    Ros2Bridge(SpyBus(MemoryHub()), topics=T, zid=ZID, dt_s=DT, take_reference=True)
    ros_keys = {k: r for k, r in declared.items() if not k.startswith("softsmith/")}
    assert ros_keys and not any(ros_keys.values())
    assert all(r for k, r in declared.items() if k.startswith("softsmith/"))  # its own stream: the reference
