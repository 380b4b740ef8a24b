"""Several sampler stages, each with its own policy, budget and cache, on one prediction stream:
real processes through the launcher, checked against every decision they published."""

import json
import threading

import pytest
from conftest import ROOT, launch, listen

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.storage import layout
from harvestnet.storage.round_cache import read_round_cache

ROUNDS, FRAMES, N = 2, 400, 8
ARMS = {
    "pq": "priority",
    "rand": "random",
    "oracle": "oracle",
    "near": "threshold",
    "spread": "threshold, diverse: true, fill: true",
    "explore": "threshold, explore: 0.25",
}


def topology_with_arms(tmp_path):
    text = (ROOT / "topology.yaml").read_text()
    text = text.replace(
        "ready: [inference.ready, sampler.ready]",
        "ready: [inference.ready, sampler.ready, " + ", ".join(f"{a}.ready" for a in ARMS) + "]",
    )
    for arm, rule in ARMS.items():
        # near: the embedding-distance threshold ρ, fitted and sent (with the references) by a tuner of its own
        score, tuner = ("distance", "tuner_near") if arm == "near" else ("confidence", "tuner")
        text += f"""  {arm}:
    kind: sampler
    params: {{policy: {rule}, score: {score}, targets: [3], cache_size: {N}, seed: 7, threshold: 1.0}}
    inputs: {{predictions: inference.predictions, rounds: inference.rounds, params: {tuner}.params}}
  {arm}_cache:
    kind: cache_writer
    inputs: {{frames: source.frames, decisions: {arm}.decisions, rounds: {arm}.rounds}}
"""
    text += """  tuner_near:
    kind: threshold_tuner
    params: {score: distance, references: 5, targets: [3]}
    inputs: {model: trainer.model}
"""
    path = tmp_path / "arms.yaml"
    path.write_text(text)
    return path


def left_in_cache(decisions: list[dict]) -> set[str]:
    """The frames a round's decisions cached and did not evict later."""
    held = set()
    for d in sorted(decisions, key=lambda d: d["seq"]):
        held |= {d["frame_id"]} if d["cached"] else set()
        held.discard(d["evicts"])
    return held


@pytest.mark.integration
def test_each_policy_fills_its_own_cache_as_it_should(tmp_path, router_endpoint):
    path = topology_with_arms(tmp_path)
    overrides = [
        f"rounds.count={ROUNDS}",
        f"rounds.frames_per_round={FRAMES}",
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{router_endpoint}]",
        "stages.trainer.params.epochs_bootstrap=5",
        "stages.trainer.params.epochs=2",
        "stages.source.params.prevalence=[0.05,0.1]",
    ]  # targets in every round, for the oracle
    topo = topology.load(path, overrides)
    decisions, stop = [], threading.Event()
    listener = threading.Thread(
        target=listen,
        args=(
            router_endpoint,
            keys.pipeline_wildcard(topo.pipeline, "decisions"),
            schemas.DECISION,
            decisions,
            stop,
        ),
    )
    listener.start()
    try:
        run = launch(str(path), *sum((["--set", o] for o in overrides), []), timeout=600)
    finally:
        stop.set()
        listener.join()
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]

    caches = layout.cache_dir(tmp_path / "run", "local")
    for r in range(ROUNDS):
        seen = {
            arm: [d for d in decisions if d["sampler"] == arm and d["round"] == r] for arm in ARMS
        }
        assert all(len(v) == FRAMES for v in seen.values()), {a: len(v) for a, v in seen.items()}
        items = {arm: read_round_cache(layout.round_cache_path(caches, arm, r)) for arm in ARMS}

        # priority queue: exactly the round's N highest target confidences
        best = sorted(seen["pq"], key=lambda d: (-d["score"], d["seq"]))[:N]
        assert sorted(it.seq for it in items["pq"]) == sorted(d["seq"] for d in best)
        assert (
            sum(d["evicts"] is not None for d in seen["pq"])
            == sum(d["cached"] for d in seen["pq"]) - N
        )

        # random: a full cache drawn from the whole round, not its first N frames
        assert len(items["rand"]) == N
        assert max(it.seq for it in items["rand"]) >= N

        # oracle: true targets only, first come
        assert 0 < len(items["oracle"]) <= N
        assert all(it.truth == 3 for it in items["oracle"])
        first_targets = [
            d["seq"] for d in sorted(seen["oracle"], key=lambda d: d["seq"]) if d["cached"]
        ]
        assert sorted(it.seq for it in items["oracle"]) == first_targets

        # diverse with fill, and explore: a full cache, of exactly the frames its decisions left
        for arm in ("spread", "explore"):
            held = left_in_cache(seen[arm])
            assert {it.frame_id for it in items[arm]} == held and len(held) == N
        # explore: a quarter of it never given to frames that pass θ
        passed = {d["frame_id"] for d in seen["explore"] if d["score"] > d["threshold"]}
        assert len(left_in_cache(seen["explore"]) & passed) <= N - N // 4

        # distance threshold: every frame got a distance; it cached exactly those below ρ (within N)
        near = sorted(seen["near"], key=lambda d: d["seq"])
        assert all(d["score"] >= 0 for d in near)
        passing = [d["seq"] for d in near if d["score"] < d["threshold"]][:N]
        assert sorted(it.seq for it in items["near"]) == passing
        assert {d["params_version"] for d in near} == {
            r + 1
        }  # ρ and references fitted after round r-1

    # every cache was uploaded and labelled before its round's model was trained
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    for r in range(ROUNDS):
        assert set(report["rows"][str(r)]["caches"]) == {"sampler", *ARMS}


def test_a_threshold_no_score_reaches_is_not_applied(tmp_path):
    """Issue 24: θ of -5, NaN or 1e9 was taken as it came, caching all or nothing from then on."""
    from harvestnet.stages.testing import StageKit, make

    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path)
    kit.start()
    try:
        for version, theta in enumerate((float("nan"), -5.0, 1e9, float("inf")), start=1):
            kit.feed("params", make.params(version=version, threshold=theta))
        kit.feed("params", make.params(version=5, threshold=0.6))
        kit.drain()
        assert [r["version"] for r in kit.published("ready")] == [5], "ready only for a real θ"
        assert kit.stage.threshold == 0.6 and kit.stage.version == 5
        assert kit.counters()["threshold_out_of_range"] == 4
        assert len([m for m in kit.logs() if "is no confidence threshold" in m]) == 1
    finally:
        kit.close()


def test_a_theta_version_no_tuner_of_this_run_fits_is_not_applied(tmp_path):
    """Issue 24, item 5: a forged θ v900 would have held every real θ out for the rest of the run."""
    from harvestnet.stages.testing import StageKit, make

    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path)
    kit.start()
    try:
        kit.feed("params", make.params(version=900, threshold=0.9))  # through round 898 of 6
        kit.feed("params", make.params(version=4, through_round=0, threshold=0.9))
        kit.feed("params", make.params(version=2, threshold=0.6))  # the tuner's, after round 0
        kit.drain()
        assert [r["version"] for r in kit.published("ready")] == [2]
        assert kit.stage.threshold == 0.6 and kit.counters()["params_out_of_run"] == 2
    finally:
        kit.close()


def test_a_restarted_sampler_closes_replayed_rounds_before_its_own(tmp_path):
    """Issue 24, item 2: a restarted sampler re-closed the two rounds of inference's replayed
    markers only after the grace period, so their markers went out after the current round's
    and pushed it out of the 2-deep marker history: a cache writer restarted then never heard its
    round end, and lockstep stalled until the deadline."""
    from harvestnet.stages.testing import StageKit, make

    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path, run_id="run-1")
    kit.start()
    try:
        kit.feed("params", make.params(version=1, threshold=0.6))
        for r in (0, 1):
            kit.feed("predictions", *(make.prediction(round=r, seq=s) for s in range(3)))
            kit.feed("rounds", make.marker(round=r, frames=3))
        kit.feed("predictions", *(make.prediction(round=2, seq=s) for s in range(2)))
        kit.drain()
        assert [m["round"] for m in kit.published("rounds")] == [0, 1]

        kit.restart()  # killed mid-round 2
        before = len(kit.published("rounds"))
        kit.feed(
            "params", make.params(version=1, threshold=0.6)
        )  # the replays of its inputs' state
        kit.feed("rounds", make.marker(round=0, frames=3), make.marker(round=1, frames=3))
        kit.feed("predictions", *(make.prediction(round=2, seq=s) for s in (2, 3)))
        kit.feed("rounds", make.marker(round=2, frames=4))
        kit.drain()
        after = kit.published("rounds")[before:]
        assert [m["round"] for m in after] == [0, 1, 2], "round 2's marker must go out last"
        assert after[-1]["frames"] == 4 and after[-1]["lost"] == 0
    finally:
        kit.close()


def test_a_restarted_sampler_sends_its_rounds_cached_decisions_again(tmp_path):
    """A decision noted but still unsent at a kill would otherwise reach no one, and with it the
    eviction it carried: the restart sends each of the round's cached decisions again, as noted and
    marked `resent`, before it decides on (the cache writer keeps the ones it had: test_cache_writer)."""
    import numpy as np

    from harvestnet.stages.testing import StageKit, make

    def prediction(seq):
        conf = np.array([0.1, 0.1, 0.1, seq / 10], np.float32)  # later frames score higher
        return make.prediction(seq=seq, conf=conf.tobytes())

    overrides = ["stages.sampler.params.policy=priority", "stages.sampler.params.cache_size=3"]
    text = (ROOT / "topology.yaml").read_text()
    kit = StageKit(text, "sampler", tmp_path, overrides=overrides, run_id="run-1")
    kit.start()
    try:
        kit.feed("params", make.params(version=1, threshold=0.6))
        kit.feed("predictions", *(prediction(s) for s in range(5)))
        kit.drain()
        cached = [d for d in kit.published("decisions") if d["cached"]]
        assert [d["evicts"] is not None for d in cached] == [False] * 3 + [True] * 2

        kit.restart()
        kit.feed("params", make.params(version=1, threshold=0.6))
        before = len(kit.published("decisions"))
        kit.feed("predictions", prediction(5))
        kit.drain()
        *resent, decided = kit.published("decisions")[before:]
        assert [d.pop("resent") for d in resent] == [True] * len(cached)
        assert resent == cached
        assert "resent" not in decided and decided["seq"] == 5 and decided["evicts"] is not None
        assert kit.counters()["resent"] == len(cached)

        kit.restart()  # killed again, after the round's last frame: it only ends
        before = len(kit.sent)
        kit.feed("rounds", make.marker(round=0, frames=6))
        sent = [
            (put.port, m.get("resent"), m.get("seq"))
            for put in kit.sent[before:]
            for m in put.messages
        ]
        assert [x for x in sent if x[0] in ("decisions", "rounds")] == [
            *(("decisions", True, d["seq"]) for d in [*cached, decided]),
            ("rounds", None, None),
        ], "each cached decision again, then the marker"
    finally:
        kit.close()


def test_an_item_of_a_later_round_does_not_cut_the_round_short(tmp_path):
    """Only a restart says that rounds before its own are over: a prediction that names a later
    round (a forged one) leaves the round open for the frames still to come."""
    from harvestnet.stages.testing import StageKit, make

    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path)
    kit.start()
    try:
        kit.feed("params", make.params(version=1, threshold=0.6))
        kit.feed("predictions", *(make.prediction(round=0, seq=s) for s in range(2)))
        kit.feed("rounds", make.marker(round=0, frames=4))
        kit.feed("predictions", make.prediction(round=5, seq=0))
        kit.drain()
        assert kit.published("rounds") == []
        kit.feed("predictions", *(make.prediction(round=0, seq=s) for s in (2, 3)))
        kit.drain()
        assert [(m["round"], m["frames"], m["lost"]) for m in kit.published("rounds")] == [
            (0, 4, 0)
        ]
    finally:
        kit.close()


@pytest.mark.parametrize(
    "options", [["diverse=true", "fill=true"], ["explore=0.25"], ["diverse=true", "explore=0.25"]]
)
def test_a_diverse_or_exploring_sampler_restarted_mid_round_decides_the_rest_alike(
    tmp_path, options
):
    """Issue 22: the diverse rule keeps its round's embeddings, explore its frames' lottery keys, so
    the restart note holds them; a restart (kill, no teardown) goes on with the same cache and
    decides every later frame as a sampler that never stopped. For diverse, an embedding of another
    size is counted, not cached."""
    import numpy as np

    from harvestnet.stages.testing import StageKit, make

    rng = np.random.default_rng(4)
    tracks = rng.normal(size=(6, 16)).astype(np.float32) * 5
    passing = np.array([0.02, 0.02, 0.01, 0.95], np.float32)
    below = np.array([0.3, 0.3, 0.1, 0.3], np.float32)
    frames = [
        make.prediction(
            seq=s,
            conf=(below if s % 3 == 0 else passing).tobytes(),
            embedding=(tracks[s // 10] + rng.normal(size=16) * 0.1).astype(np.float32).tobytes(),
        )
        for s in range(60)
    ]
    overrides = [f"stages.sampler.params.{o}" for o in options] + [
        "stages.sampler.params.cache_size=5"
    ]

    def decide(kit, batch):
        before = len(kit.published("decisions"))
        kit.feed("predictions", *batch)
        kit.drain()
        decided = [d for d in kit.published("decisions")[before:] if not d.get("resent")]
        return [(d["cached"], d["evicts"]) for d in decided]

    whole = StageKit(
        (ROOT / "topology.yaml").read_text(), "sampler", tmp_path / "a", overrides=overrides
    )
    killed = StageKit(
        (ROOT / "topology.yaml").read_text(),
        "sampler",
        tmp_path / "b",
        overrides=overrides,
        run_id="run-1",
    )
    try:
        for kit in (whole, killed):
            kit.start()
            kit.feed("params", make.params(version=1, threshold=0.6))
        expected = decide(whole, frames)
        assert sum(c for c, _ in expected) - sum(e is not None for _, e in expected) == 5
        assert sum(e is not None for _, e in expected) > 0  # later frames displaced earlier ones
        assert decide(killed, frames[:25]) == expected[:25]
        killed.restart()
        killed.feed("params", make.params(version=1, threshold=0.6))  # the tuner's replay
        assert decide(killed, frames[25:]) == expected[25:]
        if "diverse=true" not in options:
            return
        odd = make.prediction(seq=60, embedding=np.zeros(8, np.float32).tobytes())
        killed.feed("predictions", odd)
        killed.drain()
        assert not killed.published("decisions")[-1]["cached"]
        assert killed.counters()["embedding_size_mismatch"] == 1
    finally:
        whole.close()
        killed.close()
