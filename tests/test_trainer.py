"""The trainer stage run by the stage kit: when it trains a round whose caches do not all come."""

import time

from conftest import ROOT

from harvestnet.stages.testing import StageKit, make

DEADLINE_S = 0.5
SMALL = [
    "stages.trainer.params.epochs_bootstrap=1",
    "stages.trainer.params.epochs=1",
    "stages.trainer.params.bootstrap_per_class=10",
    "stages.trainer.params.test_per_class=5",
    f"rounds.deadline_s={DEADLINE_S}",
]


def started_trainer(tmp_path, text: str | None = None, *more: str) -> StageKit:
    text = text or (ROOT / "topology.yaml").read_text()
    kit = StageKit(text, "trainer", tmp_path, overrides=[*SMALL, *more])
    kit.start()
    kit.tick()  # f^0
    assert [m["version"] for m in kit.published("model")] == [0]
    return kit


def test_a_round_whose_cache_never_comes_is_trained_at_the_deadline_from_its_end(tmp_path):
    """Issue 24, item 4: the deadline counted from a round's first label, so a round none of whose
    caches came (a cloud disk full, an uploader gone) never trained and lockstep hung. It counts
    from the robot's end marker now."""
    kit = started_trainer(tmp_path)
    try:
        time.sleep(DEADLINE_S * 2)
        kit.tick()
        assert len(kit.published("model")) == 1  # nothing ended yet: nothing to wait for
        kit.feed("rounds", make.marker(round=3, event="end", frames=1500))  # far ahead: forged
        kit.feed("rounds", make.marker(round=0, event="end", frames=1500))
        kit.tick()
        assert len(kit.published("model")) == 1  # the deadline has not passed
        time.sleep(DEADLINE_S * 1.5)
        kit.tick()
        model = kit.published("model")[-1]
        assert (model["version"], model["through_round"]) == (1, 0)
        assert model["metrics"]["caches_missing"] == ["sampler"]
        assert any("after the round ended): training with 0 of 1 caches" in m for m in kit.logs())
        kit.feed("rounds", make.marker(round=0, event="end", frames=1500))  # a replay
        time.sleep(DEADLINE_S * 1.5)
        kit.tick()
        assert len(kit.published("model")) == 2  # round 1 has not ended
        assert set(kit.stage.waiting_since) == {0}  # round 3's was not taken
    finally:
        kit.close()


def test_without_the_robots_markers_the_deadline_counts_from_the_first_cache(tmp_path):
    """A topology that wires no round markers to the trainer keeps the older clock."""
    text = (
        (ROOT / "topology.yaml").read_text()
        + """  pq:
    kind: sampler
    params: {policy: priority, targets: [3], cache_size: 40}
    inputs: {predictions: inference.predictions, rounds: inference.rounds}
  pq_cache:
    kind: cache_writer
    inputs: {frames: source.frames, decisions: pq.decisions, rounds: pq.rounds}
"""
    )
    kit = started_trainer(tmp_path, text, "stages.trainer.inputs={labelled: annotator.labelled}")
    try:
        kit.tick()
        kit.feed("labelled", make.labelled(round=0))  # the threshold sampler's cache, not pq's
        kit.tick()
        assert len(kit.published("model")) == 1
        time.sleep(DEADLINE_S * 1.5)
        kit.tick()
        assert kit.published("model")[-1]["metrics"]["caches_missing"] == ["pq"]
        assert any("after its first cache): training with 1 of 2" in m for m in kit.logs())
    finally:
        kit.close()
