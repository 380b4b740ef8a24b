"""Sampling policies (paper eq. 2, Algorithm 1 line 8, and the baselines of section 4.3).

A policy is a *score* of the frame and a *rule* that turns scores into "cache it?" within the
round's N_cache. The scores are pure functions in the `SCORES` table; each rule is a small class
registered in `POLICIES` under the name a topology gives as `stages.<sampler>.params.policy`. A
policy object holds one round's state (budget, queue, reservoir, random generator); the sampler
stage makes a new one at every round boundary with `build`.

A new policy is one class here: subclass `FirstPassing` (the first N frames it wants),
`BestRanked` (the round's N best by its own ranking) or `Policy` itself, give it a `name`, a
one-line `description` and what it needs (`uses_threshold`, `uses_truth`, `draws`), implement
what its base leaves open (`decide`, `restore`: what `resume` replays, `kept`, `state`), and
decorate it with `@register`; tests/test_policies.py then runs it through the resume tests.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

# ---- scores ----


def target_score(conf: np.ndarray, targets: list[int] | tuple[int, ...]) -> float:
    """conf[target]; with several target classes, the most confident of them."""
    return float(conf[targets[0]]) if len(targets) == 1 else float(conf[list(targets)].max())


def median_sq_distance(embedding: np.ndarray, references: np.ndarray) -> float:
    """Median over the K target images of ||emb - ref_k||² (references: (K, D))."""
    diff = references - embedding
    # np.median costs ~15 µs of overhead on a handful
    sq = np.sort(np.einsum("kd,kd->k", diff, diff))
    k = len(sq)
    return float(sq[k // 2]) if k % 2 else float(sq[k // 2 - 1] + sq[k // 2]) / 2


def median_sq_distances(embeddings: np.ndarray, references: np.ndarray) -> np.ndarray:
    """median_sq_distance for a batch (N, D) at once: what the tuner fits ρ on."""
    sq = (
        (embeddings**2).sum(1, keepdims=True)
        - 2 * embeddings @ references.T
        + (references**2).sum(1)
    )
    return np.median(np.maximum(sq, 0.0), axis=1)


def normalised_entropy(conf: np.ndarray) -> float:
    """-Σ p log p / log C, in [0, 1]: 1 when the model cannot tell the classes apart."""
    p = np.maximum(conf, 1e-12)
    return float(-(p @ np.log(p)) / np.log(len(conf)))


def is_target(truth: int | None, targets: list[int] | tuple[int, ...]) -> bool:
    return truth is not None and truth in targets


# ---- rules ----


def passes(score: float, threshold: float, lower_is_better: bool) -> bool:
    """HarvestNet: cache iff conf[target] > θ_conf (eq. 2), or the distance is below ρ."""
    return score < threshold if lower_is_better else score > threshold


def cache_probability(score: float, lower_is_better: bool, history: np.ndarray) -> float:
    """Non-adaptive: the confidence itself is the probability. A distance has no scale of its own,
    so its probability is the share of recently seen distances it beats (its quantile)."""
    if not lower_is_better:
        return min(max(score, 0.0), 1.0)
    return 0.5 if len(history) == 0 else float((history > score).mean())


class RecentScores:
    """The last `size` scores in a numpy ring (a deque converted per frame would cost ~20 µs)."""

    def __init__(self, size: int = 512) -> None:
        self._ring = np.empty(size)
        self._n = 0

    def add(self, score: float) -> None:
        self._ring[self._n % len(self._ring)] = score
        self._n += 1

    def values(self) -> np.ndarray:
        return self._ring[: min(self._n, len(self._ring))]


def reservoir_slot(seen: int, size: int, u: float) -> int | None:
    """Algorithm R: after `seen` earlier frames, the slot the next frame takes (None: not kept).
    Every frame of a round ends up cached with the same probability size/length."""
    if seen < size:
        return seen
    slot = int(u * (seen + 1))
    return slot if slot < size else None


@dataclass
class RoundBudget:
    """At most N_cache frames per round (the paper's cache size); reset at each round boundary."""

    size: int
    used: int = 0

    def take(self) -> bool:
        if self.used >= self.size:
            return False
        self.used += 1
        return True

    @property
    def full(self) -> bool:
        return self.used >= self.size


class PriorityCache:
    """The round's `size` best frames by priority: a min-heap whose root is the weakest kept."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._heap: list[tuple[float, int, str]] = []
        self._n = 0  # tie-break: among equal priorities the earlier frame stays

    def offer(self, frame_id: str, priority: float | tuple[int, float]) -> tuple[bool, str | None]:
        """(kept, frame_id of the frame it evicted)."""
        self._n += 1
        entry = (priority, -self._n, frame_id)
        if len(self._heap) < self.size:
            heapq.heappush(self._heap, entry)
            return True, None
        if self.size == 0 or entry <= self._heap[0]:
            return False, None
        return True, heapq.heapreplace(self._heap, entry)[2]

    def __len__(self) -> int:
        return len(self._heap)

    def ranked(self) -> list[str]:
        """The frames kept, weakest first."""
        return [frame_id for *_, frame_id in sorted(self._heap)]


@dataclass(frozen=True)
class Choice:
    cached: bool
    score: float
    evicts: str | None = None


# One cached decision as a restarted sampler noted it: (frame id, score, the frame it evicted).
Noted = tuple[str, float, str | None]


# ---- the score table ----


@dataclass(frozen=True)
class ScoreKind:
    """How a frame is scored, and what that score needs."""

    # (conf, embedding, targets, references) -> score
    measure: Callable[[np.ndarray, np.ndarray | None, list[int], np.ndarray | None], float]
    description: str
    lower_is_better: bool = False
    # the target images' embeddings (from the tuner), and each frame's own
    needs_references: bool = False
    fitted_by_tuner: bool = True  # the tuner fits its θ; otherwise θ is the topology's
    # the values a score (and so a θ worth applying) can take; a θ outside is refused
    low: float = 0.0
    high: float = 1.0

    def holds(self, threshold: float) -> bool:
        return math.isfinite(threshold) and self.low <= threshold <= self.high


SCORES: dict[str, ScoreKind] = {
    "confidence": ScoreKind(
        lambda conf, embedding, targets, references: target_score(conf, targets),
        "conf[target] (several targets: the highest)",
    ),
    "distance": ScoreKind(
        lambda conf, embedding, targets, references: median_sq_distance(embedding, references),
        "median squared L2 from the embedding to the target images' (the references)",
        lower_is_better=True,
        needs_references=True,
        high=math.inf,
    ),
    "entropy": ScoreKind(
        lambda conf, embedding, targets, references: normalised_entropy(conf),
        "normalised softmax entropy (weak points nobody named)",
        fitted_by_tuner=False,
    ),
}


# ---- the policies ----


class Policy:
    """One sampler's rule and score for one round; make a new one at every round boundary.

    A subclass declares its name and needs (the class attributes below) and implements decide,
    restore (what resume replays for each cached decision), kept, and state (what a restart must
    give back; tests compare it across a resume)."""

    name: ClassVar[str]  # the topology's `policy`
    description: ClassVar[str]  # one line, for the generated docs
    uses_threshold: ClassVar[bool] = False  # θ (ρ) enters its decisions
    uses_truth: ClassVar[bool] = False  # decides on the ground truth (and not on the score)
    draws: ClassVar[bool] = False  # draws once a frame from the round's random generator
    evicts: ClassVar[bool] = False  # may give up a cached frame later in the round
    fill_variant: ClassVar[type[Policy] | None] = None  # what `fill: true` selects; None: no effect

    def __init__(
        self,
        score: str,
        targets: list[int],
        cache_size: int,
        threshold: float,
        rng: np.random.Generator,
        references: np.ndarray | None = None,
        history: RecentScores | None = None,
    ) -> None:
        if score not in SCORES:
            raise ValueError(f"unknown score {score!r}; the scores: {', '.join(SCORES)}")
        kind = SCORES[score]
        if kind.needs_references and references is None:
            raise ValueError("the distance score needs reference embeddings of the target images")
        self.score_kind, self.targets, self.cache_size = score, list(targets), cache_size
        self.threshold, self.rng, self.references = threshold, rng, references
        self.lower_is_better = kind.lower_is_better
        self._measure = kind.measure
        self.seen = 0
        # distances remembered for the non-adaptive quantile; the stage keeps one across rounds
        self.history = history if history is not None else RecentScores()

    @classmethod
    def uses_cloud_params(cls, score: str) -> bool:
        """Whether the tuner's answer matters to its decisions: a θ the tuner fits, or the references
        a distance needs (entropy's θ is the topology's)."""
        kind = SCORES[score]
        return kind.needs_references or (cls.uses_threshold and kind.fitted_by_tuner)

    def score(self, conf: np.ndarray, embedding: np.ndarray | None, truth: int | None) -> float:
        return self._measure(conf, embedding, self.targets, self.references)

    def decide(
        self,
        frame_id: str,
        conf: np.ndarray,
        embedding: np.ndarray | None = None,
        truth: int | None = None,
    ) -> Choice:
        raise NotImplementedError

    def resume(self, seen: int, cached: list[Noted]) -> None:
        """Go on with a round whose first `seen` frames another process decided (a restarted sampler);
        `cached` are its cached decisions in order: (frame id, score, the frame it evicted or None)."""
        self.seen = seen
        if self.draws:
            self.rng.random(seen)  # one draw a frame: draw on from where the other process stopped
        for frame_id, score, evicts in cached:
            self.restore(frame_id, score, evicts)

    def restore(self, frame_id: str, score: float, evicts: str | None) -> None:
        """Take back one of the round's cached decisions, in order (see resume)."""
        raise NotImplementedError

    @property
    def kept(self) -> int:
        """Frames in the round's cache now (after evictions)."""
        raise NotImplementedError

    def state(self) -> dict:
        """The round's state that decides the rest of it: what resume must give back."""
        return {"seen": self.seen}


POLICIES: dict[str, type[Policy]] = {}


def register(cls: type[Policy]) -> type[Policy]:
    """Make a policy class available to topologies under its `name`."""
    POLICIES[cls.name] = cls
    return cls


class FirstPassing(Policy):
    """Caches the first N_cache frames it wants, and never gives one up."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.budget = RoundBudget(self.cache_size)

    def wants(self, s: float) -> bool:
        raise NotImplementedError

    def decide(self, frame_id, conf, embedding=None, truth=None) -> Choice:
        s = self.score(conf, embedding, truth)
        self.seen += 1
        return Choice(self.wants(s) and self.budget.take(), s)

    def restore(self, frame_id, score, evicts) -> None:
        self.budget.used += 1

    @property
    def kept(self) -> int:
        return self.budget.used

    def state(self) -> dict:
        return {**super().state(), "used": self.budget.used}


class BestRanked(Policy):
    """Keeps the round's N_cache best frames by `rank`, evicting the weakest kept for a better one."""

    evicts = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.queue = PriorityCache(self.cache_size)

    def rank(self, s: float) -> tuple[int, float]:
        raise NotImplementedError

    def decide(self, frame_id, conf, embedding=None, truth=None) -> Choice:
        s = self.score(conf, embedding, truth)
        self.seen += 1
        kept, evicted = self.queue.offer(frame_id, self.rank(s))
        return Choice(kept, s, evicted)

    def restore(self, frame_id, score, evicts) -> None:
        # offered again in order, the queue and its evictions come out the same
        self.queue.offer(frame_id, self.rank(score))

    @property
    def kept(self) -> int:
        return len(self.queue)

    def state(self) -> dict:
        return {**super().state(), "queue": self.queue.ranked()}


class ThresholdFill(BestRanked):
    """`threshold` with `fill`: the first N that pass θ are cached and never given up, as without
    fill, but the slots no frame has passed for yet hold the round's best-scored frames below θ,
    each given up to a later frame that passes: a θ set too strict still uses the whole cache, on
    the near misses it was strict about."""

    name = "threshold"
    description = (
        "with `fill: true`: the slots no frame has passed θ for yet hold the round's best frames "
        "below θ, each given up to a later frame that passes"
    )
    uses_threshold = True

    def rank(self, s: float) -> tuple[int, float]:
        """Any frame that passes θ outranks every frame that does not (and, all equal, the earlier
        stays: first N that pass); below θ the better score ranks higher."""
        if passes(s, self.threshold, self.lower_is_better):
            return 1, 0.0
        return 0, -s if self.lower_is_better else s


@register
class Threshold(FirstPassing):
    name = "threshold"
    description = "HarvestNet: score > θ (distance: < ρ), the first N_cache that pass"
    uses_threshold = True
    fill_variant = ThresholdFill

    def wants(self, s: float) -> bool:
        return passes(s, self.threshold, self.lower_is_better)


@register
class Priority(BestRanked):
    name = "priority"
    description = "HarvestNet priority queue: the round's N_cache best scores; evicts the weakest"

    def rank(self, s: float) -> tuple[int, float]:
        return 0, -s if self.lower_is_better else s


@register
class NonAdaptive(FirstPassing):
    name = "non_adaptive"
    description = (
        "cache with probability = confidence (distance: the share of the last 512 distances "
        "it beats)"
    )
    draws = True

    def wants(self, s: float) -> bool:
        wanted = self.rng.random() < cache_probability(
            s, self.lower_is_better, self.history.values()
        )
        if self.lower_is_better:
            self.history.add(s)
        return wanted

    def state(self) -> dict:
        return {**super().state(), "rng": self.rng.bit_generator.state}


@register
class Random(Policy):
    name = "random"
    description = "reservoir sampling: uniform over a round of unknown length"
    draws = True
    evicts = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.reservoir: list[str] = []

    def decide(self, frame_id, conf, embedding=None, truth=None) -> Choice:
        s = self.score(conf, embedding, truth)
        self.seen += 1
        slot = reservoir_slot(self.seen - 1, self.cache_size, self.rng.random())
        if slot is None:
            return Choice(False, s)
        if slot == len(self.reservoir):
            self.reservoir.append(frame_id)
            return Choice(True, s)
        evicted, self.reservoir[slot] = self.reservoir[slot], frame_id
        return Choice(True, s, evicted)

    def restore(self, frame_id, score, evicts) -> None:
        if evicts is None:
            self.reservoir.append(frame_id)
        else:
            self.reservoir[self.reservoir.index(evicts)] = frame_id

    @property
    def kept(self) -> int:
        return len(self.reservoir)

    def state(self) -> dict:
        return {
            **super().state(),
            "reservoir": list(self.reservoir),
            "rng": self.rng.bit_generator.state,
        }


@register
class Oracle(FirstPassing):
    name = "oracle"
    description = "the true label is a target (upper bound; needs ground truth)"
    uses_truth = True

    def score(self, conf, embedding, truth) -> float:
        return float(is_target(truth, self.targets))

    def wants(self, s: float) -> bool:
        return s > 0


# the names a sampler's params accept (pydantic lists them when refusing one); made once every
# policy above is registered
PolicyName = Literal[tuple(POLICIES)]
ScoreName = Literal[tuple(SCORES)]


def choices(table: dict) -> str:
    """A registry's names with their descriptions, for the sampler's params docs."""
    return "; ".join(f"`{name}`: {entry.description}" for name, entry in table.items())


def policy_class(name: str, fill: bool = False) -> type[Policy]:
    """The class a sampler's `policy` (and `fill`) selects."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; the policies: {', '.join(POLICIES)}")
    cls = POLICIES[name]
    return cls.fill_variant if fill and cls.fill_variant is not None else cls


def build(name: str, *args, fill: bool = False, **kwargs) -> Policy:
    """A fresh round of the named policy; the other arguments are Policy's."""
    return policy_class(name, fill)(*args, **kwargs)
