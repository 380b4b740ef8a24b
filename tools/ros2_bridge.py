"""harvestnet-tap ros2: the pipeline's decisions, θ and round metrics as ROS 2 topics over rmw_zenoh,
so that `ros2 topic list` and `ros2 topic echo` on the robot see them beside its own topics.

Each message goes out as a std_msgs/msg/String holding its JSON form (bus/records.py `to_json`)
on `<namespace>/decisions` (each sampler's decisions), `<namespace>/theta` (the tuner's θ) and
`<namespace>/metrics` (the trainer's held-out figures per round). The bridge is one ROS node
(`--node`) with a publisher on each, on the robot's router (`--ros-connect`) and ROS domain
(`--domain-id`), declared by rmw_zenoh's liveliness tokens (harvestnet/rmw_zenoh.py). It only
listens on the pipeline's bus; a message it cannot decode is counted and dropped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass

import zenoh
import zenoh.ext as zx

from harvestnet import rmw_zenoh, ros2
from harvestnet.bus import keys, qos, schemas
from harvestnet.bus.codec import MalformedMessage, decode_all
from harvestnet.bus.records import to_json
from harvestnet.bus.schemas import Schema
from harvestnet.tools.client import (
    Bus,
    Mailbox,
    Stopper,
    ToolError,
)

HELP = "the decisions, θ and round metrics as ROS 2 topics (rmw_zenoh), for ros2 topic echo"
# A late `ros2 topic echo` gets the θ in force and every round's metrics: those two are transient
# local, as rmw_zenoh serves that (an advanced publisher's cache); decisions are a stream.
_STREAM = rmw_zenoh.QoS()
_LATEST = rmw_zenoh.QoS(durability=rmw_zenoh.TRANSIENT_LOCAL, depth=1)
_ROUNDS = rmw_zenoh.QoS(durability=rmw_zenoh.TRANSIENT_LOCAL, depth=100)
NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class Bridged:
    topic: str  # under the namespace
    kind: str  # the stage kind that publishes it
    port: str
    schema: Schema
    qos: rmw_zenoh.QoS


BRIDGED = (
    Bridged("decisions", "sampler", "decisions", schemas.DECISION, _STREAM),
    Bridged("theta", "threshold_tuner", "params", schemas.PARAMS, _LATEST),
    Bridged("metrics", "trainer", "metrics", schemas.METRICS, _ROUNDS),
)


class RosPublisher:
    """One ROS 2 publisher of std_msgs/msg/String as rmw_zenoh makes it: its data key, its token,
    and each message's attachment (sequence number from 1, publish time, gid)."""

    def __init__(self, session, domain_id: int, zid: str, entity_id: int, node: str, topic: str, q):
        type_hash = ros2.type_hash(ros2.STRING)
        self.topic = topic
        self.key = rmw_zenoh.topic_key(domain_id, topic, ros2.STRING, type_hash)
        token = rmw_zenoh.endpoint_token(
            rmw_zenoh.PUBLISHER,
            domain_id,
            zid,
            0,
            entity_id,
            node,
            topic,
            ros2.STRING,
            type_hash,
            q,
        )
        # rmw_zenoh hashes the token with XXH3-128; any 16 bytes unique to the publisher will do,
        # as readers only compare gids
        self.gid = hashlib.blake2b(token.encode(), digest_size=rmw_zenoh.GID_BYTES).digest()
        # rmw_zenoh's choices (rmw_publisher_data.cpp): drop under congestion unless keep-all
        options = dict(
            reliability=zenoh.Reliability.RELIABLE
            if q.reliability == rmw_zenoh.RELIABLE
            else zenoh.Reliability.BEST_EFFORT,
            congestion_control=zenoh.CongestionControl.BLOCK
            if q.history == rmw_zenoh.KEEP_ALL
            else zenoh.CongestionControl.DROP,
        )
        if q.durability == rmw_zenoh.TRANSIENT_LOCAL:
            self._pub = zx.declare_advanced_publisher(
                session,
                self.key,
                cache=zx.CacheConfig(max_samples=q.depth),
                publisher_detection=True,
                sample_miss_detection=zx.MissDetectionConfig(sporadic_heartbeat=0.5),
                **options,
            )
        else:
            self._pub = zx.declare_advanced_publisher(session, self.key, **options)
        self._token = session.liveliness().declare_token(token)
        self.seq = 0

    def put(self, text: str) -> None:
        self.seq += 1
        msg = ros2.typestore().types[ros2.STRING](data=text)
        attachment = rmw_zenoh.Attachment(self.seq, time.time_ns(), self.gid)
        self._pub.put(ros2.serialize(msg), attachment=attachment.to_bytes())

    def undeclare(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


def ros_session(connect: list[str], timeout_s: float) -> zenoh.Session:
    cfg = rmw_zenoh.client_config(connect)
    cfg.insert_json5("timestamping/enabled", "true")  # the transient-local caches stamp samples
    cfg.insert_json5("connect/timeout_ms", json.dumps(int(timeout_s * 1000)))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError:
        raise ToolError(
            f"no Zenoh router answered at {', '.join(connect)} within {timeout_s:g} s: is the "
            "robot's rmw_zenohd running there (--ros-connect)?"
        ) from None


def sources(bus: Bus, bridged: Bridged) -> list[str]:
    """The keys a bridged topic's messages come from: each stage of its kind's port (any stage's
    of that port name without a topology)."""
    if bus.topo is None:
        return [keys.pipeline_wildcard(bus.pipeline, bridged.port)]
    return [st.outputs[bridged.port] for st in bus.topo.stages.values() if st.kind == bridged.kind]


def cmd_ros2(session: zenoh.Session, bus: Bus, args: argparse.Namespace, stop: Stopper) -> int:
    try:
        namespace = rmw_zenoh.topic_name(args.namespace).rstrip("/")
    except ValueError as exc:
        raise ToolError(f"--namespace: {exc}") from None
    if not NODE_NAME.fullmatch(args.node):
        raise ToolError(f"--node {args.node!r}: a ROS 2 node name is letters, digits and '_'")
    domain = _domain(args.domain_id)
    connect = args.ros_connect or [rmw_zenoh.ROUTER]
    ros = ros_session(connect, args.connect_timeout)
    zid = str(ros.info.zid())
    node = ros.liveliness().declare_token(rmw_zenoh.node_token(domain, zid, 0, args.node))
    mailbox = Mailbox()
    routes: list[tuple[zenoh.KeyExpr, Bridged, RosPublisher]] = []
    publishers: list[RosPublisher] = []
    subscribers = []
    counts = dict.fromkeys((b.topic for b in BRIDGED), 0)
    malformed = 0
    try:
        for entity_id, b in enumerate(BRIDGED, start=1):
            topic = f"{namespace}/{b.topic}"
            pub = RosPublisher(ros, domain, zid, entity_id, args.node, topic, b.qos)
            publishers.append(pub)
            for key in sources(bus, b):
                routes.append((zenoh.KeyExpr(key), b, pub))
                subscribers.append(_subscribe(session, key, b.schema, mailbox.callback()))
        print(
            f"[ros2] node /{args.node}, ROS domain {domain}, at {', '.join(connect)}: "
            + ", ".join(f"{pub.topic} from {key}" for key, _, pub in routes),
            flush=True,
        )
        while not stop:
            item = mailbox.get(0.1)
            if item is None:
                continue
            here = zenoh.KeyExpr(item.key)
            b, pub = next((b, p) for k, b, p in routes if k.intersects(here))
            try:
                messages, bad = decode_all(item.payload, b.schema)
            except MalformedMessage:
                messages, bad = [], [None]
            malformed += len(bad)
            for msg in messages:
                pub.put(json.dumps(to_json(msg)))
                counts[b.topic] += 1
    finally:
        for sub in subscribers:
            sub.undeclare()
        for pub in publishers:
            pub.undeclare()
        node.undeclare()
        ros.close()
    print(
        "[ros2] bridged "
        + ", ".join(f"{n} {t}" for t, n in counts.items())
        + f"; dropped {malformed} malformed",
        flush=True,
    )
    return 0


def _domain(given: int | None) -> int:
    """--domain-id, else $ROS_DOMAIN_ID as ROS 2 reads it (unset or empty: 0)."""
    text = os.environ.get("ROS_DOMAIN_ID", "").strip() if given is None else str(given)
    if text and not text.isdigit():
        source = "--domain-id" if given is not None else "$ROS_DOMAIN_ID"
        raise ToolError(f"{source}: {text!r} is not a ROS domain id (a number >= 0)")
    return int(text or 0)


def _subscribe(session, key: str, schema: Schema, callback):
    delivery = qos.delivery_of(schema)
    if delivery.qos == "state":  # θ: the one in force arrives at once
        history = zx.HistoryConfig(detect_late_publishers=True, max_samples=delivery.history)
        return zx.declare_advanced_subscriber(session, key, callback, history=history)
    return session.declare_subscriber(key, callback)


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("the ROS 2 side")
    g.add_argument(
        "--ros-connect",
        action="append",
        metavar="ENDPOINT",
        help=f"the robot's Zenoh router, rmw_zenohd (default {rmw_zenoh.ROUTER})",
    )
    g.add_argument("--domain-id", type=int, help="the ROS domain (default $ROS_DOMAIN_ID, else 0)")
    g.add_argument("--namespace", default="/harvestnet", help="the topics' (default /harvestnet)")
    g.add_argument(
        "--node", default="harvestnet", help="the bridge's node name (default harvestnet)"
    )
