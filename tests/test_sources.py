"""The sources package as a whole: the kind table, the specs and open_source, the shared image
helpers, and the built-in scenario's source."""

from pathlib import Path
from typing import get_args

import cv2
import numpy as np
import pytest
from pydantic import ValidationError, create_model
from source_files import level, signs_tree, thirty_frame_clip

from harvestnet import scenario
from harvestnet.images import resize
from harvestnet.sources import (
    SOURCE_KINDS,
    FolderSpec,
    Source,
    SourceError,
    open_source,
    parse_source_spec,
)
from harvestnet.sources.builtin import BuiltinSource
from harvestnet.sources.tree import ImageTree


@pytest.fixture
def tree(tmp_path) -> ImageTree:
    return signs_tree(tmp_path)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return thirty_frame_clip(tmp_path_factory.mktemp("video"))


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
