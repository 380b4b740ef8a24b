"""harvestnet-tap ros2 (tools/ros2_bridge.py): the pipeline's decisions and θ as ROS 2 topics, read
back as rmw_zenoh would: the graph from its liveliness tokens, the messages on their keys with
their attachments, θ by a late transient-local subscriber. No ROS install."""

import json
import signal

import pytest
import zenoh
import zenoh.ext as zx
from conftest import Running, wait_for

from harvestnet import rmw_zenoh, ros2
from harvestnet.bus import schemas
from harvestnet.bus.codec import encode, encode_batch
from harvestnet.stages.testing import make

pytestmark = pytest.mark.integration

DECISIONS = "harvestnet/r2b/robot/sampler/decisions"
PARAMS = "harvestnet/r2b/cloud/tuner/params"
GRAPH = "@ros2_lv/0/**"  # the ROS graph of domain 0, as rmw_zenoh asks for it


def _key(topic: str) -> str:
    return rmw_zenoh.topic_key(0, topic, ros2.STRING, ros2.type_hash(ros2.STRING))


def _text(sample: zenoh.Sample) -> tuple[dict, rmw_zenoh.Attachment]:
    attachment = rmw_zenoh.Attachment.parse(sample.attachment.to_bytes())
    msg = ros2.deserialize(sample.payload.to_bytes(), ros2.STRING)
    return json.loads(msg.data), attachment


def test_decisions_and_theta_reach_ros_topics_with_their_tokens(bus):
    theta = bus.publisher(PARAMS, "state")  # in force before the bridge starts
    theta.put(encode(schemas.PARAMS, **make.params(version=3, threshold=0.42)))
    bridge = Running(
        "-m",
        "harvestnet.tools.tap",
        "ros2",
        *("--connect", bus.endpoint, "--pipeline", "r2b", "--ros-connect", bus.endpoint),
    )
    decisions: list = []
    thetas: list = []
    subs = [bus.session.declare_subscriber(_key("/harvestnet/decisions"), decisions.append)]
    try:
        bridge.expect("[ros2] node /harvestnet", timeout=20)
        tokens: list[str] = []

        def graph() -> list[str]:
            tokens[:] = {str(r.ok.key_expr) for r in bus.session.liveliness().get(GRAPH) if r.ok}
            return tokens

        assert wait_for(lambda: len(graph()) == 4, 10), tokens  # the node and its 3 publishers
        zid = tokens[0].split("/")[2]
        assert rmw_zenoh.node_token(0, zid, 0, "harvestnet") in tokens
        published = {t.split("/")[9]: t.split("/")[10:] for t in tokens if "/MP/" in t}
        string = [rmw_zenoh.dds_type(ros2.STRING), ros2.type_hash(ros2.STRING)]
        assert published == {
            "%harvestnet%decisions": [*string, "::,:,:,:,,"],
            "%harvestnet%theta": [*string, ":1:,1:,:,:,,"],
            "%harvestnet%metrics": [*string, ":1:,100:,:,:,,"],
        }
        # a late transient-local reader, as rmw_zenoh makes one, gets the θ in force
        history = zx.HistoryConfig(detect_late_publishers=True, max_samples=1)
        subs.append(
            zx.declare_advanced_subscriber(
                bus.session, _key("/harvestnet/theta"), thetas.append, history=history
            )
        )
        assert wait_for(lambda: thetas, 10), bridge.out
        body, attachment = _text(thetas[0])
        assert (body["schema"], body["version"], body["threshold"]) == (
            "harvestnet.Params",
            3,
            0.42,
        )
        assert attachment.sequence_number == 1
        out = bus.publisher(DECISIONS)
        batch = [make.decision(seq=s, score=0.1 * s) for s in (0, 1)]
        out.put(encode_batch(schemas.DECISION, batch))
        out.put(b"\x93not msgpack of a decision")
        assert wait_for(lambda: len(decisions) == 2, 10), bridge.out
        received = [_text(s) for s in decisions]
        assert [(b["seq"], b["score"], a.sequence_number) for b, a in received] == [
            (0, 0.0, 1),
            (1, 0.1, 2),
        ]
        assert received[0][1].gid == received[1][1].gid != attachment.gid  # one per publisher
        assert bridge.stop(timeout=10, sig=signal.SIGINT) == 0, bridge.out
        assert "bridged 2 decisions, 1 theta, 0 metrics; dropped 1 malformed" in bridge.out
        # gone from the ROS graph with it
        assert wait_for(lambda: not graph(), 5), tokens
    finally:
        for sub in subs:
            sub.undeclare()
        bridge.kill()
