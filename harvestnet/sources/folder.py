"""The `folder` kind: a class-per-folder image tree (harvestnet/sources/tree.py) replayed as rounds
of whole tracks, at a per-round target prevalence when asked. `FolderSpec` may name one split of the
tree to replay (e.g. "stream"); the trainer takes its D^0 and test set from the others.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from harvestnet.images import Size, resize
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.capture import FrameSubsampler
from harvestnet.sources.spec import PositiveInt, RunContext, Share, SizeSpec, Spec, resolve
from harvestnet.sources.tree import (
    GTSRB_TRACK_PATTERN,
    Entry,
    ImageTree,
    check_fractions,
    compile_track_pattern,
    group_tracks,
    read_entries,
)


class FolderSpec(Spec):
    kind: Literal["folder"]
    root: Path  # the class-per-folder tree; relative paths are taken from base_dir
    split: str | None = None  # which split to replay (e.g. "stream"); None: the whole tree
    # the split, e.g. {bootstrap: .2, test: .2, stream: .6}
    fractions: dict[str, Share] | None = None
    # the split's own seed, so the trainer's split agrees whatever the run's seed
    split_seed: int = 0
    # class folder names ("00025") or indices
    targets: list[str | int] = Field(default_factory=list)
    # target share per round, cycled; None: the tree's own share
    prevalence: list[Share] | None = None
    size: SizeSpec | None = 32  # None: as stored
    track_pattern: str = GTSRB_TRACK_PATTERN
    # a clip's frames in the tree: every n-th, or one every_s seconds of media time
    every_n: PositiveInt = 1
    every_s: Annotated[float, Field(gt=0)] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> FolderSpec:
        if (self.split is None) != (self.fractions is None):
            raise ValueError(
                "split and fractions go together: name the split to replay and the fractions"
            )
        if self.fractions is not None:
            check_fractions(self.fractions)
            if self.split not in self.fractions:
                raise ValueError(
                    f"split {self.split!r} is not among the fractions {list(self.fractions)}"
                )
        if self.prevalence is not None and (not self.prevalence or not self.targets):
            raise ValueError("prevalence needs at least one share and the target classes")
        compile_track_pattern(self.track_pattern)
        FrameSubsampler(self.every_n, self.every_s)  # every_n or every_s, not both
        return self

    def tree(self, base_dir: Path) -> ImageTree:
        """The tree it names, as the source and the trainer's D^0 and test set both index it."""
        return ImageTree(
            resolve(self.root, base_dir), self.track_pattern, self.every_n, self.every_s
        )


@dataclass(frozen=True)
class TrackCut:
    track: str
    label: int
    frames: int  # how many of its frames the round plays, from its first


@dataclass(frozen=True)
class RoundPlan:
    tracks: tuple[TrackCut, ...]  # in play order
    target_frames: int
    refilled: tuple[
        str, ...
    ]  # track pools ("target", "other" or "all") that ran dry and were refilled


class _TrackDeck:
    """Tracks dealt without replacement in a seeded order; an empty deck is reshuffled (counted)."""

    def __init__(self, name: str, tracks: list[str], rng: np.random.Generator):
        self.name, self.tracks, self.rng = name, tracks, rng
        self.refills = 0
        self._left: list[str] = []  # dealt from the end
        self._dealt_once = False

    def draw(self, in_round: set[str]) -> str:
        if not self.tracks:
            raise SourceError(f"the {self.name} pool has no tracks")
        if not self._left:
            if self._dealt_once:
                self.refills += 1
            shuffled = [self.tracks[i] for i in self.rng.permutation(len(self.tracks))]
            # A refill within a round deals the round's own tracks last, so a track plays twice in
            # one round only when the pool is smaller than the round.
            self._left = [t for t in shuffled if t in in_round] + [
                t for t in shuffled if t not in in_round
            ]
            self._dealt_once = True
        return self._left.pop()


class ImageFolderSource(Source):
    """Replays an image tree as rounds of whole tracks — each track's frames contiguous and in frame
    order, like a car approaching a sign. A round takes target tracks until its target share
    (`prevalence[r % len]` of frames_per_round, rounded) is met, the rest from non-target tracks,
    and plays them in a seeded order; the last target and the last non-target track are cut short
    so the share and the round's length are exact. prevalence None: tracks of any class, drawn
    from one pool, so the share is the tree's own. Tracks are drawn without replacement across
    rounds while a pool lasts, then the pool is refilled: `plans[r].refilled` and `refills` say
    when. The whole schedule is fixed at construction from the seed."""

    def __init__(
        self,
        tree_or_entries: ImageTree | Sequence[Entry],
        frames_per_round: int,
        rounds: int,
        targets: Sequence[int] = (),
        prevalence: Sequence[float] | None = None,
        seed: int = 0,
        size: Size | None = 32,
        classes: Sequence[str] | None = None,
        fps: float | None = None,
    ):
        if isinstance(tree_or_entries, ImageTree):
            entries, classes = tree_or_entries.entries, tree_or_entries.classes
            fps = tree_or_entries.fps
        else:
            entries = list(tree_or_entries)
        if not entries:
            raise SourceError("no images to replay: the entries are empty")
        if frames_per_round < 1 or rounds < 1:
            raise ValueError(
                f"frames_per_round and rounds must be >= 1, got {frames_per_round} and {rounds}"
            )
        if prevalence is not None:
            if not prevalence or not all(0 <= p <= 1 for p in prevalence):
                raise ValueError(f"prevalence needs at least one share in [0, 1], got {prevalence}")
            if not targets:
                raise ValueError("prevalence needs target classes")
        self.classes = tuple(classes) if classes is not None else None
        if self.classes is not None:
            bad = [t for t in targets if not 0 <= t < len(self.classes)]
            if bad:
                raise SourceError(
                    f"target indices {bad} are not classes (there are {len(self.classes)})"
                )
        self.frames_per_round, self.targets = frames_per_round, tuple(targets)
        self.prevalence = tuple(prevalence) if prevalence is not None else None
        self.size, self.fps = size, fps  # fps: a tree of clips' rate
        self._tracks = group_tracks(entries)
        self.plans: tuple[RoundPlan, ...] = self._plan(rounds, np.random.default_rng(seed))

    @classmethod
    def from_spec(cls, spec: FolderSpec, run: RunContext) -> ImageFolderSource:
        """The tree (or its split `spec.split`) at the run's frames_per_round and rounds."""
        tree = spec.tree(run.base_dir)
        entries = (
            tree.split(spec.fractions, spec.split_seed)[spec.split] if spec.split else tree.entries
        )
        if not entries:
            raise SourceError(f"split {spec.split!r} of {tree.root} holds no images")
        return cls(
            entries,
            run.frames_per_round,
            run.rounds,
            [tree.class_index(t) for t in spec.targets],
            spec.prevalence,
            run.seed,
            spec.size,
            classes=tree.classes,
            fps=tree.fps,
        )

    @property
    def refills(self) -> dict[str, int]:
        """How often each track pool ran dry and was refilled over the whole schedule."""
        counts: dict[str, int] = {}
        for plan in self.plans:
            for pool in plan.refilled:
                counts[pool] = counts.get(pool, 0) + 1
        return counts

    def rounds(self) -> int:
        return len(self.plans)

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        for cut in self.plans[r].tracks:
            entries = self._tracks[cut.track][: cut.frames]
            for entry, rgb in zip(entries, read_entries(entries)):
                yield SourceFrame(
                    resize(rgb, self.size),
                    entry.label,
                    entry.t_ns,
                    str(entry.path) if entry.at is None else f"{entry.path}#{entry.at}",
                    entry.track,
                )

    def _label(self, track: str) -> int:
        return self._tracks[track][0].label

    def _plan(self, rounds: int, rng: np.random.Generator) -> tuple[RoundPlan, ...]:
        tracks = list(self._tracks)
        if self.prevalence is None:
            decks = {"all": _TrackDeck("all", tracks, rng)}
        else:
            target = [t for t in tracks if self._label(t) in self.targets]
            decks = {
                "target": _TrackDeck(f"target (classes {list(self.targets)})", target, rng),
                "other": _TrackDeck(
                    "non-target", [t for t in tracks if self._label(t) not in self.targets], rng
                ),
            }
        plans = []
        for r in range(rounds):
            before = {name: deck.refills for name, deck in decks.items()}
            n = self.frames_per_round
            if self.prevalence is None:
                cuts = self._fill(decks["all"], n, r)
            else:
                goal = math.floor(self.prevalence[r % len(self.prevalence)] * n + 0.5)
                cuts = self._fill(decks["target"], goal, r) + self._fill(
                    decks["other"], n - goal, r
                )
            cuts = [cuts[i] for i in rng.permutation(len(cuts))]
            plans.append(
                RoundPlan(
                    tracks=tuple(cuts),
                    target_frames=sum(c.frames for c in cuts if c.label in self.targets),
                    refilled=tuple(
                        name for name, deck in decks.items() if deck.refills > before[name]
                    ),
                )
            )
        return tuple(plans)

    def _fill(self, deck: _TrackDeck, frames: int, r: int) -> list[TrackCut]:
        cuts: list[TrackCut] = []
        while frames > 0:
            try:
                track = deck.draw({c.track for c in cuts})
            except SourceError as exc:
                raise SourceError(f"round {r} needs {frames} more frames but {exc}") from None
            take = min(frames, len(self._tracks[track]))
            cuts.append(TrackCut(track, self._label(track), take))
            frames -= take
        return cuts
