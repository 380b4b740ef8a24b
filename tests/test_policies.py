import math
from collections import Counter

import numpy as np
import pytest

from harvestnet import policies
from harvestnet.policies import (
    PriorityCache,
    RoundBudget,
    cache_probability,
    median_sq_distance,
    median_sq_distances,
    normalised_entropy,
    passes,
    reservoir_slot,
    target_score,
)


def conf_with(target_conf: float, classes: int = 4, target: int = 3) -> np.ndarray:
    conf = np.full(classes, (1 - target_conf) / (classes - 1), dtype=np.float32)
    conf[target] = target_conf
    return conf


def policy(
    rule,
    score="confidence",
    size=3,
    threshold=0.5,
    seed=0,
    references=None,
    fill=False,
    diverse=False,
    explore=0.0,
):
    return policies.build(
        rule,
        score,
        [3],
        size,
        threshold,
        np.random.default_rng(seed),
        references=references,
        fill=fill,
        diverse=diverse,
        explore=explore,
    )


def test_threshold_is_strict_and_lower_is_better_for_distances():
    assert passes(0.51, 0.5, lower_is_better=False)
    assert not passes(0.5, 0.5, lower_is_better=False)
    assert passes(0.4, 0.5, lower_is_better=True)
    assert not passes(0.5, 0.5, lower_is_better=True)


def test_target_score_takes_the_most_confident_target():
    conf = np.array([0.1, 0.2, 0.3, 0.4], dtype=np.float32)
    assert target_score(conf, [3]) == np.float32(0.4)
    assert target_score(conf, [1, 2]) == np.float32(0.3)


def test_median_squared_distance_matches_its_definition_and_the_batch_form():
    rng = np.random.default_rng(1)
    refs, embs = rng.normal(size=(5, 8)), rng.normal(size=(20, 8))
    by_hand = [np.median([((e - r) ** 2).sum() for r in refs]) for e in embs]
    assert np.allclose([median_sq_distance(e, refs) for e in embs], by_hand)
    assert np.allclose(median_sq_distances(embs, refs), by_hand)
    assert median_sq_distance(refs[0], refs[:1]) == 0.0


def test_entropy_is_zero_when_sure_and_one_when_lost():
    assert normalised_entropy(np.array([1.0, 0, 0, 0])) == pytest.approx(0.0, abs=1e-9)
    assert normalised_entropy(np.full(4, 0.25)) == pytest.approx(1.0)
    assert 0 < normalised_entropy(conf_with(0.7)) < 1


def test_budget_caps_a_round():
    b = RoundBudget(2)
    assert [b.take() for _ in range(4)] == [True, True, False, False]
    assert b.full and b.used == 2
    assert not RoundBudget(0).take()


def test_priority_cache_keeps_the_best_and_evicts_the_weakest():
    q = PriorityCache(2)
    assert q.offer("a", 0.5) == (True, None)
    assert q.offer("b", 0.9) == (True, None)
    assert q.offer("c", 0.1) == (False, None)  # weaker than everything kept
    assert q.offer("d", 0.5) == (False, None)  # a tie keeps the earlier frame
    assert q.offer("e", 0.7) == (True, "a")
    assert len(q) == 2
    assert PriorityCache(0).offer("x", 1.0) == (False, None)


def test_reservoir_slot_fills_first_then_replaces_with_falling_odds():
    assert [reservoir_slot(i, 3, 0.99) for i in range(3)] == [0, 1, 2]
    assert reservoir_slot(3, 3, 0.0) == 0
    assert reservoir_slot(3, 3, 0.99) is None  # u*(4) = 3.96 -> slot 3, not in a cache of 3


def test_random_is_uniform_over_a_round_of_unknown_length():
    # Every position of a 30-frame round should end up cached size/30 of the time.
    kept = Counter()
    trials = 3000
    for seed in range(trials):
        p = policy("random", size=3, seed=seed)
        cache = set()
        for i in range(30):
            choice = p.decide(f"f{i}", conf_with(0.1))
            if choice.cached:
                cache.add(f"f{i}")
            cache.discard(choice.evicts)
        assert len(cache) == 3 == p.kept
        kept.update(cache)
    shares = np.array([kept[f"f{i}"] / trials for i in range(30)])
    assert np.abs(shares - 0.1).max() < 0.03  # binomial sd ~0.0055


def test_threshold_rule_caches_the_first_n_that_pass():
    p = policy("threshold", size=2, threshold=0.6)
    got = [p.decide(str(i), conf_with(c)).cached for i, c in enumerate([0.9, 0.2, 0.7, 0.95, 0.99])]
    assert got == [True, False, True, False, False]
    assert p.kept == 2


def test_fill_tops_the_cache_up_below_theta_and_gives_those_slots_to_frames_that_pass():
    p = policy("threshold", size=3, threshold=0.6, fill=True)
    first = [p.decide(str(i), conf_with(c)) for i, c in enumerate([0.3, 0.5, 0.1, 0.4])]
    # below θ, the best three so far: 0.3 and 0.5, 0.1 in the last slot until 0.4 takes it
    assert [c.cached for c in first] == [True, True, True, True] and first[3].evicts == "2"
    passing = [
        p.decide(str(i), conf_with(c)) for i, c in [(4, 0.7), (5, 0.9), (6, 0.95), (7, 0.99)]
    ]
    assert [(c.cached, c.evicts) for c in passing] == [
        (True, "0"),
        (True, "3"),
        (True, "1"),
        (False, None),
    ]
    assert (
        p.kept == 3
    )  # the first three that passed, as without fill: nothing that passed is given up


def test_fill_with_a_distance_keeps_the_nearest_below_rho():
    refs = np.zeros((3, 2), np.float32)
    p = policy("threshold", score="distance", size=1, threshold=0.5, references=refs, fill=True)
    assert p.decide("far", conf_with(0.5), np.array([3.0, 0], np.float32)).cached
    nearer = p.decide("nearer", conf_with(0.5), np.array([2.0, 0], np.float32))
    assert nearer.cached and nearer.evicts == "far"
    passing = p.decide("near", conf_with(0.5), np.array([0.1, 0], np.float32))
    assert passing.cached and passing.evicts == "nearer"
    assert not p.decide("nearer still", conf_with(0.5), np.array([0.05, 0], np.float32)).cached


def test_a_spread_set_gives_up_a_near_copy_for_new_evidence_and_never_draws_closer():
    from harvestnet.policies import SpreadSet

    spread = SpreadSet(3)
    for i, x in enumerate([0.0, 0.1, 5.0]):  # two near-copies and one far frame
        assert spread.offer(f"f{i}", np.array([x, 0], np.float32)) == (True, None)
    assert spread.offer("copy", np.array([0.05, 0], np.float32)) == (False, None)
    kept, evicted = spread.offer("new", np.array([0, 5.0], np.float32))
    assert kept and evicted in ("f0", "f1")  # one end of the closest pair
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 4)).astype(np.float32)
    spread, closest = SpreadSet(10), []
    for i, p in enumerate(points):
        spread.offer(str(i), p)
        if len(spread) == 10:
            kept_points = points[[int(f) for f in spread.ids]]
            d = ((kept_points[:, None] - kept_points[None]) ** 2).sum(-1)
            closest.append(d[~np.eye(10, dtype=bool)].min())
    assert np.all(np.diff(closest) >= -1e-5) and closest[-1] > closest[0]
    assert SpreadSet(0).offer("x", points[0]) == (False, None)


def test_diverse_spends_the_budget_on_distinct_frames_that_pass():
    """Three tracks of near-copies, all passing θ: the first rule caches the first track's frames
    only; diverse ends with frames of every track, and nothing below θ."""
    rng = np.random.default_rng(1)
    tracks = [rng.normal(size=8) * 10 for _ in range(3)]
    stream = [
        (f"t{k}-{i}", conf_with(0.9 if i % 2 else 0.2), (tracks[k] + rng.normal(size=8) * 0.1))
        for k in range(3)
        for i in range(20)
    ]
    for options, want in (({}, {"t0"}), ({"diverse": True}, {"t0", "t1", "t2"})):
        p = policy("threshold", size=6, threshold=0.6, **options)
        cache = set()
        for f, conf, emb in stream:
            c = p.decide(f, conf, emb.astype(np.float32))
            cache |= {f} if c.cached else set()
            cache.discard(c.evicts)
        assert len(cache) == p.kept == 6
        assert {f.split("-")[0] for f in cache} == want
        assert all(int(f.split("-")[1]) % 2 for f in cache)  # every one passed θ


def test_diverse_with_fill_holds_the_best_below_theta_in_free_slots():
    p = policy("threshold", size=3, threshold=0.6, fill=True, diverse=True)
    e = [np.array([float(i), 0], np.float32) for i in range(8)]
    first = [p.decide(str(i), conf_with(c), e[i]) for i, c in enumerate([0.3, 0.5, 0.1, 0.4])]
    assert [c.cached for c in first] == [True] * 4 and first[3].evicts == "2"
    passing = p.decide("4", conf_with(0.7), e[4])
    assert passing.cached and passing.evicts == "0"  # the weakest near miss gives way
    assert p.decide("5", conf_with(0.9), e[5]).evicts == "3"
    assert p.decide("6", conf_with(0.95), e[6]).evicts == "1"
    assert p.kept == 3 and len(p.below) == 0 and p.spread.ids == ["4", "5", "6"]
    assert not p.decide("7", conf_with(0.2), e[7]).cached  # below θ, no free slot left


def test_explore_keeps_its_share_for_frames_below_theta():
    """explore 0.5 of 4 slots: at most 2 frames that pass θ, first come; the other slots hold frames
    below θ, and a passing frame takes a slot from one of those while the passing ones have room."""
    p = policy("threshold", size=4, threshold=0.6, explore=0.5)
    assert p.reserved == 2
    below = [p.decide(f"b{i}", conf_with(c)) for i, c in enumerate([0.3, 0.5, 0.1, 0.4])]
    assert all(c.cached and c.key is not None for c in below) and p.kept == 4
    first = p.decide("p0", conf_with(0.9))
    assert first.cached and first.evicts in {"b0", "b1", "b2", "b3"}
    assert p.decide("p1", conf_with(0.8)).cached
    assert not p.decide("p2", conf_with(0.99)).cached  # the passing frames' share is spent
    assert p.kept == 4 and p.passed == 2
    held = [f for f in p.queue.ranked() if f.startswith("b")]
    assert len(held) == 2


def test_explore_samples_below_theta_in_proportion_to_the_confidence():
    """Frames below θ of confidence 0.05 and 0.2, as many of each: explore's sample holds 4× as
    many of the confident ones (best-ranked fill would hold those only, random half and half)."""
    confident = []
    for seed in range(40):
        p = policy("threshold", size=10, threshold=0.9, seed=seed, explore=0.5)
        for i in range(1000):
            p.decide(f"{i % 2}-{i}", conf_with(0.2 if i % 2 else 0.05))
        kept = p.queue.ranked()
        assert len(kept) == 10  # no frame passed: every slot holds the sample
        confident.append(sum(f.startswith("1") for f in kept) / 10)
    assert 0.72 < np.mean(confident) < 0.88  # 0.2 / (0.2 + 0.05) = 0.8


def test_explore_weighs_a_distance_by_the_share_of_recent_distances_it_beats():
    refs = np.zeros((1, 1), np.float32)
    p = policy("threshold", score="distance", size=2, threshold=0.01, references=refs, explore=0.5)
    for i, x in enumerate([3.0, 2.0, 1.0]):
        p.decide(str(i), conf_with(0.5), np.array([x], np.float32))
    assert p.history.values().tolist() == [9.0, 4.0, 1.0]
    far = p.decide("far", conf_with(0.5), np.array([5.0], np.float32))
    assert far.key == -math.inf and not far.cached  # beats none of them: weight 0


def test_explore_with_diverse_keeps_the_spread_to_its_share():
    p = policy("threshold", size=4, threshold=0.6, diverse=True, explore=0.25)
    assert p.spread.size == 3
    for i in range(20):
        p.decide(f"p{i}", conf_with(0.9), np.array([float(i), 0], np.float32))
    assert len(p.spread) == 3 and p.kept == 3  # the reserved slot is not given to passing frames
    assert p.decide("b", conf_with(0.3), np.zeros(2, np.float32)).cached and p.kept == 4


def test_explore_is_refused_with_fill_and_on_rules_without_it():
    with pytest.raises(ValueError, match="fill: explore fills the slots"):
        policies.policy_class("threshold", fill=True, explore=0.25)
    with pytest.raises(ValueError, match="explore: the random policy has no explore variant"):
        policies.policy_class("random", explore=0.25)
    assert policies.policy_class("threshold", explore=0.25) is policies.ThresholdExplore


def test_fill_applies_to_the_threshold_rule_only():
    p = policy("oracle", size=2, fill=True)
    assert [
        p.decide(str(i), conf_with(0.9), truth=t).cached for i, t in enumerate([0, 3, 3, 3])
    ] == [False, True, True, False]


def test_distance_threshold_uses_the_references():
    refs = np.array([[1.0, 0.0], [1.1, 0.0], [0.9, 0.1]], dtype=np.float32)
    p = policy("threshold", score="distance", size=5, threshold=0.5, references=refs)
    near, far = np.array([1.0, 0.05], np.float32), np.array([-1.0, 0.0], np.float32)
    assert p.decide("near", conf_with(0.0), near).cached
    assert not p.decide("far", conf_with(1.0), far).cached
    with pytest.raises(ValueError, match="reference embeddings"):
        policy("threshold", score="distance")


def test_priority_rule_reports_what_it_evicts():
    p = policy("priority", size=2)
    choices = [p.decide(str(i), conf_with(c)) for i, c in enumerate([0.3, 0.6, 0.2, 0.9])]
    assert [c.cached for c in choices] == [True, True, False, True]
    assert choices[3].evicts == "0"
    assert p.kept == 2


def test_priority_by_distance_prefers_the_nearest():
    refs = np.zeros((3, 2), np.float32)
    p = policy("priority", score="distance", size=1, references=refs)
    assert p.decide("far", conf_with(0.5), np.array([3.0, 0], np.float32)).cached
    nearer = p.decide("near", conf_with(0.5), np.array([1.0, 0], np.float32))
    assert nearer.cached and nearer.evicts == "far"


def test_non_adaptive_caches_with_probability_equal_to_confidence():
    p = policy("non_adaptive", size=10_000, seed=3)
    cached = sum(p.decide(str(i), conf_with(0.3)).cached for i in range(5000))
    assert 0.27 < cached / 5000 < 0.33


def test_non_adaptive_distance_uses_the_quantile_of_recent_distances():
    history = np.array([1.0, 2.0, 3.0, 4.0])
    assert cache_probability(0.5, True, history) == 1.0
    assert cache_probability(2.5, True, history) == 0.5
    assert cache_probability(9.0, True, history) == 0.0
    assert cache_probability(2.0, True, np.array([])) == 0.5
    assert cache_probability(1.7, False, history) == 1.0  # a confidence is clipped into [0, 1]


def test_oracle_caches_true_targets_only():
    p = policy("oracle", size=2)
    got = [
        p.decide(str(i), conf_with(0.0), truth=t).cached for i, t in enumerate([3, 0, None, 3, 3])
    ]
    assert got == [True, False, False, True, False]


def test_entropy_threshold_takes_uncertain_frames():
    p = policy("threshold", score="entropy", size=5, threshold=0.9)
    assert p.decide("lost", np.full(4, 0.25, np.float32)).cached
    assert not p.decide("sure", np.array([0.97, 0.01, 0.01, 0.01], np.float32)).cached


def test_several_targets():
    p = policies.build("threshold", "confidence", [1, 3], 5, 0.5, np.random.default_rng(0))
    assert p.decide("a", np.array([0.1, 0.8, 0.05, 0.05], np.float32)).cached
    assert (
        policies.build("oracle", "confidence", [1, 3], 5, 0.5, np.random.default_rng(0))
        .decide("b", conf_with(0.0), truth=1)
        .cached
    )


def test_unknown_rule_is_refused():
    with pytest.raises(ValueError, match="unknown policy"):
        policy("greedy")


def test_recent_scores_keeps_the_last_n():
    from harvestnet.policies import RecentScores

    r = RecentScores(3)
    assert len(r.values()) == 0
    for x in [1.0, 2.0, 3.0, 4.0]:
        r.add(x)
    assert sorted(r.values()) == [2.0, 3.0, 4.0]


# every class a sampler can select: each registered policy, and each of its variants, as
# (rule, options)
VARIANTS = [(name, {}) for name in policies.POLICIES] + [
    (name, policies.switched_on(options))
    for name, cls in policies.POLICIES.items()
    for options in cls.variants
]


def test_the_registry_holds_every_policy_a_topology_names():
    assert list(policies.POLICIES) == ["threshold", "priority", "non_adaptive", "random", "oracle"]
    assert ("threshold", {"fill": True, "diverse": True}) in VARIANTS
    for name, options in VARIANTS:
        cls = policies.policy_class(name, **options)
        assert cls.name == name and cls.description
    assert policies.policy_class("threshold", fill=True) is policies.ThresholdFill
    assert policies.policy_class("threshold", diverse=True, fill=True).fill
    assert policies.policy_class("random", fill=True) is policies.Random  # fill: no effect
    with pytest.raises(ValueError, match="the random policy has no diverse variant"):
        policies.policy_class("random", diverse=True)
    assert policies.policy_class("priority", fill=True) is policies.Priority  # fill: no effect


def test_an_unknown_policy_is_refused_with_the_list_of_policies():
    listed = "threshold, priority, non_adaptive, random, oracle"
    with pytest.raises(ValueError, match=f"unknown policy 'greedy'; the policies: {listed}"):
        policies.policy_class("greedy")
    with pytest.raises(ValueError, match="unknown score 'loud'; the scores: confidence, distance"):
        policy("threshold", score="loud")


def test_the_sampler_params_accept_the_registered_policies_only():
    from pydantic import ValidationError

    from stages.sampler import Params

    for name in policies.POLICIES:
        assert Params(policy=name).policy == name
    with pytest.raises(ValidationError) as refused:
        Params(policy="greedy")
    assert all(repr(name) in str(refused.value) for name in policies.POLICIES)


@pytest.mark.parametrize("score", list(policies.SCORES))
@pytest.mark.parametrize("rule, options", VARIANTS)
def test_the_tuners_answer_matters_to_a_threshold_it_fits_and_to_every_distance(
    rule, options, score
):
    cls = policies.policy_class(rule, **options)
    expected = score == "distance" or (rule == "threshold" and score == "confidence")
    assert cls.uses_cloud_params(score) == expected


@pytest.mark.parametrize("stopped_at", [5, 40, 299])
@pytest.mark.parametrize("score", list(policies.SCORES))
@pytest.mark.parametrize("rule, options", VARIANTS)
def test_every_policy_resumes_the_state_it_had(rule, options, score, stopped_at):
    """Whatever a policy holds for the rest of its round (budget, queue, reservoir, random draws,
    embeddings), resume rebuilds it from what the sampler noted: frames decided and cached
    decisions in order."""
    rng = np.random.default_rng(11)
    refs = rng.normal(size=(3, 4)).astype(np.float32)
    frames = [
        (f"f{i}", rng.dirichlet(np.ones(4)).astype(np.float32), rng.normal(size=4), int(t))
        for i, t in enumerate(rng.integers(0, 5, 300))
    ]
    threshold = 4.0 if score == "distance" else 0.5
    args = dict(size=10, threshold=threshold, seed=2, references=refs, **options)
    before = policy(rule, score, **args)
    noted = []
    for f, conf, emb, t in frames[:stopped_at]:
        emb = emb.astype(np.float32)
        if (c := before.decide(f, conf, emb, truth=t)).cached:
            noted.append(before.noted(f, c, emb))
    resumed = policy(rule, score, **args)
    resumed.resume(stopped_at, noted)
    assert resumed.state() == before.state()
    assert resumed.kept == before.kept <= 10
    assert type(resumed) is policies.policy_class(rule, **options)


@pytest.mark.parametrize("rule, options", VARIANTS)
def test_a_resumed_round_decides_as_if_it_had_never_stopped(rule, options):
    """A restarted sampler hands Policy.resume what it noted (frames decided, cached decisions in
    order); a policy that goes on from there decides the rest of the round as one that never stopped,
    so the round never caches past N_cache. A fresh policy in its place would."""
    rng = np.random.default_rng(3)
    frames = [
        (f"f{i}", conf_with(float(c)), rng.normal(size=8).astype(np.float32), int(t))
        for i, (c, t) in enumerate(zip(rng.uniform(0.3, 0.9, 300), rng.integers(0, 5, 300)))
    ]
    whole = policy(rule, size=20, seed=5, **options)
    expected = [whole.decide(f, conf, emb, truth=t) for f, conf, emb, t in frames]
    stopped_at = 40  # within the budget for some rules, past it for others
    before = policy(rule, size=20, seed=5, **options)
    noted = [
        before.noted(f, c, emb)
        for f, conf, emb, t in frames[:stopped_at]
        if (c := before.decide(f, conf, emb, truth=t)).cached
    ]
    resumed = policy(rule, size=20, seed=5, **options)
    resumed.resume(stopped_at, noted)
    assert [
        resumed.decide(f, conf, emb, truth=t) for f, conf, emb, t in frames[stopped_at:]
    ] == expected[stopped_at:]
    assert resumed.kept == whole.kept <= 20

    fresh = policy(rule, size=20, seed=5, **options)
    after = [fresh.decide(f, conf, emb, truth=t) for f, conf, emb, t in frames[stopped_at:]]
    live = (
        len(noted)
        - sum(n[2] is not None for n in noted)
        + sum(c.cached for c in after)
        - sum(c.evicts is not None for c in after)
    )
    assert live > 20  # what a restart used to cache: the test above would see it
