"""D^0 and the test set: from the scenario, from a folder source's splits, or from trees the trainer names."""

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import launch
from source_files import clip_tree, write_clip

from harvestnet import scenario, sources, topology
from harvestnet.initial_data import initial_data

ROOT = Path(__file__).resolve().parents[1]


def trainer_params(**kw):
    p = dict(
        bootstrap_per_class=20,
        bootstrap_targets=4,
        bootstrap_target_tracks=1,
        test_per_class=10,
        targets=[2],
        bootstrap_dir=None,
        test_dir=None,
        seed=0,
        arch="small_cnn",
        clip_every_n=1,
        clip_every_s=None,
    )
    p.update(kw)
    return SimpleNamespace(**p)


def write_tree(root: Path, classes=3, tracks=6, frames=5) -> Path:
    for c in range(classes):
        (root / f"c{c}").mkdir(parents=True)
        for t in range(tracks):
            for f in range(frames):
                img = np.full((8, 8, 3), 40 * c + t, np.uint8)
                cv2.imwrite(str(root / f"c{c}" / f"{t:05d}_{f:05d}.png"), img)
    return root


def folder_topology(tmp_path, source: str) -> topology.Topology:
    text = (
        (ROOT / "topology.yaml")
        .read_text()
        .replace(
            "params: {source: {kind: builtin}, seed: 0, encoding: png}",
            f"params: {{source: {source}, seed: 0}}",
        )
    )
    path = tmp_path / "topo.yaml"
    path.write_text(text)
    return topology.load(path)


def test_builtin_scenario_gives_every_class_and_few_targets(tmp_path):
    topo = topology.load(ROOT / "topology.yaml", [f"storage.root={tmp_path}"])
    data = initial_data(topo, trainer_params(targets=[scenario.TARGET_CLASS]))
    assert data.classes == scenario.CLASSES
    _, labels = data.bootstrap
    assert (labels == scenario.TARGET_CLASS).sum() == 4
    assert set(np.unique(data.test[1])) == set(range(len(scenario.CLASSES)))


def test_folder_source_splits_by_track_and_keeps_the_target_rare(tmp_path):
    write_tree(tmp_path / "tree")
    topo = folder_topology(
        tmp_path,
        "{kind: folder, root: tree, targets: [c2], split: stream, "
        "fractions: {bootstrap: 0.34, test: 0.33, stream: 0.33}, size: 8}",
    )
    data = initial_data(topo, trainer_params())
    assert data.classes == ("c0", "c1", "c2")
    images, labels = data.bootstrap
    assert images.shape[1:] == (32, 32, 3)  # the trainer's model's input size, not the source's
    assert (labels == 2).sum() == 5  # one whole track of the target
    assert (labels == 0).sum() == 10  # both bootstrap tracks of c0 (2 of 6 tracks)
    assert len(data.bootstrap_tracks) == len(labels) and len(set(data.bootstrap_tracks)) == 5

    # no track is in two places: a track's pixel value is unique per class, so compare values
    def tracks_of(arr):
        return {int(x) for x in arr[:, 0, 0, 0]}

    assert not tracks_of(data.bootstrap[0]) & tracks_of(data.test[0])
    stream = sources.open_source(
        topo.stages["source"].params.source,
        frames_per_round=20,
        rounds=1,
        seed=0,
        base_dir=tmp_path,
    )
    played = {int(f.image[0, 0, 0]) for f in stream.round_frames(0)}
    assert not played & (tracks_of(data.bootstrap[0]) | tracks_of(data.test[0]))


def test_a_source_without_splits_needs_trees_named_by_the_trainer(tmp_path):
    write_tree(tmp_path / "tree")
    write_tree(tmp_path / "d0")
    write_tree(tmp_path / "held_out", tracks=2)
    topo = folder_topology(tmp_path, "{kind: folder, root: tree, targets: [c2], size: 8}")
    with pytest.raises(ValueError, match="bootstrap_dir"):
        initial_data(topo, trainer_params())
    with pytest.raises(ValueError, match="test_dir"):
        initial_data(topo, trainer_params(bootstrap_dir=Path("d0")))
    data = initial_data(topo, trainer_params(bootstrap_dir=Path("d0"), test_dir=Path("held_out")))
    assert len(data.test[1]) == 3 * 2 * 5


def test_trees_with_other_classes_are_refused(tmp_path):
    write_tree(tmp_path / "tree")
    write_tree(tmp_path / "d0", classes=2)
    topo = folder_topology(tmp_path, "{kind: folder, root: tree, targets: [c2], size: 8}")
    with pytest.raises(ValueError, match="share one class list"):
        initial_data(topo, trainer_params(bootstrap_dir=Path("d0"), test_dir=Path("tree")))


def test_trees_of_labelled_clips_give_d0_and_the_test_set_split_by_clip(tmp_path):
    levels = clip_tree(tmp_path / "d0", clips=3, n=10, size=(160, 90))
    clip_tree(tmp_path / "held_out", clips=2, n=10, size=(160, 90), first=6)
    write_clip(tmp_path / "drive.mp4", 90, 10, size=(160, 90))
    topo = folder_topology(tmp_path, "{kind: video, path: drive.mp4, size: null}")
    params = trainer_params(
        targets=[1], bootstrap_dir=Path("d0"), test_dir=Path("held_out"), clip_every_n=2
    )
    data = initial_data(topo, params)
    assert data.classes == ("c0", "c1")
    images, labels = data.bootstrap
    assert images.shape[1:] == (32, 32, 3)
    # every non-target clip, one whole target clip (bootstrap_target_tracks), 5 kept frames each
    assert labels.tolist().count(0) == 15 and labels.tolist().count(1) == 5
    assert set(data.bootstrap_tracks) <= set(levels)
    for image, track in zip(images, data.bootstrap_tracks):
        assert abs(float(image.mean()) - levels[track]) < 6  # the clip's own frames
    assert len(data.test[1]) == 2 * 2 * 5


def _check(tmp_path, *args):
    # the drive carries no truth (no truth_from): a person labels it
    web = ["--set", "stages.annotator.params.mode=web"]
    return launch(str(tmp_path / "topo.yaml"), *web, *args, timeout=120)


def test_a_trainer_without_d0_is_refused_by_check_and_at_launch_at_the_field_to_set(tmp_path):
    write_clip(tmp_path / "drive.mp4", 90, 10, size=(160, 90))
    topo = folder_topology(tmp_path, "{kind: video, path: drive.mp4, size: null}")
    line = next(
        i for i, text in enumerate(topo.path.read_text().splitlines(), 1) if "kind: trainer" in text
    )
    for args in (["--check"], []):
        run = _check(tmp_path, *args)
        assert run.returncode == 2, run.stderr
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
        assert (
            f"topo.yaml:{line + 1}: stages.trainer.params.bootstrap_dir: the trainer needs D^0"
            in (run.stderr)
        )
    assert not (tmp_path / "harvestnet-run").exists()  # nothing was started
    clip_tree(tmp_path / "d0", clips=2, n=4, size=(160, 90))
    run = _check(tmp_path, "--check", "--set", "stages.trainer.params.bootstrap_dir=d0")
    assert "stages.trainer.params.test_dir: the trainer needs an independent test set" in run.stderr
    run = _check(
        tmp_path,
        "--check",
        "--set",
        "stages.trainer.params={bootstrap_dir: d0, test_dir: d0, targets: [2]}",
    )
    assert "stages.trainer.params.targets: [2] are not class indices: there are 2 classes" in (
        run.stderr
    )
    good = ["--set", "stages.trainer.params={bootstrap_dir: d0, test_dir: d0, targets: [1]}"]
    run = _check(tmp_path, "--check", *good)
    # the trainer's two classes are every stage's: the sampler's default target 3 is not one
    assert (
        "stages.sampler.params.targets: [3] are not class indices: the trainer's data have 2"
        in (run.stderr)
    )
    targets = [
        "--set",
        "stages.sampler.params.targets=[1]",
        "--set",
        "stages.tuner.params.targets=[1]",
    ]
    run = _check(tmp_path, "--check", *good, *targets)
    assert run.returncode == 0, run.stderr
