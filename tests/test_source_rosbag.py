"""The rosbag source on real ROS 2 bags that the tests write with the same library (rosbags), no
ROS install: raw encodings (Bayer included) and compressed images decode to the right colours,
header stamps and tracks are kept, rounds follow bags or frames_per_round, and a missing topic, an
unreadable encoding or a broken message get their one line or their count."""

import cv2
import numpy as np
import pytest
from conftest import ROOT, launch
from rosbags.rosbag2 import StoragePlugin, Writer

from harvestnet import ros2
from harvestnet.images import encode_image
from harvestnet.sources import SourceError, open_source
from harvestnet.sources.rosbag import RosbagSource

T0 = 1_700_000_000_000_000_000  # a robot's unix time, in ns
COLOUR = (200, 100, 30)  # R, G, B


def solid(h: int = 6, w: int = 8) -> np.ndarray:
    return np.full((h, w, 3), COLOUR, dtype=np.uint8)


def raw(encoding: str, pixels: np.ndarray, t_ns: int, step: int | None = None):
    """sensor_msgs/Image of `pixels` (H, W[, C]) in `encoding`, rows padded to `step`."""
    h, w = pixels.shape[:2]
    row = pixels.reshape(h, -1)
    step = step or row.shape[1]
    data = np.zeros((h, step), np.uint8)
    data[:, : row.shape[1]] = row
    Image = ros2.typestore().types[ros2.IMAGE]
    return Image(
        header=ros2.header(t_ns, "cam"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=data.reshape(-1),
    )


def rggb(rgb: np.ndarray) -> np.ndarray:
    """The Bayer mosaic a camera with an RGGB filter records of `rgb`."""
    m = np.empty(rgb.shape[:2], np.uint8)
    m[0::2, 0::2], m[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    m[1::2, 0::2], m[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    return m


def camera_bag(path, n: int, topic: str = "/camera/image_raw", t0: int = T0, every_ns=40_000_000):
    """A bag of n rgb8 frames at 25 fps whose blue channel counts them."""
    frames = []
    for i in range(n):
        image = solid()
        image[..., 2] = i
        frames.append((topic, ros2.image_message(image, t0 + i * every_ns), t0 + i * every_ns))
    ros2.write_bag(path, frames)
    return path


def test_each_encoding_decodes_to_the_scene_colour(tmp_path):
    rgb = solid()
    msgs = {
        "rgb8": raw("rgb8", rgb, T0),
        "bgr8": raw("bgr8", rgb[..., ::-1].copy(), T0, step=32),  # padded rows
        "mono8": raw("mono8", rgb[..., :1].copy(), T0),
        "bayer_rggb8": raw("bayer_rggb8", rggb(rgb), T0),
        "rgb16": raw("rgb16", (rgb.astype("<u2") * 257).view(np.uint8), T0),
    }
    bag = [(f"/{name}", msg, T0 + i) for i, (name, msg) in enumerate(msgs.items())]
    jpeg = ros2.compressed_message(encode_image(rgb, "jpeg", 95), "jpeg", T0)
    png = ros2.compressed_message(encode_image(rgb, "png"), "rgb8; png compressed bgr8", T0)
    bag += [("/jpeg", jpeg, T0 + 10), ("/png", png, T0 + 11)]
    ros2.write_bag(tmp_path / "bag", bag)
    for topic in [t for t, _, _ in bag]:
        [frame] = list(RosbagSource(tmp_path / "bag", topic).round_frames(0))
        want = (COLOUR[0],) * 3 if topic == "/mono8" else COLOUR
        assert np.abs(frame.image[3, 4].astype(int) - want).max() <= 2, topic
        assert frame.image.shape == (6, 8, 3)


def test_frames_keep_their_stamps_and_tracks_and_rounds_follow_the_bags(tmp_path):
    camera_bag(tmp_path / "bags" / "a", 5)
    camera_bag(tmp_path / "bags" / "b", 3, t0=T0 + 60 * 10**9)
    source = open_source(
        {"kind": "rosbag", "path": "bags", "size": 4},
        frames_per_round=100,
        rounds=9,
        seed=0,
        base_dir=tmp_path,
    )
    assert source.rounds() == 2 and source.fps == pytest.approx(25)
    first, second = (list(source.round_frames(r)) for r in range(2))
    assert [int(f.image[0, 0, 2]) for f in first] == [0, 1, 2, 3, 4]
    assert [f.t_ns for f in second] == [T0 + 60 * 10**9 + i * 40_000_000 for i in range(3)]
    assert all(f.captured_ns == f.t_ns for f in first + second)
    assert first[0].image.shape == (4, 4, 3) and first[0].truth is None
    assert {f.track for f in first} == {f"a@{T0 // 10**9 // 10 * 10}s"}
    assert second[0].ref == f"{tmp_path / 'bags' / 'b'}#0"

    chunks = RosbagSource(tmp_path / "bags", frames_per_round=3, every_n=2)
    assert [[int(f.image[0, 0, 2]) for f in chunks.round_frames(r)] for r in range(2)] == [
        [0, 2, 4],
        [0, 2],
    ]
    # one .mcap file of a bag is a bag too
    [mcap] = (tmp_path / "bags" / "a").glob("*.mcap")
    assert len(list(RosbagSource(mcap).round_frames(0))) == 5


def test_a_missing_topic_or_unreadable_encoding_is_refused_naming_what_the_bag_holds(tmp_path):
    ros2.write_bag(
        tmp_path / "bag",
        [
            ("/left", ros2.image_message(solid(), T0), T0),
            ("/depth", raw("32FC1", np.zeros((6, 8, 4), np.uint8), T0), T0),
            ("/chatter", ros2.typestore().types[ros2.STRING](data="hi"), T0),
        ],
    )
    listed = r"image topics: /depth \(sensor_msgs/msg/Image\), /left \(sensor_msgs/msg/Image\)"
    with pytest.raises(SourceError, match="topic /right is not there; the bag's " + listed):
        RosbagSource(tmp_path / "bag", "/right")
    with pytest.raises(SourceError, match="topic /chatter is std_msgs/msg/String, not an image"):
        RosbagSource(tmp_path / "bag", "/chatter")
    with pytest.raises(SourceError, match="set the source's topic; the bag's " + listed):
        RosbagSource(tmp_path / "bag")
    with pytest.raises(SourceError, match="topic /depth: raw encoding '32FC1' is not readable"):
        RosbagSource(tmp_path / "bag", "/depth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="empty holds no ROS 2 bags"):
        RosbagSource(tmp_path / "empty")
    (tmp_path / "not-a-bag.mcap").write_bytes(b"nonsense")
    with pytest.raises(SourceError, match="cannot read ROS 2 bag .*not-a-bag.mcap"):
        RosbagSource(tmp_path / "not-a-bag.mcap")


def test_a_message_that_does_not_decode_is_counted_and_skipped(tmp_path):
    good = ros2.compressed_message(encode_image(solid(), "jpeg"), "jpeg", T0)
    broken = ros2.compressed_message(b"\xff\xd8 not a jpeg", "jpeg", T0 + 1)
    ros2.write_bag(
        tmp_path / "bag", [("/cam", good, T0), ("/cam", broken, T0 + 1), ("/cam", good, T0 + 2)]
    )
    source = RosbagSource(tmp_path / "bag")
    assert len(list(source.round_frames(0))) == 2
    assert source.counters == {"undecodable": 1}


def test_a_bayer_camera_frame_survives_the_mosaic(tmp_path):
    """A real scene's colours, not only a flat one: demosaicing gives back the picture."""
    scene = cv2.resize(
        np.array([[[250, 20, 20], [20, 250, 20]], [[20, 20, 250], [250, 250, 20]]], np.uint8),
        (64, 48),
        interpolation=cv2.INTER_NEAREST,
    )
    ros2.write_bag(tmp_path / "bag", [("/cam", raw("bayer_rggb8", rggb(scene), T0), T0)])
    [frame] = list(RosbagSource(tmp_path / "bag").round_frames(0))
    inner = (slice(4, 20), slice(4, 28))  # a quadrant, away from the edges between colours
    assert np.abs(frame.image[inner].astype(int) - scene[inner]).max() <= 3


def test_check_names_the_bag_topics_and_the_annotator_that_cannot_label_a_bag(tmp_path):
    camera_bag(tmp_path / "bag", 2)
    text = (ROOT / "topology.yaml").read_text()
    text = text.replace(
        "{source: {kind: builtin},", "{source: {kind: rosbag, path: bag, topic: /camera/image},"
    )
    (tmp_path / "topo.yaml").write_text(text)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "kind: rosbag" in t)
    run = launch(str(tmp_path / "topo.yaml"), "--check", timeout=120)
    assert (run.returncode, run.stderr) == (
        2,
        f"error: {tmp_path / 'topo.yaml'}:{line}: stages.source.params.source: {tmp_path / 'bag'}: "
        "topic /camera/image is not there; the bag's image topics: "
        "/camera/image_raw (sensor_msgs/msg/Image)\n",
    )
    fixed = ["--set", "stages.source.params.source.topic=/camera/image_raw"]
    run = launch(str(tmp_path / "topo.yaml"), "--check", *fixed, timeout=120)
    assert run.returncode == 2
    assert run.stderr.endswith(
        "stages.annotator.params.mode: ground_truth, but the rosbag source of source gives no "
        "truth: label with mode: web (a person) or teacher (a model)\n"
    ), run.stderr


def test_a_bag_in_sqlite_storage_reads_as_one_in_mcap(tmp_path):
    """Humble's default storage (.db3), written by the same library."""
    with Writer(tmp_path / "humble", version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection("/cam", ros2.IMAGE, typestore=ros2.typestore())
        for i in range(3):
            writer.write(conn, T0 + i, ros2.serialize(ros2.image_message(solid(), T0 + i)))
    frames = list(RosbagSource(tmp_path / "humble").round_frames(0))
    assert [f.t_ns for f in frames] == [T0, T0 + 1, T0 + 2]
    assert all(np.array_equal(f.image, solid()) for f in frames)


def test_a_compressed_image_at_its_own_size_stays_as_it_came_until_its_pixels_are_asked_for(
    tmp_path,
):
    jpeg = encode_image(solid(48, 64), "jpeg", 50)
    ros2.write_bag(tmp_path / "bag", [("/cam", ros2.compressed_message(jpeg, "jpg", T0), T0)])
    [native] = list(RosbagSource(tmp_path / "bag").round_frames(0))
    assert native.pixels is None and native.encoded.data == jpeg
    assert native.shape == (48, 64, 3) == native.encoded.shape
    assert np.abs(native.image.astype(int) - COLOUR).max() <= 3 and native.pixels is not None
    [small] = list(RosbagSource(tmp_path / "bag", size=(16, 12)).round_frames(0))
    assert small.encoded is None and small.image.shape == (12, 16, 3)
