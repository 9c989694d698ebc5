"""rmw_zenoh's wire format, as the ROS 2 bridge (``softsmith ros2``) speaks it: key expressions, liveliness tokens,
the publisher id and the attachment of each sample. Pure: strings and bytes, no Zenoh import.

What it follows, in rmw_zenoh (``ros2/rmw_zenoh``, ``rmw_zenoh_cpp``; the version each file was read at is named):

- ``docs/design.md`` (at 2feea92b), sections "Topic and Service name mapping to Zenoh key expressions" and
  "Graph Cache": a topic's key is ``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>``, the type name
  the DDS one (``std_msgs::msg::dds_::String_``), the hash REP 2011's RIHS01; a node's liveliness token is
  ``@ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node_name>``, a publisher's or
  subscription's ``@ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<MP|MS>/<enclave>/<namespace>/
  <node_name>/<topic>/<type_name>/<type_hash>/<qos>``, every name mangled (``/`` -> ``%``);
- ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (lines of the rolling branch at bfc065f, 2024-10-16):
  ``TopicInfo::TopicInfo`` lines 85-91 (the topic key, the name's leading and trailing ``/`` stripped by
  ``strip_slashes``, lines 59-71), the token's chunks ``enum KeyexprIndex`` lines 98-112 and the constants lines
  120-129 (``@ros2_lv``, ``NN``/``MP``/``MS``, ``%``, ``:`` and ``,``), ``qos_to_keyexpr`` lines 237-298 (a field
  equal to the default is left empty), ``Entity::Entity`` lines 409-443 (the token: the chunks joined by ``/``)
  and 446-452 (the entity's GID: XXH3-128 of the token key, low 64 bits then high 64 bits, each in the machine's
  byte order - little-endian on every platform ROS 2 ships for), ``mangle_name`` lines 656-667;
- ``rmw_zenoh_cpp/src/detail/qos.cpp``: the defaults ``qos_to_keyexpr`` leaves out (reliable, keep last, depth
  42, infinite deadline, lifespan and lease, automatic liveliness). Durability's default differs between
  versions (transient local at bfc065f, line 29; volatile at 13225454), so the bridge always writes it;
- ``rmw_zenoh_cpp/src/detail/attachment_helpers.cpp`` (at 534747dc, the Zenoh 1.x form):
  ``AttachmentData::serialize_to_zbytes`` lines 67-74 - the sequence number (int64), the source timestamp (int64,
  ns) and the publisher's GID (``std::array<uint8_t, 16>``) through ``zenoh::ext::Serializer``; zenoh-cpp's
  ``include/zenoh/api/ext/serialization.hxx`` (at 8efbd20e) writes an int64 as 8 little-endian bytes and a
  ``std::array`` as a sequence: its length (LEB128) then the elements. So 33 bytes: seq, stamp, ``0x10``, GID;
- ``rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp`` (at 3e19ec73), ``PublisherData::publish``: a sample is the
  CDR bytes as serialized (encapsulation header included) put with that attachment, the sequence number starting
  at 1 (the constructor's ``sequence_number_(1)``), the stamp the system clock in ns.

The mirror fetched of ``ros2/rmw_zenoh`` (rolling at bfc065f) predates rmw_zenoh's port to Zenoh 1.x: its
attachment is the older key/value form, which a Zenoh 1.x session cannot exchange anyway. The bridge follows
the Zenoh 1.x form above (rmw_zenoh 0.2.x - Jazzy - and later).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

from common.errors import ConfigError

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
#: the GID's size (RMW_GID_STORAGE_SIZE)
GID_SIZE = 16
#: rmw_qos_*_policy values (rmw/types.h) the bridge advertises
RELIABLE, BEST_EFFORT = 1, 2
VOLATILE = 2
#: the depth of the bridge's publishers and subscription (KEEP_LAST)
DEPTH = 10
_ATTACHMENT = struct.Struct("<qqB")
#: a ROS 2 name token (design.ros2.org "Topic and Service name mapping"): letters, digits, underscores, not
#: starting with a digit
_ROS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def check_ros_name(name: str, what: str) -> str:
    """``name`` if it is a valid token of a ROS 2 name, else ConfigError (a robot called ``arm-1`` has no ROS 2
    namespace: ROS 2 names take letters, digits and ``_``, and no digit first)."""
    if not isinstance(name, str) or not _ROS_TOKEN.fullmatch(name):
        raise ConfigError(f"{what} {name!r} is not a ROS 2 name token: use letters, digits and '_', not starting "
                          "with a digit (the ROS 2 bridge names its topics /softsmith/<robot>/...)")
    return name


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_`` (the DDS name rmw_zenoh puts
    in its keys and tokens)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A ROS 2 name as one key chunk: every ``/`` replaced by ``%`` (``mangle_name``)."""
    return name.replace("/", "%")


def topic_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The key expression of a topic's samples: ``<domain_id>/<topic without its leading />/<dds type>/<hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def qos_keyexpr(*, reliability: int = RELIABLE, durability: int = VOLATILE, depth: int = DEPTH) -> str:
    """The QoS chunk of a token (``qos_to_keyexpr``): ``reliability:durability:history,depth:deadline_s,deadline_ns:
    lifespan_s,lifespan_ns:liveliness,lease_s,lease_ns`` with the defaults left empty - reliable, keep last,
    infinite durations and automatic liveliness; durability is always written (its default changed between
    rmw_zenoh versions)."""
    rel = "" if reliability == RELIABLE else str(reliability)
    return f"{rel}:{durability}:,{depth}:,:,:,,"


@dataclass(frozen=True)
class Node:
    """One ROS 2 node as rmw_zenoh announces it: its domain, its session's Zenoh id (hex, as Zenoh prints it), its id
    in the session, its namespace (``/softsmith/sim0``) and name; the enclave is the default ``/``."""

    domain_id: int
    zid: str
    node_id: int
    namespace: str
    name: str
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return "/".join([ADMIN_SPACE, str(self.domain_id), self.zid, str(self.node_id), str(entity_id), kind,
                         mangle(self.enclave), mangle(self.namespace), mangle(self.name)])

    def token(self) -> str:
        """The node's liveliness token (its entity id is its node id)."""
        return self._prefix(self.node_id, NODE)

    def entity_token(self, entity_id: int, kind: str, topic: str, ros_type: str, type_hash: str, qos: str) -> str:
        """The liveliness token of a publisher (``MP``) or subscription (``MS``) of this node on ``topic``."""
        if kind not in (PUBLISHER, SUBSCRIPTION):
            raise ValueError(f"entity kind {kind!r}: MP or MS")
        return "/".join([self._prefix(entity_id, kind), mangle(topic), dds_type_name(ros_type), type_hash, qos])


def gid(token: str) -> bytes:
    """An entity's GID: XXH3-128 of its liveliness token, low 64 bits then high 64 bits, little-endian."""
    digest = xxhash.xxh3_128(token.encode()).intdigest()
    low, high = digest & (2**64 - 1), digest >> 64
    return struct.pack("<QQ", low, high)


def attachment(sequence_number: int, source_timestamp_ns: int, publisher_gid: bytes) -> bytes:
    """A sample's attachment: int64 sequence number, int64 source timestamp (ns), then the 16-byte GID as a
    sequence (its length 16 as one LEB128 byte, then the bytes)."""
    if len(publisher_gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(publisher_gid)}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE) + publisher_gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError unless it has that layout."""
    if len(data) != _ATTACHMENT.size + GID_SIZE:
        raise ValueError(f"an rmw_zenoh attachment has {_ATTACHMENT.size + GID_SIZE} bytes, got {len(data)}")
    seq, stamp, length = _ATTACHMENT.unpack_from(data)
    if length != GID_SIZE:
        raise ValueError(f"the GID's length is {length}, not {GID_SIZE}")
    return seq, stamp, bytes(data[_ATTACHMENT.size:])
