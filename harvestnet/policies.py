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
decorate it with `@register`; tests/test_policies.py then runs it through the resume tests. A
policy's options (`fill`, `diverse`, `explore`) select one of its `variants`, a class of its own.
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


def lottery_key(u: float, weight: float) -> float:
    """A weighted reservoir's key (Efraimidis and Spirakis' A-Res, as log u / w): the N highest keys
    of a stream are a sample of it drawn with probability in proportion to each frame's weight,
    decided online. A frame of weight 0 ranks below every other."""
    return math.log(u) / weight if u > 0 and weight > 0 else -math.inf


def reserved_slots(cache_size: int, explore: float) -> int:
    """explore's share of N_cache: the slots frames that pass θ may not take."""
    return min(cache_size, round(explore * cache_size))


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

    def pop_weakest(self) -> str:
        return heapq.heappop(self._heap)[2]

    def __len__(self) -> int:
        return len(self._heap)

    def ranked(self) -> list[str]:
        """The frames kept, weakest first."""
        return [frame_id for *_, frame_id in sorted(self._heap)]


class SpreadSet:
    """Up to `size` embeddings kept far apart (max-min diversity, decided online): once full, a
    newcomer takes the place of one end of the closest pair of members if it lies farther from
    every other member than that pair lies apart. So the closest pair never comes closer, and 30
    near-copies of one sign give way to frames of other signs as those come. Squared L2 distances:
    the rule compares distances with distances, so the embedding's scale does not matter."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.ids: list[str] = []  # by slot
        self._emb: np.ndarray | None = None  # (size, D), allocated at the first member
        # (size, size) pairwise squared distances, inf off the set
        self._d: np.ndarray | None = None
        self._closest: tuple[int, int, float] | None = None  # the pair, once full; None: to find

    @property
    def dim(self) -> int | None:
        return None if self._emb is None else self._emb.shape[1]

    def offer(self, frame_id: str, embedding: np.ndarray) -> tuple[bool, str | None]:
        """(kept, frame_id of the member it replaced)."""
        if self.size == 0:
            return False, None
        if self._emb is None:
            self._emb = np.zeros((self.size, len(embedding)), dtype=np.float32)
            self._d = np.full((self.size, self.size), np.inf, dtype=np.float32)
        n = len(self.ids)
        diff = self._emb[:n] - embedding
        to_new = np.einsum("kd,kd->k", diff, diff)
        if n < self.size:
            self.ids.append(frame_id)
            self._put(n, embedding, to_new)
            return True, None
        if self._closest is None:
            flat = int(self._d.argmin())
            self._closest = (*divmod(flat, self.size), float(self._d.flat[flat]))
        i, j, apart = self._closest
        # the newcomer's distance to the rest once one of the pair is gone: its nearest member's,
        # unless that member is the one given up
        nearest = int(to_new.argmin())
        if nearest in (i, j):
            victim = nearest  # give that one up: the newcomer all but replaces it
            reach = float(np.partition(to_new, 1)[1]) if self.size > 1 else math.inf
        else:
            victim, reach = i, float(to_new[nearest])
        if reach <= apart:
            return False, None
        evicted, self.ids[victim] = self.ids[victim], frame_id
        self._put(victim, embedding, to_new)
        return True, evicted

    def _put(self, slot: int, embedding: np.ndarray, to_new: np.ndarray) -> None:
        self._emb[slot] = embedding
        row = np.full(self.size, np.inf, dtype=np.float32)
        row[: len(to_new)] = to_new
        row[slot] = np.inf
        self._d[slot, :], self._d[:, slot] = row, row
        self._closest = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Choice:
    cached: bool
    score: float
    evicts: str | None = None
    key: float | None = None  # explore: the lottery key it was ranked by below θ (noted)


# One cached decision as a restarted sampler noted it: (frame id, score, the frame it evicted), then
# what else its policy ranks it by: for diverse the frame's embedding (float32 bytes), for explore
# its lottery key.
Noted = tuple[str, float, str | None, *tuple[bytes | float, ...]]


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
    uses_embedding: ClassVar[bool] = False  # decides on the frame's embedding, whatever its score
    explores: ClassVar[bool] = False  # keeps `explore`'s share of N_cache for frames below θ
    # what the options select, by the sorted names of those set: {("fill",): ThresholdFill, ...};
    # `fill` on a policy without a fill variant has no effect
    variants: ClassVar[dict[tuple[str, ...], type[Policy]]] = {}

    def __init__(
        self,
        score: str,
        targets: list[int],
        cache_size: int,
        threshold: float,
        rng: np.random.Generator,
        references: np.ndarray | None = None,
        history: RecentScores | None = None,
        explore: float = 0.0,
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
        self.reserved = reserved_slots(cache_size, explore) if self.explores else 0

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
        for frame_id, score, evicts, *more in cached:
            self.restore(frame_id, score, evicts, *more)

    def embedding_size(self, embedding: np.ndarray) -> int:
        """The size this round's embeddings must have: the references' for a distance score,
        otherwise whatever the first has (see ThresholdDiverse)."""
        if SCORES[self.score_kind].needs_references:
            return self.references.shape[1]
        return len(embedding)

    def noted(self, frame_id: str, choice: Choice, embedding: np.ndarray | None) -> Noted:
        """What the sampler notes of a cached decision: what restore takes back."""
        return frame_id, choice.score, choice.evicts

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


class Explores(Policy):
    """explore's sample below θ, for a threshold variant: each frame draws a lottery ticket weighted
    by non-adaptive's caching probability (the confidence; a distance's quantile), and the slots no
    frame that passed θ holds (at least the reserved share) keep the round's highest keys. So the
    targets the model is unsure of, which a threshold on its own confidence never passes, get
    labels too, in proportion to how likely the model thinks them."""

    explores = True
    draws = True

    def below_rank(self, s: float) -> float:
        """One draw every frame, as resume replays them; the key matters only below θ."""
        u = self.rng.random()
        weight = cache_probability(s, self.lower_is_better, self.history.values())
        if self.lower_is_better:
            self.history.add(s)
        return lottery_key(u, weight)

    def noted(self, frame_id, choice, embedding) -> Noted:
        return (*super().noted(frame_id, choice, embedding), choice.key)


class ThresholdExplore(Explores, ThresholdFill):
    """`threshold` with `explore`: the first frames that pass θ, up to N_cache less the reserved
    share, are cached and never given up; every other slot holds explore's sample below θ, each of
    those given up to a later frame that passes while the passing ones have room."""

    description = (
        "with `explore: share` (0 < share < 1): the frames that pass θ may take at most "
        "(1 − share)·N_cache slots, first come; the other slots hold a sample of the round's frames "
        "below θ drawn in proportion to non-adaptive's caching probability (the confidence), so "
        "targets the model is unsure of are labelled too"
    )

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.passed = 0  # frames that passed θ, cached

    def decide(self, frame_id, conf, embedding=None, truth=None) -> Choice:
        s = self.score(conf, embedding, truth)
        self.seen += 1
        return self._choose(frame_id, s, self.below_rank(s))

    def _choose(self, frame_id: str, s: float, key: float) -> Choice:
        if passes(s, self.threshold, self.lower_is_better):
            if self.passed >= self.cache_size - self.reserved:
                return Choice(False, s, key=key)
            self.passed += 1
            rank = (1, 0.0)  # outranks every frame below θ: the weakest of those gives way
        else:
            rank = (0, key)
        kept, evicted = self.queue.offer(frame_id, rank)
        return Choice(kept, s, evicted, key)

    def restore(self, frame_id, score, evicts, key: float) -> None:
        self._choose(frame_id, score, key)

    def state(self) -> dict:
        return {**super().state(), "passed": self.passed}


class ThresholdDiverse(Policy):
    """`threshold` with `diverse`: the frames that pass θ make up the round's cache as a SpreadSet of
    their embeddings, so once N_cache have passed a later one that passes replaces a near-copy
    when it is new evidence. With fill the free slots hold the best frames below θ, as with fill
    alone, each given up to a frame that passes."""

    name = "threshold"
    description = (
        "with `diverse: true` (the threshold policy's): the frames that pass θ are kept spread "
        "out on the model's embedding; once N_cache have passed, a later one replaces one of the "
        "two closest cached frames if it lies farther from the rest than they lie apart (with "
        "`fill`, free slots hold the best frames below θ as well)"
    )
    uses_threshold = True
    uses_embedding = True
    evicts = True
    fill = False

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.spread = SpreadSet(self.cache_size - self.reserved)
        # fill (explore): the best frames below θ (explore's sample), in the slots the spread leaves
        self.below = PriorityCache(self.cache_size)

    def below_rank(self, s: float) -> float:
        return -s if self.lower_is_better else s

    def decide(self, frame_id, conf, embedding=None, truth=None) -> Choice:
        s = self.score(conf, embedding, truth)
        self.seen += 1
        return self._choose(frame_id, s, embedding, self.below_rank(s))

    def _choose(self, frame_id: str, s: float, embedding: np.ndarray, rank: float) -> Choice:
        """rank: what the frame ranks by below θ (below_rank)."""
        key = rank if self.explores else None  # a lottery key is noted: a restart cannot redraw it
        if passes(s, self.threshold, self.lower_is_better):
            if len(self.spread) < self.spread.size and self.kept >= self.cache_size:
                evicted = self.below.pop_weakest()  # a frame below θ gives way
                self.spread.offer(frame_id, embedding)  # not full: a slot of its own
                return Choice(True, s, evicted, key)
            kept, evicted = self.spread.offer(frame_id, embedding)
            return Choice(kept, s, evicted, key)
        if not (self.fill or self.explores):
            return Choice(False, s)
        self.below.size = self.cache_size - len(self.spread)  # the slots no passing frame holds
        kept, evicted = self.below.offer(frame_id, rank)
        return Choice(kept, s, evicted, key)

    def embedding_size(self, embedding: np.ndarray) -> int:
        return super().embedding_size(embedding) if self.spread.dim is None else self.spread.dim

    def noted(self, frame_id, choice, embedding) -> Noted:
        return frame_id, choice.score, choice.evicts, np.asarray(embedding, np.float32).tobytes()

    def restore(
        self, frame_id, score, evicts, embedding: bytes = b"", key: float | None = None
    ) -> None:
        # decided again in order, every cached decision and its eviction come out the same (a
        # decision that caches nothing changes nothing)
        embedding = np.frombuffer(embedding, dtype=np.float32)
        self._choose(frame_id, score, embedding, self.below_rank(score) if key is None else key)

    @property
    def kept(self) -> int:
        return len(self.spread) + len(self.below)

    def state(self) -> dict:
        return {**super().state(), "spread": list(self.spread.ids), "below": self.below.ranked()}


class ThresholdDiverseFill(ThresholdDiverse):
    description = "with `diverse: true` and `fill: true`: both"
    fill = True


class ThresholdDiverseExplore(Explores, ThresholdDiverse):
    description = (
        "with `diverse: true` and `explore`: both (the spread holds at most (1 − share)·N_cache)"
    )


@register
class Threshold(FirstPassing):
    name = "threshold"
    description = "HarvestNet: score > θ (distance: < ρ), the first N_cache that pass"
    uses_threshold = True
    variants = {
        ("fill",): ThresholdFill,
        ("diverse",): ThresholdDiverse,
        ("diverse", "fill"): ThresholdDiverseFill,
        ("explore",): ThresholdExplore,
        ("diverse", "explore"): ThresholdDiverseExplore,
    }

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


# explore's share of N_cache in the bench's explore arms: on the built-in scenario 0.5 beat 0.25 on
# seeds 0-2, and beat random on seeds 3-4 too (docs/results/README.md, 2026-12-24)
EXPLORE_SHARE = 0.5


def switched_on(options: tuple[str, ...]) -> dict:
    """The keyword arguments that set these options: True, or for explore the bench's share."""
    return {option: EXPLORE_SHARE if option == "explore" else True for option in options}


def policy_class(
    name: str, fill: bool = False, diverse: bool = False, explore: float = 0.0
) -> type[Policy]:
    """The class a sampler's `policy` (and its options) selects."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; the policies: {', '.join(POLICIES)}")
    if fill and explore:
        raise ValueError(
            "fill: explore fills the slots no passing frame holds already, with its sample below θ;"
            " set one of them"
        )
    cls = POLICIES[name]
    set_ = (("diverse", diverse), ("explore", explore), ("fill", fill))
    options = tuple(option for option, on in set_ if on)
    if options in cls.variants:
        return cls.variants[options]
    for option in ("diverse", "explore"):
        if option in options:
            having = [n for n, c in POLICIES.items() if (option,) in c.variants]
            raise ValueError(
                f"{option}: the {name} policy has no {option} variant (only {', '.join(having)})"
            )
    return cls


def build(
    name: str, *args, fill: bool = False, diverse: bool = False, explore: float = 0.0, **kwargs
) -> Policy:
    """A fresh round of the named policy; the other arguments are Policy's."""
    return policy_class(name, fill, diverse, explore)(*args, explore=explore, **kwargs)
