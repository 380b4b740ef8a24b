"""The ros2 source: a live ROS 2 image topic as rmw_zenoh puts it on Zenoh. No ROS install: a plain
Zenoh session on a loopback router publishes CDR messages with rmw_zenoh's attachment on its keys
(harvestnet/rmw_zenoh.py), as an rmw_zenoh publisher would."""

import signal
import threading
import time

import cv2
import numpy as np
import pytest
import zenoh
from conftest import launch, start_stage, wait_for
from pydantic import ValidationError
from source_files import needs
from zenoh.ext import Int64, z_serialize

from harvestnet import rmw_zenoh, ros2, topology
from harvestnet.bus import keys, schemas
from harvestnet.images import decode_image, encode_image
from harvestnet.sources import parse_source_spec
from harvestnet.sources.ros2 import QUEUE_FRAMES, Ros2Source

TOPIC = "/camera/image_raw"
GID = bytes(range(16))
T0 = 1_700_000_000_123_456_789  # a header stamp, ns
SENSOR_QOS = rmw_zenoh.QoS(reliability=rmw_zenoh.BEST_EFFORT, depth=5)  # a camera driver's


def test_keys_are_rmw_zenohs():
    h = ros2.type_hash(ros2.IMAGE)
    key = rmw_zenoh.topic_key(0, TOPIC, ros2.IMAGE, h)
    assert key == f"0/camera/image_raw/sensor_msgs::msg::dds_::Image_/{h}"
    assert h.startswith("RIHS01_") and len(h) == len("RIHS01_") + 64
    parsed = rmw_zenoh.parse_topic_key(key)
    assert (parsed.domain_id, parsed.topic, parsed.msgtype, parsed.type_hash) == (
        0,
        TOPIC,
        ros2.IMAGE,
        h,
    )
    assert rmw_zenoh.topic_subscription(7, "camera/image_raw") == "7/camera/image_raw/*/*"
    sub = zenoh.KeyExpr(rmw_zenoh.topic_subscription(0, TOPIC))
    assert sub.intersects(zenoh.KeyExpr(key))
    # another topic below this one, or another domain, is not heard
    assert not sub.intersects(zenoh.KeyExpr(rmw_zenoh.topic_key(0, TOPIC + "/x", ros2.IMAGE, h)))
    assert not sub.intersects(zenoh.KeyExpr(rmw_zenoh.topic_key(1, TOPIC, ros2.IMAGE, h)))
    for bad in ("camera/image_raw/T/H", "0/T/H", "0/a//T/H"):
        with pytest.raises(ValueError):
            rmw_zenoh.parse_topic_key(bad)
    with pytest.raises(ValueError, match="not an rmw_zenoh type name"):
        rmw_zenoh.ros_type("sensor_msgs/msg/Image")
    for bad in ("/camera//image", "/camera/image/", "/2d/image", "~/image", "/{ns}/image", ""):
        with pytest.raises(ValueError, match="not a ROS 2 topic name"):
            rmw_zenoh.topic_name(bad)


def test_the_attachment_is_zenoh_ext_serialization_of_seq_stamp_and_gid():
    a = rmw_zenoh.Attachment(5, -2, GID)
    # Zenoh's own serializer writes what rmw_zenoh's (zenoh-cpp's) does for (int64, int64, array)
    assert a.to_bytes() == z_serialize((Int64(5), Int64(-2), GID)).to_bytes()
    assert len(a.to_bytes()) == 33
    assert rmw_zenoh.Attachment.parse(a.to_bytes()) == a
    assert rmw_zenoh.Attachment.parse(a.to_bytes() + b"later") == a
    good = a.to_bytes()
    for bad, why in [
        (None, "no attachment"),
        (good[:32], "32 bytes"),
        (good[:16] + b"\x0f" + good[17:], "gid is 15 bytes"),
    ]:
        with pytest.raises(ValueError, match=why):
            rmw_zenoh.Attachment.parse(bad)


# rmw_zenoh_cpp 0.2.13's own bytes (Jazzy), as another project captured them: the talker's /chatter
# publisher's token and the attachment of one of its samples (its gid: XXH3-128 of the token)
TALKER_CHATTER = (
    "@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::"
    "String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
)
CHATTER_ATTACHMENT = "0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748"


def test_tokens_and_attachments_are_what_rmw_zenoh_cpp_makes():
    zid = "78cf7f7f723020cd89f943acf3eb2710"
    string_hash = ros2.type_hash(ros2.STRING)
    qos = rmw_zenoh.QoS(depth=7)
    token = rmw_zenoh.endpoint_token(
        rmw_zenoh.PUBLISHER, 87, zid, 0, 11, "talker", "/chatter", ros2.STRING, string_hash, qos
    )
    assert token == TALKER_CHATTER
    assert zenoh.KeyExpr(rmw_zenoh.topic_tokens(87, "MP", "/chatter")).intersects(
        zenoh.KeyExpr(token)
    )
    assert rmw_zenoh.parse_endpoint_token(token) == rmw_zenoh.Endpoint(
        "MP", "/chatter", "std_msgs::msg::dds_::String_", string_hash, "::,7:,:,:,,"
    )
    with pytest.raises(ValueError):
        rmw_zenoh.parse_endpoint_token(f"@ros2_lv/87/{zid}/0/0/NN/%/%/talker")
    assert rmw_zenoh.node_token(87, zid, 0, "talker") == f"@ros2_lv/87/{zid}/0/0/NN/%/%/talker"
    sample = rmw_zenoh.Attachment.parse(bytes.fromhex(CHATTER_ATTACHMENT))
    assert sample.sequence_number == 3 and sample.gid.hex() == CHATTER_ATTACHMENT[34:]
    assert sample.to_bytes().hex() == CHATTER_ATTACHMENT
    latched = rmw_zenoh.QoS(durability=rmw_zenoh.TRANSIENT_LOCAL, depth=1)
    assert latched.chunk() == ":1:,1:,:,:,," and rmw_zenoh.QoS().chunk() == "::,:,:,:,,"
    best_effort = rmw_zenoh.QoS(reliability=rmw_zenoh.BEST_EFFORT, history=rmw_zenoh.KEEP_ALL)
    assert best_effort.chunk() == "2::2,:,:,:,,"


def test_the_spec_checks_topic_and_endpoints():
    spec = parse_source_spec({"kind": "ros2", "topic": "camera/image_raw"})
    assert spec.topic == TOPIC and spec.connect == ["tcp/localhost:7447"]
    assert spec.domain_id == 0 and not spec.gives_truth
    with pytest.raises(ValidationError, match="not a ROS 2 topic name"):
        parse_source_spec({"kind": "ros2", "topic": "/camera image"})
    with pytest.raises(ValidationError, match="no Zenoh protocol 'tpc'"):
        parse_source_spec({"kind": "ros2", "topic": TOPIC, "connect": ["tpc/localhost:7447"]})


class Robot:
    """What an rmw_zenoh publisher puts on the bus: CDR payloads with the attachment, on the key of
    the message's type and type hash."""

    def __init__(self, session: zenoh.Session, topic: str = TOPIC):
        self.session, self.topic, self.seq = session, topic, 0
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._tokens: list = []

    def publisher(self, msgtype: str) -> zenoh.Publisher:
        if msgtype not in self._pubs:
            h = ros2.type_hash(msgtype)
            self._pubs[msgtype] = self.session.declare_publisher(
                rmw_zenoh.topic_key(0, self.topic, msgtype, h)
            )
            token = rmw_zenoh.endpoint_token(
                *(rmw_zenoh.PUBLISHER, 0, str(self.session.info.zid()), 0, len(self._pubs)),
                *("camera", self.topic, msgtype, h, SENSOR_QOS),
            )
            self._tokens.append(self.session.liveliness().declare_token(token))
        return self._pubs[msgtype]

    def heard(self, msgtype: str = ros2.IMAGE) -> None:
        assert wait_for(lambda: self.publisher(msgtype).matching_status.matching, 10)

    def put(self, msgtype: str, payload: bytes, source_ns: int = T0 + 5, seq: int | None = None):
        self.seq = self.seq + 1 if seq is None else seq
        attachment = rmw_zenoh.Attachment(self.seq, source_ns, GID).to_bytes()
        self.publisher(msgtype).put(payload, attachment=attachment)

    def image(self, rgb: np.ndarray, stamp_ns: int = T0, **kw) -> None:
        self.put(ros2.IMAGE, ros2.serialize(ros2.image_message(rgb, stamp_ns)), **kw)

    def png(self, rgb: np.ndarray, stamp_ns: int = T0, **kw) -> None:
        ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        msg = ros2.compressed_message(data.tobytes(), "png", stamp_ns)
        self.put(ros2.COMPRESSED_IMAGE, ros2.serialize(msg), **kw)

    def close(self) -> None:
        for declared in [*self._pubs.values(), *self._tokens]:
            declared.undeclare()


class Reader:
    """The source's frames, read on a thread of their own as the frame_source stage would."""

    def __init__(self, source: Ros2Source, rounds: int = 1):
        self.source, self.frames = source, []
        self.thread = threading.Thread(target=self._run, args=(rounds,), daemon=True)
        self.thread.start()

    def _run(self, rounds: int) -> None:
        for r in range(rounds):
            self.frames.extend(self.source.round_frames(r))

    def wait(self, n: int) -> list:
        assert wait_for(lambda: len(self.frames) >= n, 10), (self.frames, self.source.counters)
        return self.frames


@pytest.fixture
def robot(bus):
    r = Robot(bus.session)
    try:
        yield r
    finally:
        r.close()


def _rgb(seed: int, h: int = 6, w: int = 8) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_images_arrive_with_their_pixels_and_stamps_and_bad_messages_are_counted(bus, robot):
    source = Ros2Source(TOPIC, 3, connect=[bus.endpoint], clock=lambda: 42)
    try:
        robot.heard(ros2.IMAGE)
        robot.heard(ros2.COMPRESSED_IMAGE)
        reader = Reader(source, rounds=2)
        robot.image(_rgb(1))
        robot.put(ros2.IMAGE, b"\x00\x01\x00\x00 not CDR")  # a payload that does not decode
        robot.png(_rgb(2), stamp_ns=0)  # no header stamp: the publish time stands in
        reader.wait(2)  # taken: the queue never overflows, however slow the reader thread
        wrong = rmw_zenoh.topic_key(0, TOPIC, ros2.STRING, ros2.type_hash(ros2.STRING))
        robot.session.put(
            wrong, b"\x00\x01\x00\x00", attachment=rmw_zenoh.Attachment(1, 1, GID).to_bytes()
        )
        robot.publisher(ros2.IMAGE).put(ros2.serialize(ros2.image_message(_rgb(9), T0)))  # none
        robot.image(_rgb(3), stamp_ns=0, source_ns=0)  # neither: its arrival
        robot.image(_rgb(4), seq=robot.seq + 3)  # two that never came
        frames = reader.wait(4)
        assert [f.image.tolist() for f in frames] == [_rgb(s).tolist() for s in (1, 2, 3, 4)]
        assert [f.captured_ns for f in frames] == [T0, T0 + 5, 42, T0]
        assert all(f.truth is None and f.t_ns is None for f in frames)
        assert frames[0].track == f"ros2:{TOPIC}@{T0 // 10**10 * 10}s"
        assert frames[0].ref == f"ros2:{TOPIC}#1"
        counted = dict(source.counters)
        assert counted == {"undecodable": 2, "wrong_type": 1, "dropped": 0, "missed": 2}, counted
    finally:
        source.interrupt()
        reader.thread.join(timeout=2)
        assert not reader.thread.is_alive(), "interrupt() did not end the wait"
        source.close()


def _graph(session: zenoh.Session, node: str) -> list[str]:
    """The node's tokens (a session hears its own tokens twice: its own and the router's)."""
    replies = session.liveliness().get("@ros2_lv/0/**")
    return sorted(
        {str(r.ok.key_expr) for r in replies if r.ok and f"/%/%/{node}" in str(r.ok.key_expr)}
    )


def test_frames_the_pipeline_does_not_take_in_time_are_dropped_oldest_first(bus, robot):
    robot.publisher(ros2.IMAGE)  # on the graph before the source: it subscribes to its type
    source = Ros2Source(TOPIC, 100, connect=[bus.endpoint], size=(4, 3), every_n=2)
    try:
        robot.heard()

        def mine() -> list[str]:
            return _graph(bus.session, "harvestnet_source")

        assert wait_for(lambda: len(mine()) == 2, 10), mine()
        node, subscription = mine()
        assert node.endswith("/0/0/NN/%/%/harvestnet_source")
        assert rmw_zenoh.parse_endpoint_token(subscription) == rmw_zenoh.Endpoint(
            "MS", TOPIC, rmw_zenoh.dds_type(ros2.IMAGE), ros2.type_hash(ros2.IMAGE), "2::,4:,:,:,,"
        )
        for s in range(12):  # nobody reads: the queue keeps the latest
            robot.image(_rgb(s))
        kept = 6  # every_n: 2
        assert wait_for(lambda: source.counters["dropped"] == kept - QUEUE_FRAMES, 10)
        reader = Reader(source)
        frames = reader.wait(QUEUE_FRAMES)
        assert [f.ref for f in frames] == [f"ros2:{TOPIC}#{s}" for s in (5, 7, 9, 11)]
        assert frames[0].image.shape == (3, 4, 3)  # size (w, h)
    finally:
        source.interrupt()
        source.close()
    assert wait_for(lambda: not mine(), 5), mine()


LIVE = """
pipeline: r2test
zenoh:
  mode: peer
  router: {{embedded: true, listen: ["{endpoint}"]}}
hosts: {{local: {{}}}}
storage: {{root: "{root}"}}
rounds: {{count: 2, frames_per_round: 2, mode: live}}
stages:
  source:
    kind: frame_source
    params: {{source: {{kind: ros2, topic: {topic}, connect: ["{endpoint}"], size: null}}, encoding: png}}
"""


def test_a_frame_source_stage_reports_undecodable_frames_and_stops_on_a_silent_topic(
    tmp_path, bus, robot
):
    # One router for both, as on a robot whose rmw_zenohd our pipeline also uses.
    path = tmp_path / "topology.yaml"
    path.write_text(LIVE.format(endpoint=bus.endpoint, root=tmp_path / "run", topic=TOPIC))
    topo = topology.load(path)
    beats = bus.listen(keys.heartbeat_key("r2test", "local", "source"), schemas.HEARTBEAT, "state")
    frames = bus.listen(topo.stages["source"].outputs["frames"], schemas.FRAME)
    proc = start_stage("source", topology_file=path)
    try:
        robot.heard()
        robot.put(ros2.IMAGE, b"garbage")
        robot.image(_rgb(5))

        def counted() -> int:
            return max((b["counters"].get("source.undecodable", 0) for b in beats), default=0)

        assert wait_for(lambda: counted() == 1 and frames, 30), (proc.out, beats[-1:])
        assert frames[0]["t_ns"] == T0 and frames[0]["shape"] == [6, 8, 3]
        # A compressed image in the encoding the frames travel in goes on as it came: not
        # decoded, not encoded again (the raw one before it was encoded here).
        # (stored, not deflated: bytes that encoding the pixels again here would not give)
        bgr = cv2.cvtColor(_rgb(6, h=9, w=16), cv2.COLOR_RGB2BGR)
        sent = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 0])[1].tobytes()
        robot.put(ros2.COMPRESSED_IMAGE, ros2.serialize(ros2.compressed_message(sent, "png", T0)))
        assert wait_for(lambda: len(frames) == 2, 10), proc.out
        assert frames[1]["image"] == sent and frames[1]["shape"] == [9, 16, 3]
        assert sent != encode_image(_rgb(6, h=9, w=16), "png")
        assert decode_image(frames[0]["image"], "png").tolist() == _rgb(5).tolist()
        time.sleep(0.3)  # the topic is silent now: the stage waits in the source for frame 2
        began = time.monotonic()
        assert proc.stop(timeout=10, sig=signal.SIGTERM) == 0, proc.out
        assert time.monotonic() - began < 6, proc.out  # well before the 10 s kill
        assert "stopping: SIGTERM" in proc.out and "exiting hard" not in proc.out
    finally:
        proc.kill()


def test_a_silent_topic_is_logged_with_the_image_topics_that_have_publishers(bus, robot, caplog):
    robot.publisher(
        ros2.COMPRESSED_IMAGE
    )  # the camera publishes .../compressed, not the topic asked
    source = Ros2Source(TOPIC + "_typo", 3, connect=[bus.endpoint], silent_log_s=0.5)
    try:
        Reader(source)
        said = f"{TOPIC}_typo: no image for 0 s; image topics with a publisher in domain 0: "
        assert wait_for(lambda: said in caplog.text, 10), caplog.text
        assert f"{said}{TOPIC} (sensor_msgs/msg/CompressedImage)" in caplog.text
    finally:
        source.interrupt()
        source.close()


def test_the_docs_robot_topology_checks_live_and_with_a_bag_in_its_place(tmp_path):
    needs("dashcam")  # its D^0 and test set
    run = launch("docs/examples/ros2-robot.yaml", "--check", timeout=120)
    assert run.returncode == 0, run.stderr
    image = ros2.compressed_message(encode_image(_rgb(0), "jpeg"), "jpeg", T0)
    ros2.write_bag(tmp_path / "drive", [("/front_camera/image_raw/compressed", image, T0)])
    bag = f"{{kind: rosbag, path: {tmp_path / 'drive'}, topic: /front_camera/image_raw/compressed, size: null}}"
    run = launch(
        "docs/examples/ros2-robot.yaml",
        "--check",
        *("--set", f"stages.source.params.source={bag}"),
        *("--set", "stages.source.params.fps=native"),
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
