"""Frame sources on real files: image trees written here, videos written with cv2.VideoWriter,
MCAP files written by the round cache writer and by the tap's recorder, and the shared data sets
where they are present."""

import base64
import json
import math
from pathlib import Path
from typing import get_args

import cv2
import numpy as np
import pytest
from mcap.writer import Writer as McapWriter
from pydantic import ValidationError, create_model

from harvestnet import scenario
from harvestnet.bus import schemas
from harvestnet.images import encode_image
from harvestnet.sources import (
    SOURCE_KINDS,
    FolderSpec,
    Source,
    SourceError,
    capture,
    open_source,
    parse_source_spec,
)
from harvestnet.sources.base import read_rgb, resize
from harvestnet.sources.builtin import BuiltinSource
from harvestnet.sources.camera import CameraSource
from harvestnet.sources.capture import FrameSubsampler, stretch_start
from harvestnet.sources.folder import ImageFolderSource
from harvestnet.sources.recording import McapSource
from harvestnet.sources.tree import ImageTree, group_tracks, load_arrays, select
from harvestnet.sources.video import VideoSource
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter
from harvestnet.tools.tap import Recorder

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# ---- image trees ----------------------------------------------------------------------------------


def pixel(label: int, track: int, frame: int) -> np.ndarray:
    """An 8x8 RGB image whose colour says which (class, track, frame) it is."""
    return np.full((8, 8, 3), (label * 40, track * 10, frame * 8), dtype=np.uint8)


def whose(image: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (int(v) for v in image[0, 0])
    return r // 40, g // 10, b // 8


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def gtsrb_like(root: Path, tracks: list[int], frames: int = 5) -> Path:
    """Class folders 00000.. with tracks[c] tracks each, GTSRB names TTTTT_FFFFF.png, plus the
    files a real tree has that are no images."""
    for label, n_tracks in enumerate(tracks):
        folder = root / f"{label:05d}"
        for t in range(n_tracks):
            for f in range(frames):
                write_rgb(folder / f"{t:05d}_{f:05d}.png", pixel(label, t, f))
        (folder / f"GT-{label:05d}.csv").write_text("Filename;Width;Height;ClassId\n")
    (root / "README").write_text("not an image\n")
    return root


@pytest.fixture
def tree(tmp_path) -> ImageTree:
    # class 2 is the rare target: 10 tracks; classes 0 and 1 have 10 each as well
    return ImageTree(gtsrb_like(tmp_path / "signs", [10, 10, 10]))


def test_tree_indexes_classes_tracks_and_frame_order(tmp_path):
    root = gtsrb_like(
        tmp_path / "signs", [2, 1], frames=12
    )  # 12 frames: FFFFF order is numeric, not by name
    write_rgb(root / "00001" / "odd name.jpg", pixel(1, 9, 0))  # no GTSRB name: a track of its own
    tree = ImageTree(root)
    assert tree.classes == ("00000", "00001")
    assert len(tree.entries) == 2 * 12 + 12 + 1
    tracks = tree.tracks()
    assert list(tracks) == ["00000/00000", "00000/00001", "00001/00000", "00001/odd name.jpg"]
    for track, frames in tracks.items():
        assert [e.frame for e in frames] == list(range(len(frames)))
        if track != "00001/odd name.jpg":
            assert [whose(read_rgb(e.path))[2] for e in frames] == list(range(12))
    assert all(e.path.suffix in (".png", ".jpg") for e in tree.entries)  # no csv, no README
    assert tree.class_index("00001") == 1 and tree.class_index(0) == 0
    with pytest.raises(SourceError, match="no class folder '00025'"):
        tree.class_index("00025")
    with pytest.raises(SourceError, match="no class index 7"):
        tree.class_index(7)


def test_custom_track_pattern_and_plain_names(tmp_path):
    for i in range(3):
        write_rgb(tmp_path / "faces" / "s1" / f"{i + 1}.png", pixel(0, 0, i))
    write_rgb(tmp_path / "clips" / "a" / "car7-f2.png", pixel(0, 7, 2))
    write_rgb(tmp_path / "clips" / "a" / "car7-f10.png", pixel(0, 7, 10))
    faces = ImageTree(tmp_path / "faces")
    assert [e.track for e in faces.entries] == [
        "s1/1.png",
        "s1/2.png",
        "s1/3.png",
    ]  # each its own track
    clips = ImageTree(tmp_path / "clips", track_pattern=r"car(?P<track>\d+)-f(?P<frame>\d+)\.png")
    assert [(e.track, e.path.name) for e in clips.entries] == [
        ("a/7", "car7-f2.png"),
        ("a/7", "car7-f10.png"),
    ]
    with pytest.raises(ValueError, match="named group"):
        ImageTree(tmp_path / "clips", track_pattern=r"car\d+")


def test_grey_images_load_as_rgb(tmp_path):
    grey = np.arange(12 * 10, dtype=np.uint8).reshape(12, 10)
    for person in ("s1", "s2"):
        (tmp_path / "orl" / person).mkdir(parents=True)
        assert cv2.imwrite(str(tmp_path / "orl" / person / "1.pgm"), grey)
    tree = ImageTree(tmp_path / "orl")
    images, labels = load_arrays(tree.entries, (10, 12))
    assert images.shape == (2, 12, 10, 3) and images.dtype == np.uint8
    assert labels.dtype == np.int64 and labels.tolist() == [0, 1]
    assert (
        (images[..., 0] == grey).all()
        and (images[..., 1] == grey).all()
        and (images[..., 2] == grey).all()
    )
    assert load_arrays(tree.entries, 4)[0].shape == (2, 4, 4, 3)


def test_split_is_by_track_proportional_and_deterministic(tree):
    fractions = {"bootstrap": 0.2, "test": 0.2, "stream": 0.6}
    split = tree.split(fractions, seed=3)
    owner: dict[str, str] = {}
    for name, entries in split.items():
        for e in entries:
            assert owner.setdefault(e.track, name) == name, (
                f"track {e.track} in {owner[e.track]} and {name}"
            )
    assert (
        sorted(e for entries in split.values() for e in entries) == tree.entries
    )  # every image, once
    for name, entries in split.items():  # 10 tracks per class, cut 2/2/6 in every class
        per_class = {c: len({e.track for e in entries if e.label == c}) for c in range(3)}
        assert per_class == {c: round(10 * fractions[name]) for c in range(3)}
        assert all(len(frames) == 5 for frames in group_tracks(entries).values())  # whole tracks
    assert tree.split(fractions, seed=3) == split
    assert tree.split(fractions, seed=4) != split
    with pytest.raises(ValueError, match="add up to 1"):
        tree.split({"a": 0.5, "b": 0.3})


def test_select_draws_whole_tracks(tree):
    chosen = select(tree.entries, tracks_per_class={2: 2}, seed=1)
    tracks = group_tracks(chosen)
    assert len({t for t, frames in tracks.items() if frames[0].label == 2}) == 2
    assert sum(1 for e in chosen if e.label in (0, 1)) == 2 * 10 * 5  # the other classes whole
    assert all(len(frames) == 5 for frames in tracks.values())
    assert select(tree.entries, tracks_per_class={2: 2}, seed=1) == chosen
    capped = select(tree.entries, per_class=12, tracks_per_class={2: 1}, seed=1)
    assert [sum(1 for e in capped if e.label == c) for c in range(3)] == [12, 12, 5]
    assert sorted(len(f) for f in group_tracks([e for e in capped if e.label == 0]).values()) == [
        2,
        5,
        5,
    ]
    with pytest.raises(SourceError, match="has 10 tracks here; cannot select 11"):
        select(tree.entries, tracks_per_class={2: 11})
    with pytest.raises(SourceError, match=r"classes \[5\]"):
        select(tree.entries, tracks_per_class={5: 1})


@pytest.mark.parametrize(
    "bad, message",
    [
        ("missing", "does not exist"),
        ("empty", "no class sub-folders"),
        ("no_images", "holds no images"),
        ("loose", "outside class folders"),
    ],
)
def test_bad_trees_are_named(tmp_path, bad, message):
    root = tmp_path / bad
    if bad != "missing":
        root.mkdir()
    if bad == "no_images":
        (root / "00000").mkdir()
        (root / "00000" / "GT-00000.csv").write_text("x")
    if bad == "loose":
        write_rgb(root / "a.png", pixel(0, 0, 0))
        write_rgb(root / "00000" / "b.png", pixel(0, 0, 0))
    with pytest.raises(SourceError, match=message) as err:
        ImageTree(root)
    assert str(root) in str(err.value)


def test_unreadable_image_is_named(tmp_path):
    (tmp_path / "t" / "00000").mkdir(parents=True)
    (tmp_path / "t" / "00000" / "00000_00000.png").write_bytes(b"not a png")
    tree = ImageTree(tmp_path / "t")
    with pytest.raises(SourceError, match="cannot read image .*00000_00000.png"):
        load_arrays(tree.entries, 8)


def runs(frames) -> list[tuple[str, list[int]]]:
    """The round as consecutive runs of one track: (track, frame numbers read from the pixels)."""
    out: list[tuple[str, list[int]]] = []
    for f in frames:
        if not out or out[-1][0] != f.track:
            out.append((f.track, []))
        out[-1][1].append(whose(f.image)[2])
    return out


def test_folder_source_rounds_meet_prevalence_with_whole_ordered_tracks(tree):
    prevalence = [0.1, 0.0, 0.25]
    source = ImageFolderSource(
        tree, frames_per_round=40, rounds=6, targets=[2], prevalence=prevalence, seed=5, size=None
    )
    assert (
        source.rounds() == 6
        and source.classes == ("00000", "00001", "00002")
        and source.fps is None
    )
    used_before_refill: list[str] = []
    refilled = mixed_in_time = False
    for r in range(6):
        frames = list(source.round_frames(r))
        assert len(frames) == 40
        targets = sum(f.truth == 2 for f in frames)
        assert targets == math.floor(prevalence[r % 3] * 40 + 0.5) == source.plans[r].target_frames
        assert all(f.truth == whose(f.image)[0] for f in frames)
        track_runs = runs(frames)
        tracks_in_round = [t for t, _ in track_runs]
        assert len(tracks_in_round) == len(set(tracks_in_round)), (
            "a track split into pieces within a round"
        )
        for track, numbers in track_runs:
            assert numbers == list(range(len(numbers))), (
                f"{track} not from its first frame in order"
            )
        assert [(t, len(n)) for t, n in track_runs] == [
            (c.track, c.frames) for c in source.plans[r].tracks
        ]
        kinds = ["target" if f.truth == 2 else "other" for f in frames]
        mixed_in_time = mixed_in_time or (0 < kinds.count("target") and kinds[0] == "other")
        refilled = refilled or bool(source.plans[r].refilled)
        if not refilled:
            used_before_refill += tracks_in_round
    # 10 target tracks hold 50 frames (the rounds need 28): no refill; 20 others hold 100 (they need 212)
    assert mixed_in_time, "target tracks always come first: the tracks are not shuffled in time"
    assert "target" not in source.refills and source.refills["other"] == 2
    assert len(used_before_refill) == len(set(used_before_refill)), (
        "a track drawn twice before its pool ran dry"
    )
    again = ImageFolderSource(
        tree, frames_per_round=40, rounds=6, targets=[2], prevalence=prevalence, seed=5, size=None
    )
    other_seed = ImageFolderSource(
        tree, frames_per_round=40, rounds=6, targets=[2], prevalence=prevalence, seed=6, size=None
    )
    assert [f.ref for f in again.round_frames(2)] == [f.ref for f in source.round_frames(2)]
    assert [f.ref for f in other_seed.round_frames(2)] != [f.ref for f in source.round_frames(2)]


def test_folder_source_natural_share_and_resize(tree):
    source = ImageFolderSource(tree, frames_per_round=33, rounds=2, seed=0, size=(6, 4))
    frames = list(source.round_frames(1))
    assert len(frames) == 33 and {f.image.shape for f in frames} == {(4, 6, 3)}
    assert {f.truth for f in frames} <= {0, 1, 2} and source.refills == {}
    with pytest.raises(IndexError, match="round 2"):
        next(source.round_frames(2))


def test_folder_source_refuses_what_it_cannot_build(tree):
    no_targets = [e for e in tree.entries if e.label != 2]
    with pytest.raises(
        SourceError, match="round 0 needs 4 more frames but the target .* has no tracks"
    ):
        ImageFolderSource(no_targets, 40, 2, targets=[2], prevalence=[0.1], classes=tree.classes)
    with pytest.raises(SourceError, match="non-target pool has no tracks"):
        ImageFolderSource(
            [e for e in tree.entries if e.label == 2], 40, 1, targets=[2], prevalence=[0.5]
        )
    with pytest.raises(SourceError, match=r"target indices \[3\]"):
        ImageFolderSource(tree, 40, 1, targets=[3], prevalence=[0.1])
    with pytest.raises(ValueError, match="prevalence needs target"):
        ImageFolderSource(tree, 40, 1, prevalence=[0.1])
    with pytest.raises(SourceError, match="entries are empty"):
        ImageFolderSource([], 40, 1)


# ---- shared helpers -------------------------------------------------------------------------------


def test_resize_shrinks_by_area_and_keeps_what_fits():
    image = np.random.default_rng(0).integers(0, 256, size=(40, 60, 3), dtype=np.uint8)
    assert resize(image, 20).shape == (20, 20, 3)
    area = cv2.resize(image, (25, 17), interpolation=cv2.INTER_AREA)
    assert (resize(image, (25, 17)) == area).all()
    assert not (
        area == cv2.resize(image, (25, 17), interpolation=cv2.INTER_LINEAR)
    ).all()  # the check can tell
    assert (
        resize(image, (120, 80)) == cv2.resize(image, (120, 80), interpolation=cv2.INTER_LINEAR)
    ).all()
    assert resize(image, (60, 40)) is image and resize(image, None) is image
    with pytest.raises(ValueError, match="positive"):
        resize(image, (0, 4))


def test_subsampler_by_count_and_by_media_time():
    by_n = FrameSubsampler(every_n=3)
    assert [i for i in range(10) if by_n.keep(i, None)] == [0, 3, 6, 9]
    by_t = FrameSubsampler(every_s=0.2)
    # 10 fps with float-millisecond noise: exactly 0.2 s apart counts as 0.2 s
    stamps = [
        i * 100_000_000 - (1 if i % 4 == 2 else 0) for i in range(10)
    ]  # 0.2 s less a nanosecond
    assert [i for i, t in enumerate(stamps) if by_t.keep(i, t)] == [0, 2, 4, 6, 8]
    assert FrameSubsampler(every_s=0.25).kept_rate(10.0) == pytest.approx(10 / 3)
    assert (
        FrameSubsampler(every_n=5).kept_rate(25.0) == 5.0
        and FrameSubsampler().kept_rate(None) is None
    )
    with pytest.raises(ValueError, match="not both"):
        FrameSubsampler(every_n=2, every_s=1.0)
    with pytest.raises(SourceError, match="media time"):
        FrameSubsampler(every_s=1.0).keep(0, None)


def test_builtin_source_replays_the_scenario():
    cfg = scenario.ScenarioConfig(seed=2, frames_per_round=30, rounds=3)
    source = BuiltinSource(cfg)
    assert source.rounds() == 3 and source.classes == scenario.CLASSES
    frames = list(source.round_frames(1))
    expected = list(scenario.round_stream(cfg, 1))
    assert len(frames) == 30
    assert all(
        (f.image == image).all() and f.truth == label for f, (image, label) in zip(frames, expected)
    )


# ---- videos and cameras ---------------------------------------------------------------------------

FPS = 10.0


def write_video(path: Path, n: int, first: int = 0) -> Path:
    """An MJPG clip at 10 fps whose frame i is grey level 8 * (first + i)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (32, 24))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG"
    for i in range(n):
        writer.write(np.full((24, 32, 3), 8 * (first + i), dtype=np.uint8))
    writer.release()
    return path


def level(frame) -> int:
    return round(float(frame.image.mean()) / 8)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return write_video(tmp_path_factory.mktemp("video") / "clip.avi", 30)


def test_video_file_is_one_round_with_media_time(clip):
    source = VideoSource(clip, size=16)
    assert source.rounds() == 1 and source.fps == FPS and source.classes is None
    frames = list(source.round_frames(0))
    assert [level(f) for f in frames] == list(range(30))
    assert [f.t_ns for f in frames] == [pytest.approx(i * 100_000_000, abs=1000) for i in range(30)]
    assert (
        frames[7].ref == f"{clip}#7" and frames[7].track == f"{clip}@0s" and frames[7].truth is None
    )
    assert frames[0].image.shape == (16, 16, 3)
    assert next(VideoSource(clip, size=(20, 10)).round_frames(0)).image.shape == (10, 20, 3)


def test_a_video_s_tracks_are_stretches_of_media_time(clip, monkeypatch):
    # the 3 s clip at 10 fps: three 1 s stretches
    monkeypatch.setattr(capture, "VIDEO_TRACK_S", 1)
    tracks = [f.track for f in VideoSource(clip).round_frames(0)]
    assert tracks == [f"{clip}@0s"] * 10 + [f"{clip}@1s"] * 10 + [f"{clip}@2s"] * 10


def test_video_file_cut_into_rounds(clip):
    source = VideoSource(clip, frames_per_round=8)
    assert source.rounds() == 4
    sequential = [[level(f) for f in source.round_frames(r)] for r in range(4)]
    assert sequential == [
        list(range(0, 8)),
        list(range(8, 16)),
        list(range(16, 24)),
        list(range(24, 30)),
    ]
    assert [level(f) for f in VideoSource(clip, frames_per_round=8).round_frames(2)] == sequential[
        2
    ]
    assert [level(f) for f in source.round_frames(1)] == sequential[1]  # going back reads it again


def test_video_subsampling_by_count_and_by_time(clip):
    by_n = VideoSource(clip, every_n=4, frames_per_round=3)
    assert by_n.fps == FPS / 4 and by_n.rounds() == 3  # 8 kept frames: 0 4 8 ... 28
    assert [level(f) for r in range(3) for f in by_n.round_frames(r)] == list(range(0, 30, 4))
    by_t = VideoSource(clip, every_s=0.2)
    frames = list(by_t.round_frames(0))
    assert [level(f) for f in frames] == list(range(0, 30, 2))
    assert [f.ref.rsplit("#", 1)[1] for f in frames[:3]] == ["0", "2", "4"]
    assert [level(f) for f in VideoSource(clip, every_s=0.25).round_frames(0)] == list(
        range(0, 30, 3)
    )


def test_video_folder_of_rounds_and_truth_from_parent(tmp_path):
    days = tmp_path / "days"
    write_video(days / "day1" / "a.avi", 4, first=0)
    write_video(days / "day1" / "b.avi", 3, first=10)
    write_video(days / "day2" / "c.avi", 5, first=20)
    (days / "day2" / "notes.txt").write_text("ignored")
    source = VideoSource(days)
    assert source.rounds() == 2
    assert [level(f) for f in source.round_frames(0)] == [0, 1, 2, 3, 10, 11, 12]
    assert [Path(f.track).name for f in source.round_frames(0)] == ["a.avi@0s"] * 4 + [
        "b.avi@0s"
    ] * 3
    assert [level(f) for f in source.round_frames(1)] == [20, 21, 22, 23, 24]
    assert [f.t_ns for f in source.round_frames(0)][4] == 0  # media time within its own clip

    clips = tmp_path / "dashcam" / "positive"
    write_video(clips / "000001.avi", 3)
    write_video(clips / "000002.avi", 2)
    labelled = VideoSource(clips, classes=["negative", "positive"], truth_from="parent")
    assert labelled.rounds() == 2 and labelled.classes == ("negative", "positive")
    assert [f.truth for f in labelled.round_frames(1)] == [1, 1]
    with pytest.raises(SourceError, match="its folder 'positive' is none of the classes"):
        VideoSource(clips, classes=["a", "b"], truth_from="parent")
    with pytest.raises(ValueError, match="needs classes"):
        VideoSource(clips, truth_from="parent")


def test_bad_videos_are_named(tmp_path, clip):
    broken = tmp_path / "broken" / "x.mp4"
    broken.parent.mkdir()
    broken.write_bytes(b"\x00garbage" * 200)
    with pytest.raises(SourceError, match=f"cannot open video {broken}"):
        VideoSource(broken)
    with pytest.raises(SourceError, match=f"cannot open video {broken}"):
        VideoSource(broken.parent)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no video files"):
        VideoSource(tmp_path / "empty")
    (tmp_path / "empty" / "day1").mkdir()
    with pytest.raises(SourceError, match=r"round folder .*day1 holds no video files"):
        VideoSource(tmp_path / "empty")
    with pytest.raises(SourceError, match="no video file or folder"):
        VideoSource(tmp_path / "nowhere.mp4")
    write_video(tmp_path / "mixed" / "a.avi", 2)
    (tmp_path / "mixed" / "day1").mkdir()
    with pytest.raises(SourceError, match="both clips and sub-folders"):
        VideoSource(tmp_path / "mixed")
    with pytest.raises(ValueError, match="single file"):
        VideoSource(clip.parent, frames_per_round=5)


def test_camera_rounds_run_until_the_device_stops(clip):
    with CameraSource(str(clip), frames_per_round=10, size=8, every_n=2) as camera:
        assert camera.rounds() is None and camera.fps == FPS / 2
        first = list(camera.round_frames(0))
        assert [level(f) for f in first] == list(range(0, 20, 2))
        assert first[0].image.shape == (8, 8, 3) and first[0].truth is None
        rest = camera.round_frames(1)
        assert [level(next(rest)) for _ in range(5)] == [20, 22, 24, 26, 28]
        with pytest.raises(SourceError, match="stopped delivering frames after 30"):
            next(rest)
    with pytest.raises(SourceError, match="cannot open camera '/no/such/camera'"):
        CameraSource("/no/such/camera", frames_per_round=10)


def test_a_camera_s_track_is_the_wall_clock_stretch_a_frame_was_grabbed_in(clip):
    grabs = iter(
        1_000_000.0 + 0.5 * i for i in range(100)
    )  # a frame every half second of wall time
    with CameraSource(str(clip), frames_per_round=30, clock=lambda: next(grabs)) as camera:
        tracks = [f.track for f in camera.round_frames(0)]
    start, stretch = stretch_start(1_000_000.0), capture.VIDEO_TRACK_S
    assert tracks == [f"camera:{clip}@{start + stretch * (i // (2 * stretch))}s" for i in range(30)]


# ---- MCAP -----------------------------------------------------------------------------------------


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
        sent[0][2][0]["track"] = (
            "00025/00012"  # a newer frame source's track rides along; older frames have none
        )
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
    padded_bgr = np.pad(
        rgb[..., ::-1].reshape(3, 12), ((0, 0), (0, 4))
    )  # 16-byte rows for 12 bytes of pixels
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
                    "encoding": "yuv422",
                    "step": 8,
                    "data": b64(bytes(24)),
                },
            )
        ],
    )
    with pytest.raises(
        SourceError, match="c.mcap: image 0 on /cam/raw is unreadable: raw encoding 'yuv422'"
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


# ---- configuration --------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(SOURCE_KINDS))
def test_each_kind_s_spec_carries_its_kind_and_parses_to_its_class(kind):
    spec_class, source_class = SOURCE_KINDS[kind]
    assert get_args(spec_class.model_fields["kind"].annotation) == (kind,)
    assert issubclass(source_class, Source)
    with pytest.raises(ValidationError) as caught:
        parse_source_spec({"kind": kind, "no_such_field": 1})
    # the union routed it to this kind's spec, which names the field it forbids
    assert (kind, "no_such_field") in [e["loc"][:2] for e in caught.value.errors()]
    impostor = create_model("Impostor", kind=(str, kind))()  # the kind's name, not its spec
    with pytest.raises(TypeError, match="not a source spec"):
        open_source(impostor, frames_per_round=1, rounds=1, seed=0)


def test_specs_validate_and_open(tmp_path, tree, clip):
    spec = parse_source_spec(
        {
            "kind": "folder",
            "root": "signs",
            "split": "stream",
            "fractions": {"bootstrap": 0.2, "test": 0.2, "stream": 0.6},
            "targets": ["00002"],
            "prevalence": [0.25],
            "size": [6, 4],
        }
    )
    assert isinstance(spec, FolderSpec) and spec.size == (6, 4) and spec.split_seed == 0
    source = open_source(spec, frames_per_round=20, rounds=2, seed=1, base_dir=tmp_path)
    frames = list(source.round_frames(0))
    assert len(frames) == 20 and sum(f.truth == 2 for f in frames) == 5
    stream_tracks = {
        e.track for e in tree.split({"bootstrap": 0.2, "test": 0.2, "stream": 0.6})["stream"]
    }
    assert {f.track for f in frames} <= stream_tracks  # never a bootstrap or test track
    whole = open_source(
        {"kind": "folder", "root": str(tmp_path / "signs"), "targets": [2]},
        frames_per_round=20,
        rounds=1,
        seed=0,
    )
    assert whole.rounds() == 1 and next(whole.round_frames(0)).image.shape == (32, 32, 3)
    with pytest.raises(SourceError, match="no class folder '25'"):
        open_source(
            {"kind": "folder", "root": "signs", "targets": ["25"], "prevalence": [0.1]},
            frames_per_round=20,
            rounds=1,
            seed=0,
            base_dir=tmp_path,
        )

    for bad, message in [
        ({"kind": "folder", "root": "x", "colour": "red"}, "Extra inputs"),
        ({"kind": "folder", "root": "x", "split": "stream"}, "split and fractions go together"),
        ({"kind": "folder", "root": "x", "split": "s", "fractions": {"s": 0.5}}, "add up to 1"),
        ({"kind": "folder", "root": "x", "prevalence": [0.1]}, "target classes"),
        ({"kind": "video", "path": "x", "every_n": 2, "every_s": 1.0}, "not both"),
        ({"kind": "video", "path": "x", "truth_from": "parent"}, "needs classes"),
        ({"kind": "webcam"}, "does not match any of the expected tags"),
    ]:
        with pytest.raises(ValidationError, match=message):
            parse_source_spec(bad)

    video = open_source(
        {"kind": "video", "path": clip.name, "frames_per_round": 10, "size": 8},
        frames_per_round=600,
        rounds=4,
        seed=0,
        base_dir=clip.parent,
    )
    assert video.rounds() == 3 and len(list(video.round_frames(2))) == 10
    camera = open_source(
        {"kind": "camera", "device": str(clip), "every_n": 3}, frames_per_round=4, rounds=4, seed=0
    )
    assert [level(f) for f in camera.round_frames(0)] == [0, 3, 6, 9]
    camera.close()
    cfg = scenario.ScenarioConfig(frames_per_round=5, rounds=2)
    assert isinstance(
        open_source({"kind": "builtin"}, frames_per_round=5, rounds=2, seed=0, builtin=cfg),
        BuiltinSource,
    )
    with pytest.raises(ValueError, match="scenario config"):
        open_source({"kind": "builtin"}, frames_per_round=5, rounds=2, seed=0)


# ---- the shared data sets -------------------------------------------------------------------------


def needs(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture(scope="module")
def gtsrb() -> ImageTree:
    return ImageTree(needs("gtsrb", "train"))  # indexed once: ~39k names


def test_gtsrb_replays_road_work_at_the_asked_prevalence(gtsrb):
    assert len(gtsrb.classes) == 43 and gtsrb.classes[25] == "00025"
    assert 39_000 <= len(gtsrb.entries) <= 39_300 and all(
        e.path.suffix == ".ppm" for e in gtsrb.entries
    )
    tracks = gtsrb.tracks()
    assert max(len(f) for f in tracks.values()) == 30
    road_work = [t for t, f in tracks.items() if f[0].label == 25]
    assert len(road_work) == 50
    split = gtsrb.split({"bootstrap": 0.2, "test": 0.2, "stream": 0.6}, seed=0)
    owner = {}
    for name, entries in split.items():
        for e in entries:
            assert owner.setdefault(e.track, name) == name
    assert len({e.track for e in split["test"] if e.label == 25}) == 10
    d0 = select(split["bootstrap"], per_class=20, tracks_per_class={25: 2}, seed=0)
    assert len({e.track for e in d0 if e.label == 25}) <= 2 and {e.label for e in d0} == set(
        range(43)
    )
    source = ImageFolderSource(
        split["stream"],
        frames_per_round=120,
        rounds=2,
        targets=[25],
        prevalence=[0.1, 0.3],
        seed=0,
        size=32,
        classes=gtsrb.classes,
    )
    for r, share in enumerate([0.1, 0.3]):
        frames = list(source.round_frames(r))
        assert len(frames) == 120 and {f.image.shape for f in frames} == {(32, 32, 3)}
        assert sum(f.truth == 25 for f in frames) == round(share * 120)
        assert all(f.track in {e.track for e in split["stream"]} for f in frames[:5])
        names = [(f.track, Path(f.ref).name) for f in frames]
        for track in {t for t, _ in names}:
            run = [n for t, n in names if t == track]
            assert run == sorted(run)  # in frame order
        starts = [i for i in range(1, 120) if frames[i].track != frames[i - 1].track]
        assert len(starts) + 1 == len({f.track for f in frames})  # each track one contiguous run


def test_orl_faces_load_as_rgb():
    tree = ImageTree(needs("orl_faces"))
    assert len(tree.classes) == 40 and len(tree.entries) == 400
    assert len(tree.tracks()) == 400  # plain names: every image is its own track
    assert read_rgb(tree.entries[0].path).shape == (112, 92, 3)
    images, labels = load_arrays(
        [e for e in tree.entries if tree.classes[e.label] == "s1"], (92, 112)
    )
    assert images.shape == (10, 112, 92, 3) and set(labels.tolist()) == {tree.class_index("s1")}
    assert (images[..., 0] == images[..., 1]).all() and (images[..., 1] == images[..., 2]).all()


def test_dashcam_clips_decode_whole_with_truth_from_their_folder():
    positive = needs("dashcam", "testing", "positive")
    clips = sorted(positive.glob("*.mp4"))
    one = VideoSource(clips[0], size=64)
    assert one.fps == 25.0
    frames = list(one.round_frames(0))
    assert len(frames) == 100 and frames[0].image.shape == (64, 64, 3)
    assert frames[-1].t_ns == pytest.approx(99 * 40_000_000, abs=1_000_000)
    native = next(VideoSource(clips[0]).round_frames(0))
    assert native.image.shape == (720, 1280, 3)
    labelled = VideoSource(
        positive, every_s=0.2, size=32, classes=("negative", "positive"), truth_from="parent"
    )
    assert labelled.rounds() == len(clips) and labelled.fps == 5.0
    kept = list(labelled.round_frames(0))
    assert len(kept) == 20 and {f.truth for f in kept} == {1}
