"""The image-tree index (harvestnet/sources/tree.py) on trees written here and on ORL where
it is present: classes, tracks and frame order, the split by track, the selection of whole tracks,
and the loading of a selection."""

import cv2
import numpy as np
import pytest
from source_files import gtsrb_like, needs, pixel, signs_tree, whose, write_clip, write_rgb

from harvestnet.sources import SourceError
from harvestnet.sources.base import read_rgb
from harvestnet.sources.tree import ImageTree, group_tracks, load_arrays, select


@pytest.fixture
def tree(tmp_path) -> ImageTree:
    return signs_tree(tmp_path)


def test_tree_indexes_classes_tracks_and_frame_order(tmp_path):
    # 12 frames: FFFFF order is numeric, not by name
    root = gtsrb_like(tmp_path / "signs", [2, 1], frames=12)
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


def test_a_tree_of_clips_indexes_their_kept_frames_as_tracks_of_10_s(tmp_path):
    write_clip(tmp_path / "tree" / "a" / "long.mp4", 60, 300, size=(64, 48), fps=25)  # 12 s
    write_clip(tmp_path / "tree" / "b" / "short.mp4", 180, 20, size=(64, 48), fps=25)
    tree = ImageTree(tmp_path / "tree", every_n=5)
    assert tree.classes == ("a", "b") and tree.fps == 5
    tracks = tree.tracks()
    assert [len(tracks[t]) for t in ("a/long.mp4@0s", "a/long.mp4@10s", "b/short.mp4@0s")] == [
        50,
        10,
        4,
    ]
    assert [e.at for e in tracks["a/long.mp4@10s"][:2]] == [250, 255]
    images, labels = load_arrays(tracks["a/long.mp4@10s"][:3] + tracks["b/short.mp4@0s"], 8)
    assert images.shape == (7, 8, 8, 3) and labels.tolist() == [0] * 3 + [1] * 4
    assert abs(int(images[0].mean()) - 60) <= 4 and abs(int(images[-1].mean()) - 180) <= 4
    with pytest.raises(ValueError, match="not both"):
        ImageTree(tmp_path / "tree", every_n=2, every_s=1.0)
