"""The folder kind (harvestnet/sources/folder.py): an image tree replayed as rounds of whole
tracks at a per-round prevalence, on trees written here and on GTSRB where it is present."""

import math
from pathlib import Path

import pytest
from source_files import needs, signs_tree, whose

from harvestnet.sources import SourceError
from harvestnet.sources.folder import ImageFolderSource
from harvestnet.sources.tree import ImageTree, select


@pytest.fixture
def tree(tmp_path) -> ImageTree:
    return signs_tree(tmp_path)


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
