"""ROS 2 topics as rmw_zenoh puts them on Zenoh: the one home of its wire format here.

The version followed: rmw_zenoh_cpp as ROS 2 Jazzy and Kilted ship it, on Zenoh 1.x (ros2/rmw_zenoh,
rmw_zenoh_cpp/src/detail/: attachment_helpers.cpp at commit 534747dc, liveliness_utils.cpp at
3411fdec, rmw_publisher_data.cpp at 3e19ec73, type_support_common.cpp at d0ed920a). What it says:

- A topic's data travel on `<domain_id>/<topic without its leading and trailing '/'>/<DDS type
  name>/<type hash>`, e.g. `0/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d...`
  (`topic_key`); a subscriber of the topic hears exactly that key.
- The payload is the message in CDR with its 4-byte encapsulation header (harvestnet/ros2.py).
- The attachment, in zenoh-ext serialization, is the publisher's sequence number (int64 LE, from
  1), the time it published (int64 LE, ns since the epoch: the publish time, not the header
  stamp) and its 16-byte gid as a sequence (LEB128 length, then the bytes): 33 bytes
  (`Attachment`). rmw_zenoh drops a sample that has none.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass

import zenoh

# rmw_zenohd's default endpoint, where a robot's ROS 2 nodes find each other
ROUTER = "tcp/localhost:7447"

# zenoh-ext: int64, int64, then a sequence of 16 uint8 whose length 16 is one LEB128 byte
_ATTACHMENT = struct.Struct("<qqB16s")
GID_BYTES = 16  # RMW_GID_STORAGE_SIZE
_NAME_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_TOPIC = re.compile(rf"/?{_NAME_TOKEN}(/{_NAME_TOKEN})*")
_DDS_TYPE = re.compile(rf"({_NAME_TOKEN}(?:::{_NAME_TOKEN})*)::dds_::({_NAME_TOKEN})_")


def topic_name(name: str) -> str:
    """A ROS 2 topic name made absolute ("camera/image" is "/camera/image": a node in the root
    namespace would resolve it so); ValueError naming the rule it breaks."""
    if not _TOPIC.fullmatch(name):
        raise ValueError(
            f"{name!r} is not a ROS 2 topic name: names separated by '/', each of letters, digits "
            "and '_' and not starting with a digit (no '~' or '{}' substitutions, no trailing '/')"
        )
    return name if name.startswith("/") else f"/{name}"


def dds_type(msgtype: str) -> str:
    """The type's name as rmw_zenoh's keys carry it: sensor_msgs/msg/Image ->
    sensor_msgs::msg::dds_::Image_."""
    *namespace, name = msgtype.split("/")
    return "::".join([*namespace, "dds_", f"{name}_"])


def ros_type(dds: str) -> str:
    """The inverse of dds_type; ValueError where `dds` is not such a name."""
    m = _DDS_TYPE.fullmatch(dds)
    if m is None:
        raise ValueError(f"{dds!r} is not an rmw_zenoh type name (<pkg>::msg::dds_::<Name>_)")
    return f"{m.group(1).replace('::', '/')}/{m.group(2)}"


def topic_key(domain_id: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The key a topic's messages travel on."""
    return f"{domain_id}/{topic_name(topic).strip('/')}/{dds_type(msgtype)}/{type_hash}"


def topic_subscription(domain_id: int, topic: str) -> str:
    """The key expression of a topic's messages of every type and type hash."""
    return f"{domain_id}/{topic_name(topic).strip('/')}/*/*"


@dataclass(frozen=True)
class TopicKey:
    domain_id: int
    topic: str  # absolute: /camera/image_raw
    dds_type: str  # as on the key: sensor_msgs::msg::dds_::Image_
    type_hash: str  # RIHS01_<sha256 hex>

    @property
    def msgtype(self) -> str:
        """The ROS 2 type (sensor_msgs/msg/Image); ValueError where the key's is not a type name."""
        return ros_type(self.dds_type)


def parse_topic_key(key: str) -> TopicKey:
    """A topic key's parts (the type and hash are its last two chunks, the topic the rest);
    ValueError where it has not that form."""
    domain, _, rest = key.partition("/")
    parts = rest.split("/")
    if not domain.isdigit() or len(parts) < 3 or not all(parts):
        raise ValueError(f"{key!r} is not an rmw_zenoh topic key (<domain>/<topic>/<type>/<hash>)")
    return TopicKey(int(domain), "/" + "/".join(parts[:-2]), parts[-2], parts[-1])


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to each message."""

    sequence_number: int  # per publisher, from 1
    source_timestamp_ns: int  # when it was published (ns since the epoch)
    gid: bytes  # the publisher's, 16 bytes

    def to_bytes(self) -> bytes:
        if len(self.gid) != GID_BYTES:
            raise ValueError(f"a gid is {GID_BYTES} bytes, not {len(self.gid)}")
        return _ATTACHMENT.pack(
            self.sequence_number, self.source_timestamp_ns, GID_BYTES, bytes(self.gid)
        )

    @classmethod
    def parse(cls, raw: bytes | None) -> Attachment:
        """ValueError where `raw` is not one. Bytes after the gid are ignored, as rmw_zenoh's own
        reader ignores them."""
        if raw is None:
            raise ValueError("no attachment (rmw_zenoh attaches one to every message)")
        if len(raw) < _ATTACHMENT.size:
            raise ValueError(f"an attachment of {len(raw)} bytes, not {_ATTACHMENT.size}")
        seq, stamp, gid_length, gid = _ATTACHMENT.unpack_from(raw)
        if gid_length != GID_BYTES:
            raise ValueError(f"an attachment whose gid is {gid_length} bytes, not {GID_BYTES}")
        return cls(seq, stamp, gid)


# ---- the ROS graph: liveliness tokens (liveliness_utils.cpp) ------------------------------------

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
# the rmw enums' values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


@dataclass(frozen=True)
class QoS:
    """A topic's QoS as rmw_zenoh carries it in a token; its defaults are rmw_zenoh's (qos.cpp):
    reliable, volatile, keep last 42, no deadline, lifespan or lease (automatic liveliness)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42

    def chunk(self) -> str:
        """`<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
        <liveliness>,<lease s>,<ns>`, each value left out where it is the default: "::,7:,:,:,,"
        is keep last 7. Deadline, lifespan and liveliness are always the defaults here."""
        default = QoS()

        def value(name: str) -> str:
            own = getattr(self, name)
            return "" if own == getattr(default, name) else str(own)

        return (
            f"{value('reliability')}:{value('durability')}:{value('history')},{value('depth')}"
            ":,:,:,,"
        )


def mangle(name: str) -> str:
    """A name inside a token: its '/' as '%' ("/" is "%", "/camera/image" is "%camera%image")."""
    return name.replace("/", "%")


def node_token(domain_id: int, zid: str, node_id: int, node: str, namespace: str = "/") -> str:
    """A node's token, as rclcpp's node declares it (enclave "/")."""
    return "/".join(
        [ADMIN_SPACE, str(domain_id), zid, str(node_id), str(node_id), NODE]
        + [mangle("/"), mangle(namespace), mangle(node)]
    )


def endpoint_token(
    kind: str,
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    node: str,
    topic: str,
    msgtype: str,
    type_hash: str,
    qos: QoS,
    namespace: str = "/",
) -> str:
    """A publisher's (PUBLISHER) or subscription's (SUBSCRIPTION) token: `ros2 topic list` lists
    its topic, `ros2 topic info` its node, and a publisher counts a subscription of its topic,
    type and a compatible QoS as matched (some publish only while one is)."""
    return "/".join(
        [ADMIN_SPACE, str(domain_id), zid, str(node_id), str(entity_id), kind]
        + [mangle("/"), mangle(namespace), mangle(node), mangle(topic_name(topic))]
        + [dds_type(msgtype), type_hash, qos.chunk()]
    )


@dataclass(frozen=True)
class Endpoint:
    """What a publisher's or subscription's token says of its topic."""

    kind: str
    topic: str
    dds_type: str
    type_hash: str
    qos: str  # its QoS chunk, as on the token


def topic_tokens(domain_id: int, kind: str, topic: str | None) -> str:
    """The key expression of every `kind` endpoint's token on a topic (None: on any topic)."""
    return "/".join(
        [ADMIN_SPACE, str(domain_id), "*", "*", "*", kind, "*", "*", "*"]
        + ["*" if topic is None else mangle(topic_name(topic)), "*", "*", "*"]
    )


def parse_endpoint_token(key: str) -> Endpoint:
    """ValueError where `key` is not a publisher's or subscription's token."""
    parts = key.split("/")
    if len(parts) != 13 or parts[0] != ADMIN_SPACE or parts[5] not in (PUBLISHER, SUBSCRIPTION):
        raise ValueError(f"{key!r} is not an rmw_zenoh publisher or subscription token")
    return Endpoint(parts[5], parts[9].replace("%", "/"), parts[10], parts[11], parts[12])


def client_config(connect: list[str]) -> zenoh.Config:
    """A Zenoh client of the robot's router (rmw_zenohd) at `connect`, without multicast scouting
    (rmw_zenoh's nodes find each other through the router, and so do we)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg
