"""Sampling policies (paper eq. 2, Algorithm 1 line 8, and the baselines of section 4.3).

A policy is two choices: a *score* of the frame and a *rule* that turns scores into "cache it?"
within the round's N_cache. The scores and rules are pure functions below; `RoundPolicy` is the
thin per-round state (budget, queue, reservoir, random generator) the sampler stage holds.

scores:  confidence  conf[target] (several targets: the most confident of them)
         distance    median squared L2 distance from the embedding to the target images' embeddings
         entropy     normalised entropy of the softmax, for weak points nobody has named yet
rules:   threshold     HarvestNet: score beats θ (distance: below ρ); first N that pass. With `fill`,
                       the slots no frame has passed for yet hold the round's best-scored frames
                       below θ, each given up to a later frame that passes: a θ set too strict
                       still uses the whole cache, on the near misses it was strict about
         priority      HarvestNet priority queue: the round's N best scores; evicts the weakest
         non_adaptive  cache with probability = confidence (distance: by its quantile)
         random        uniform over the round although its length is unknown (reservoir sampling)
         oracle        the true label is a target (the upper bound; needs ground truth)
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Literal

import numpy as np

Score = Literal["confidence", "distance", "entropy"]
Rule = Literal["threshold", "priority", "non_adaptive", "random", "oracle"]
RULES: tuple[str, ...] = Rule.__args__
SCORES: tuple[str, ...] = Score.__args__


# ---- scores ----


def target_score(conf: np.ndarray, targets: list[int] | tuple[int, ...]) -> float:
    """conf[target]; with several target classes, the most confident of them."""
    return float(conf[targets[0]]) if len(targets) == 1 else float(conf[list(targets)].max())


def median_sq_distance(embedding: np.ndarray, references: np.ndarray) -> float:
    """Median over the K target images of ||emb - ref_k||² (references: (K, D))."""
    diff = references - embedding
    sq = np.sort(
        np.einsum("kd,kd->k", diff, diff)
    )  # np.median costs ~15 µs of overhead on a handful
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


@dataclass(frozen=True)
class Choice:
    cached: bool
    score: float
    evicts: str | None = None


class RoundPolicy:
    """One sampler's rule and score for one round; make a new one at every round boundary."""

    def __init__(
        self,
        rule: Rule,
        score: Score,
        targets: list[int],
        cache_size: int,
        threshold: float,
        rng: np.random.Generator,
        references: np.ndarray | None = None,
        history: RecentScores | None = None,
        fill: bool = False,
    ) -> None:
        if rule not in RULES or score not in SCORES:
            raise ValueError(f"unknown policy {rule!r}/{score!r}; rules {RULES}, scores {SCORES}")
        if score == "distance" and references is None:
            raise ValueError("the distance score needs reference embeddings of the target images")
        self.rule, self.score_kind, self.targets = rule, score, list(targets)
        self.threshold, self.rng, self.references = threshold, rng, references
        self.lower_is_better = score == "distance"
        self.fill = fill and rule == "threshold"
        self.budget = RoundBudget(cache_size)
        self.queue = PriorityCache(cache_size)
        self.reservoir: list[str] = []
        self.seen = 0
        # distances remembered for the non-adaptive quantile; the stage keeps one across rounds
        self.history = history if history is not None else RecentScores()

    def score(self, conf: np.ndarray, embedding: np.ndarray | None) -> float:
        if self.score_kind == "confidence":
            return target_score(conf, self.targets)
        if self.score_kind == "entropy":
            return normalised_entropy(conf)
        return median_sq_distance(embedding, self.references)

    def decide(
        self,
        frame_id: str,
        conf: np.ndarray,
        embedding: np.ndarray | None = None,
        truth: int | None = None,
    ) -> Choice:
        s = (
            self.score(conf, embedding)
            if self.rule != "oracle"
            else float(is_target(truth, self.targets))
        )
        self.seen += 1
        if self.rule == "priority" or self.fill:
            kept, evicted = self.queue.offer(frame_id, self._priority(s))
            return Choice(kept, s, evicted)
        if self.rule == "random":
            return self._reservoir(frame_id, s)
        if self.rule == "threshold":
            wanted = passes(s, self.threshold, self.lower_is_better)
        elif self.rule == "non_adaptive":
            wanted = self.rng.random() < cache_probability(
                s, self.lower_is_better, self.history.values()
            )
            if self.lower_is_better:
                self.history.add(s)
        else:  # oracle
            wanted = s > 0
        return Choice(wanted and self.budget.take(), s)

    def resume(self, seen: int, cached: list[tuple[str, float, str | None]]) -> None:
        """Go on with a round whose first `seen` frames another process decided (a restarted sampler);
        `cached` are its cached decisions in order: (frame id, score, the frame it evicted or None)."""
        self.seen = seen
        self.rng.random(
            seen
        )  # the random and non-adaptive rules draw once a frame: draw on from there
        for frame_id, score, evicts in cached:
            if (
                self.rule == "priority" or self.fill
            ):  # offered again in order, the queue and its evictions come out the same
                self.queue.offer(frame_id, self._priority(score))
            elif self.rule == "random":
                if evicts is None:
                    self.reservoir.append(frame_id)
                else:
                    self.reservoir[self.reservoir.index(evicts)] = frame_id
            else:
                self.budget.used += 1

    def _priority(self, s: float) -> tuple[int, float]:
        """The queue's order. Priority rule: the score. Threshold with fill: any frame that passes θ
        outranks every frame that does not (and, all equal, the earlier stays: first N that pass);
        below θ the better score ranks higher."""
        better = -s if self.lower_is_better else s
        if self.fill and passes(s, self.threshold, self.lower_is_better):
            return 1, 0.0
        return 0, better

    def _reservoir(self, frame_id: str, s: float) -> Choice:
        slot = reservoir_slot(self.seen - 1, self.budget.size, self.rng.random())
        if slot is None:
            return Choice(False, s)
        if slot == len(self.reservoir):
            self.reservoir.append(frame_id)
            return Choice(True, s)
        evicted, self.reservoir[slot] = self.reservoir[slot], frame_id
        return Choice(True, s, evicted)

    @property
    def kept(self) -> int:
        """Frames in the round's cache now (after evictions)."""
        if self.rule == "priority" or self.fill:
            return len(self.queue)
        if self.rule == "random":
            return len(self.reservoir)
        return self.budget.used
