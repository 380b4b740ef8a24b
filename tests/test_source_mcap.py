"""The mcap kind (harvestnet/sources/recording.py) on MCAP files written by the round cache
writer, by the tap's recorder and by hand (foxglove image channels)."""

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer as McapWriter

from harvestnet.bus import schemas
from harvestnet.bus.records import Recorder
from harvestnet.images import encode_image
from harvestnet.sources import SourceError
from harvestnet.sources.recording import McapSource
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter


def cached(
    i: int, fmt: str, truth: int | None, track: str | None = None
) -> tuple[CachedItem, np.ndarray]:
    rgb = np.random.default_rng(i).integers(0, 256, size=(6, 10, 3), dtype=np.uint8)
    item = CachedItem(
        frame_id=f"cam-{i}",
        seq=i,
        t_ns=1_700_000_000_000_000_000 + i,
        image=encode_image(rgb, fmt),
        image_format=fmt,
        shape=rgb.shape if fmt == "raw" else None,
        truth=truth,
        prediction={"label": 0, "confidences": [1.0], "model_version": 0},
        decision={"score": 0.9, "threshold": 0.5, "params_version": 0, "policy": "confidence"},
        track=track,
    )
    return item, rgb


def test_round_caches_replay_one_round_per_file_with_their_truth(tmp_path):
    plan = {0: [("png", 3), ("png", None), ("png", 1)], 1: [("raw", 2), ("png", 0)]}
    written = {}
    for r, items in plan.items():
        writer = RoundCacheWriter(tmp_path, robot="r", sampler="s", round_index=r)
        written[r] = [
            cached(10 * r + i, fmt, truth, track=f"t{i}" if i else None)
            for i, (fmt, truth) in enumerate(items)
        ]
        for item, _ in written[r]:
            writer.add(item)
        writer.close()
    (tmp_path / "s" / "round-00000.mcap.acks").write_text(
        ""
    )  # the uploader's files are no recordings
    source = McapSource(tmp_path / "s", size=None)
    assert source.rounds() == 2
    for r in (0, 1):
        frames = list(source.round_frames(r))
        assert [f.truth for f in frames] == [item.truth for item, _ in written[r]]
        assert [f.t_ns for f in frames] == [item.t_ns for item, _ in written[r]]
        assert [f.track for f in frames] == [item.track for item, _ in written[r]]
        assert all((f.image == rgb).all() for f, (_, rgb) in zip(frames, written[r]))
        assert frames[0].ref == f"{tmp_path / 's' / f'round-0000{r}.mcap'}#0"
    raw_only = McapSource(tmp_path / "s", topic="/camera/image_raw", size=4)
    assert [[f.truth for f in raw_only.round_frames(r)] for r in (0, 1)] == [
        [],
        [2],
    ]  # round 0 cached no raw
    with pytest.raises(
        SourceError, match="round-00000.mcap holds no images on topic /camera/image_raw"
    ):
        McapSource(tmp_path / "s" / "round-00000.mcap", topic="/camera/image_raw")
    chunks = McapSource(tmp_path / "s", frames_per_round=2, size=4)
    assert [[f.truth for f in chunks.round_frames(r)] for r in range(chunks.rounds())] == [
        [3, None],
        [1, 2],
        [0],
    ]
    with pytest.raises(SourceError, match="has no image topic /prediction"):
        McapSource(tmp_path / "s", topic="/prediction")


def frame_msg(
    round_index: int, seq: int, truth: int | None, fmt: str = "png"
) -> tuple[dict, np.ndarray]:
    rng = np.random.default_rng(100 * round_index + seq)
    if fmt == "jpeg":  # one colour, which JPEG keeps to within a few levels
        rgb = np.full((5, 7, 3), rng.integers(0, 256, size=3), dtype=np.uint8)
    else:
        rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    msg = {
        "schema": schemas.FRAME.name,
        "v": 1,
        "robot": "local",
        "round": round_index,
        "seq": seq,
        "frame_id": f"local-{round_index}-{seq}",
        "t_ns": 1_000_000 * (100 * round_index + seq),
        "image": encode_image(rgb, fmt),
        "format": fmt,
        "shape": list(rgb.shape),
        "truth": truth,
    }
    return msg, rgb


def test_tap_recording_replays_by_the_frames_round(tmp_path):
    path = tmp_path / "run.mcap"
    frames_key, other_key = (
        "harvestnet/demo/local/source/frames",
        "harvestnet/demo/local/other/frames",
    )
    sent = {
        0: [frame_msg(0, s, s % 4, "png" if s % 2 else "raw") for s in range(4)],
        1: [frame_msg(1, s, None, "jpeg") for s in range(3)],
    }
    marker = {
        "schema": schemas.ROUND.name,
        "v": 1,
        "robot": "local",
        "round": 0,
        "event": "end",
        "frames": 4,
        "info": {},
    }
    with open(path, "wb") as f:
        recorder = Recorder(f)
        # arrival order: seq 1 before seq 0 (the source sorts a round by seq), a marker in between
        # a newer frame source's track rides along; older frames have none
        sent[0][2][0]["track"] = "00025/00012"
        order = [sent[0][1], sent[0][0], sent[0][2], sent[0][3], sent[1][0], sent[1][1], sent[1][2]]
        for i, (msg, _) in enumerate(order):
            recorder.add(frames_key, msg, log_ns=10 + i, publish_ns=msg["t_ns"])
            if i == 3:
                recorder.add(
                    "harvestnet/demo/local/source/rounds", marker, log_ns=10 + i, publish_ns=10 + i
                )
        second, _ = frame_msg(7, 0, 1)
        recorder.add(other_key, second, log_ns=100, publish_ns=100)
        recorder.finish()
    source = McapSource(path, size=None)
    assert source.rounds() == 2 and source.recorded_rounds == [0, 1]
    first = list(source.round_frames(0))
    assert [f.truth for f in first] == [0, 1, 2, 3]
    assert [f.track for f in first] == [None, None, "00025/00012", None]
    assert [f.t_ns for f in first] == [m["t_ns"] for m, _ in sent[0]]
    assert all(
        (f.image == rgb).all() for f, (_, rgb) in zip(first, sent[0])
    )  # png and raw are lossless
    later = list(source.round_frames(1))
    assert len(later) == 3 and {f.truth for f in later} == {None}
    assert all(
        np.abs(f.image.astype(int) - rgb).max() <= 4 for f, (_, rgb) in zip(later, sent[1])
    )  # jpeg
    other = McapSource(path, topic=other_key, size=3)
    assert other.rounds() == 1 and [f.truth for f in other.round_frames(0)] == [1]
    assert next(other.round_frames(0)).image.shape == (3, 3, 3)


def write_recording(path: Path, messages: list[tuple[str, dict]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        recorder = Recorder(f)
        for i, (key, msg) in enumerate(messages):
            recorder.add(key, msg, log_ns=i + 1, publish_ns=i + 1)
        recorder.finish()
    return path


def write_foxglove(
    path: Path, channels: dict[str, tuple[str, str]], messages: list[tuple[str, dict | bytes]]
) -> Path:
    """An MCAP file as another recorder would write it: topic -> (schema name, message encoding)."""
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start()
        ids = {}
        for topic, (schema, encoding) in channels.items():
            schema_id = writer.register_schema(schema, "jsonschema", b"{}")
            ids[topic] = writer.register_channel(topic, encoding, schema_id)
        for i, (topic, body) in enumerate(messages):
            data = body if isinstance(body, bytes) else json.dumps(body).encode()
            writer.add_message(ids[topic], log_time=i, publish_time=i, data=data)
        writer.finish()
    return path


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def test_foxglove_image_channels_replay_one_file_per_round(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, size=(3, 4, 3), dtype=np.uint8)
    grey = rgb[..., 0]
    stamp = {"sec": 2, "nsec": 5}
    # 16-byte rows for 12 bytes of pixels
    padded_bgr = np.pad(rgb[..., ::-1].reshape(3, 12), ((0, 0), (0, 4)))
    channels = {
        "/cam/proto": ("foxglove.CompressedImage", "protobuf"),
        "/cam/compressed": ("foxglove.CompressedImage", "json"),
        "/cam/raw": ("foxglove.RawImage", "json"),
    }
    write_foxglove(
        tmp_path / "a.mcap",
        channels,
        [
            (
                "/cam/proto",
                b"\x08\x01",
            ),  # a first image topic in an encoding this source does not read
            (
                "/cam/raw",
                {
                    "timestamp": stamp,
                    "width": 4,
                    "height": 3,
                    "encoding": "bgr8",
                    "step": 16,
                    "data": b64(padded_bgr.tobytes()),
                },
            ),
            (
                "/cam/compressed",
                {"timestamp": stamp, "format": "png", "data": b64(encode_image(rgb, "png"))},
            ),
            (
                "/cam/raw",
                {
                    "timestamp": {"sec": 3, "nsec": 0},
                    "width": 4,
                    "height": 3,
                    "encoding": "mono8",
                    "step": 4,
                    "data": b64(grey.tobytes()),
                },
            ),
        ],
    )
    write_foxglove(
        tmp_path / "b.mcap",
        channels,
        [
            (
                "/cam/raw",
                {
                    "timestamp": stamp,
                    "width": 4,
                    "height": 3,
                    "encoding": "rgb8",
                    "step": 12,
                    "data": b64(rgb.tobytes()),
                },
            )
        ],
    )
    source = McapSource(tmp_path, size=None)
    assert source.rounds() == 2 and source.recorded_rounds is None
    first = list(source.round_frames(0))
    assert [f.t_ns for f in first] == [2_000_000_005, 3_000_000_000] and {
        f.truth for f in first
    } == {None}
    assert (first[0].image == rgb).all()
    assert (first[1].image == np.repeat(grey[..., None], 3, axis=2)).all()
    assert (next(source.round_frames(1)).image == rgb).all()
    compressed = McapSource(tmp_path / "a.mcap", topic="/cam/compressed", size=None)
    assert (next(compressed.round_frames(0)).image == rgb).all()
    with pytest.raises(
        SourceError, match="topic /cam/proto is protobuf-encoded; only JSON is read"
    ):
        McapSource(tmp_path / "a.mcap", topic="/cam/proto")
    write_foxglove(
        tmp_path / "c.mcap",
        channels,
        [
            (
                "/cam/raw",
                {
                    "timestamp": stamp,
                    "width": 4,
                    "height": 3,
                    "encoding": "32FC1",
                    "step": 8,
                    "data": b64(bytes(24)),
                },
            )
        ],
    )
    with pytest.raises(
        SourceError, match="c.mcap: image 0 on /cam/raw is unreadable: raw encoding '32FC1'"
    ):
        list(McapSource(tmp_path / "c.mcap").round_frames(0))


def test_bad_recordings_are_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no .mcap files"):
        McapSource(tmp_path / "empty")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is no mcap file at all")
    with pytest.raises(SourceError, match=f"cannot read MCAP file {garbage}"):
        McapSource(garbage)
    marker = {
        "schema": schemas.ROUND.name,
        "v": 1,
        "robot": "x",
        "round": 0,
        "event": "end",
        "frames": 0,
        "info": {},
    }
    no_images = write_recording(
        tmp_path / "day" / "a-markers.mcap", [("harvestnet/demo/x/source/rounds", marker)]
    )
    with pytest.raises(SourceError, match=f"{no_images} holds no images"):
        McapSource(no_images)
    write_recording(
        tmp_path / "day" / "b-frames.mcap",
        [("harvestnet/demo/x/source/frames", frame_msg(0, 0, 1)[0])],
    )
    assert McapSource(tmp_path / "day" / "b-frames.mcap").rounds() == 1
    with pytest.raises(
        SourceError, match=f"{no_images} holds no images"
    ):  # not silently an empty round
        McapSource(tmp_path / "day")
    bad_frame = {**frame_msg(0, 0, 1)[0], "truth": "yes"}
    broken = write_recording(
        tmp_path / "broken.mcap", [("harvestnet/demo/x/source/frames", bad_frame)]
    )
    with pytest.raises(
        SourceError,
        match=r"broken.mcap: image 0 on .* unreadable: wrong-type: harvestnet.Frame.truth",
    ):
        list(McapSource(broken).round_frames(0))
    with pytest.raises(SourceError, match="no MCAP file or folder"):
        McapSource(tmp_path / "absent.mcap")
