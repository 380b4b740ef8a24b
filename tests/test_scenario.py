import hashlib
import time

import cv2
import numpy as np
import pytest

from harvestnet import scenario
from harvestnet.scenario import (
    CLASSES,
    TARGET_CLASS,
    ScenarioConfig,
    bootstrap_set,
    look_rounds,
    round_look,
    round_stream,
    test_set,
)

CFG = ScenarioConfig()


def _round(cfg: ScenarioConfig, r: int) -> tuple[np.ndarray, np.ndarray]:
    frames, labels = zip(*round_stream(cfg, r))
    return np.stack(frames), np.array(labels)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of True."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _warm_pixels(frames: np.ndarray) -> np.ndarray:
    """Saturated orange-to-yellow pixels: in target frames, the target's own."""
    hsv = cv2.cvtColor(frames.reshape(-1, frames.shape[2], 3), cv2.COLOR_RGB2HSV).reshape(
        frames.shape
    )
    return (hsv[..., 0] >= 5) & (hsv[..., 0] <= 40) & (hsv[..., 1] > 170) & (hsv[..., 2] > 100)


def _warm_hue(frames: np.ndarray) -> float:
    hsv = cv2.cvtColor(frames.reshape(-1, frames.shape[2], 3), cv2.COLOR_RGB2HSV).reshape(
        frames.shape
    )
    return float(hsv[..., 0][_warm_pixels(frames)].mean())


def test_round_stream_shapes_count_and_determinism():
    frames, labels = _round(CFG, 0)
    assert frames.shape == (CFG.frames_per_round, 32, 32, 3) and frames.dtype == np.uint8
    assert labels.dtype == np.int64 and set(labels) <= set(range(len(CLASSES)))
    again, again_labels = _round(CFG, 0)
    assert np.array_equal(frames, again) and np.array_equal(labels, again_labels)
    other, _ = _round(ScenarioConfig(seed=1), 0)
    assert not np.array_equal(frames, other)
    assert not np.array_equal(frames, _round(CFG, 2)[0])
    small, _ = _round(ScenarioConfig(frames_per_round=50, size=24), 3)
    assert small.shape == (50, 24, 24, 3)


def test_prevalence_per_round_including_the_empty_round():
    lo = CFG.track_length[0]
    for r in range(len(CFG.prevalence) + 1):  # one past the end: prevalence cycles
        _, labels = _round(CFG, r)
        share = CFG.prevalence[r % len(CFG.prevalence)]
        got = np.mean(labels == TARGET_CLASS)
        assert abs(got - share) <= lo / CFG.frames_per_round + 1e-9, (r, got, share)
        if share == 0:
            assert got == 0
    _, labels = _round(CFG, 0)
    assert all(np.sum(labels == c) > 50 for c in range(3))  # every common class shows up


def test_objects_come_in_contiguous_growing_tracks():
    # Target counts that do not divide into whole tracks (120, 7 and 89 frames) must still
    # come out as whole tracks.
    cfg = ScenarioConfig(track_length=(4, 5), prevalence=(0.2, 7 / 600, 89 / 600))
    singles = grew = 0
    for r in range(3):
        frames, labels = _round(cfg, r)
        runs = _runs(labels == TARGET_CLASS)
        assert runs
        for start, end in runs:
            assert end - start >= 4, (
                r,
                start,
                end,
            )  # a target never flickers in for a frame or two
            if end - start <= 5:  # a single track, not two adjacent ones
                warm = _warm_pixels(frames[start:end]).sum(axis=(1, 2))
                singles += 1
                grew += warm[-1] > warm[0]
    assert singles >= 10 and grew >= 0.8 * singles  # the object comes closer over its track


def test_drift_changes_the_target_look_between_rounds():
    looks = [round_look(CFG, r) for r in range(8)]
    assert looks[0] == 0 and looks == sorted(looks) and looks[1] == pytest.approx(CFG.drift)
    assert looks[5] == looks[7] == 1.0  # the look holds once it is fully drifted
    hues = []
    for r in (0, 2, 5):
        frames, labels = _round(CFG, r)
        hues.append(_warm_hue(frames[labels == TARGET_CLASS]))
    assert hues[0] + 2 < hues[1] < hues[2] - 2 and hues[2] - hues[0] > 8, (
        hues
    )  # orange, then toward yellow
    frozen = ScenarioConfig(drift=0.0)
    assert round_look(frozen, 5) == 0
    late, labels = _round(frozen, 5)
    early, early_labels = _round(frozen, 0)
    # Without drift only the objects' own colour jitter remains.
    assert (
        abs(
            _warm_hue(late[labels == TARGET_CLASS]) - _warm_hue(early[early_labels == TARGET_CLASS])
        )
        < 5
    )


def test_bootstrap_set_is_rare_in_targets_and_in_the_first_look():
    images, labels = bootstrap_set(CFG, per_class=30, target_count=8)
    assert images.shape == (98, 32, 32, 3) and images.dtype == np.uint8 and labels.dtype == np.int64
    assert np.bincount(labels).tolist() == [30, 30, 30, 8]
    d0_hue = _warm_hue(images[labels == TARGET_CLASS])
    frames, round_labels = _round(CFG, 0)
    assert abs(d0_hue - _warm_hue(frames[round_labels == TARGET_CLASS])) < 3
    again, _ = bootstrap_set(CFG, per_class=30, target_count=8)
    assert np.array_equal(images, again)


def test_test_set_is_balanced_covers_all_looks_and_is_independent():
    images, labels = test_set(CFG, per_class=60)
    assert images.shape == (240, 32, 32, 3) and images.dtype == np.uint8
    assert np.bincount(labels).tolist() == [60] * 4
    targets = images[labels == TARGET_CLASS]
    # skip tiny, dim ones
    hues = np.array([_warm_hue(t[None]) for t in targets if _warm_pixels(t[None]).any()])
    d0_images, d0_labels = bootstrap_set(CFG)
    assert hues.mean() > _warm_hue(d0_images[d0_labels == TARGET_CLASS]) + 4  # more than D0's look
    first, last = _round(CFG, 0), _round(CFG, 5)
    first_hue = _warm_hue(first[0][first[1] == TARGET_CLASS])
    last_hue = _warm_hue(last[0][last[1] == TARGET_CLASS])
    assert np.mean(hues < first_hue + 2) > 0.1  # the first look is there...
    assert 0.2 < np.mean(hues > (first_hue + last_hue) / 2) < 0.7  # ...and so are the late ones
    seen = {f.tobytes() for f in bootstrap_set(CFG)[0]} | {
        f.tobytes() for r in range(3) for f in _round(CFG, r)[0]
    }
    assert not any(f.tobytes() in seen for f in images)


def test_the_test_set_does_not_depend_on_the_runs_length():
    # runs of 2 and 30 rounds are scored on one set, so their F1 can be compared
    sets = [test_set(ScenarioConfig(seed=4, rounds=n), per_class=20) for n in (2, 6, 30)]
    assert all(np.array_equal(s[0], sets[0][0]) for s in sets)
    assert look_rounds(CFG) == 6 and look_rounds(ScenarioConfig(drift=0.0)) == 1
    assert look_rounds(ScenarioConfig(drift=0.3)) == 5  # looks 0, .3, .6, .9, 1


def test_rendering_is_fast():
    started = time.perf_counter()
    _round(CFG, 2)
    assert time.perf_counter() - started < 2.0  # well under 1 s when the machine is not busy


def test_config_is_validated():
    with pytest.raises(ValueError):
        ScenarioConfig(prevalence=())
    with pytest.raises(ValueError):
        ScenarioConfig(track_length=(5, 3))
    with pytest.raises(ValueError):
        next(round_stream(CFG, -1))


# sha256 over frames and labels, from the whole-round renderer that came before the track-by-track
# one. Published results were measured on these frames, so they must not change.
REFERENCE_ROUNDS = [
    (ScenarioConfig(), 0, "4c4d9748369283078d5d9cfa4f94731917d2a5f5fa5b4f87037356a9b610d860"),
    (
        ScenarioConfig(),
        1,
        "ef30073b0224f21ebe1358a6f9a49c68b9b30174ce31fed401d0afd128185fd7",
    ),  # no targets
    (
        ScenarioConfig(frames_per_round=1500),
        2,
        "dbb6bbd68f6dbdb5a48f70dfda6c47e6b8987565f7ee79f55eb12eb98d3fe843",
    ),
    (
        ScenarioConfig(seed=7, size=48, frames_per_round=200, track_length=(1, 3)),
        3,
        "6f726a524b0565f98fd6014366b4088e721513b7b9783419a7754786a213d9be",
    ),
    (
        ScenarioConfig(seed=2, frames_per_round=97, prevalence=(1.0,)),
        0,  # a trimmed last track
        "077f5c2182e3fb1e7598a07e6363e7f09cfbd24c4b2c5de3d68af2351bcb85f0",
    ),
]


@pytest.mark.parametrize("cfg, r, digest", REFERENCE_ROUNDS)
def test_round_stream_is_byte_identical_to_the_reference(cfg, r, digest):
    h = hashlib.sha256()
    for frame, label in round_stream(cfg, r):
        assert (
            frame.shape == (cfg.size, cfg.size, 3)
            and frame.dtype == np.uint8
            and type(label) is int
        )
        h.update(frame.tobytes())
        h.update(label.to_bytes(1, "little"))
    assert h.hexdigest() == digest


def test_bootstrap_and_test_sets_are_byte_identical_to_the_reference():
    def digest(images, labels):
        assert labels.dtype == np.int64
        return hashlib.sha256(images.tobytes() + labels.tobytes()).hexdigest()

    assert (
        digest(*bootstrap_set(ScenarioConfig(seed=3), per_class=40, target_count=12))
        == "ea7dc155f94f897c0732db3389fa206f3cca6acd85ce420627ca9967cada3e74"
    )
    assert (
        digest(*test_set(ScenarioConfig(seed=4), per_class=20))
        == "71eb4ee28efe83125e53eb1bdcd58d6749f7a15ed1c7450c2078b9afe241be9b"
    )


def test_round_stream_draws_frames_as_they_are_played(monkeypatch):
    # The first frame must not wait for the whole round: count the frames drawn so far by their
    # lane dashes (one call per frame).
    drawn = []
    lane_dashes = scenario._lane_dashes
    monkeypatch.setattr(scenario, "_lane_dashes", lambda *a: (drawn.append(1), lane_dashes(*a)))
    stream = round_stream(ScenarioConfig(frames_per_round=1500), 0)
    next(stream)
    assert 1 <= len(drawn) <= CFG.track_length[1]  # the first track only
    for _ in range(99):
        next(stream)
    assert 100 <= len(drawn) < 100 + CFG.track_length[1]
