"""Where the cloud's first data come from: D^0 (Algorithm 1, line 1) and the independent test set.

- the built-in scenario: drawn from the scenario itself (its own seed streams, never a round's frame);
- a class-per-folder source split by track: its `bootstrap` and `test` splits, which no round replays;
- anything else (video, camera, MCAP): class-per-folder trees the trainer names (`bootstrap_dir`,
  `test_dir`); those also override the source's splits.
D^0 holds every class but only a few target examples (the paper's premise: targets are rare).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvestnet import scenario
from harvestnet.sources import BuiltinSpec, FolderSpec
from harvestnet.sources.tree import Entry, ImageTree, load_arrays, select


@dataclass(frozen=True)
class InitialData:
    classes: tuple[str, ...]
    bootstrap: tuple[np.ndarray, np.ndarray]  # images uint8 (N, H, W, 3), labels
    test: tuple[np.ndarray, np.ndarray]
    bootstrap_tracks: list[str] | None = None  # each D^0 image's track, so train/val split by track


def source_params(topo):
    """The params of the topology's (first) frame source, or None."""
    src = next((st for st in topo.stages.values() if st.kind == "frame_source"), None)
    return src.params if src is not None else None


def builtin_scenario(topo, params=None) -> scenario.ScenarioConfig:
    """The built-in scenario of a frame source with `params` (None: the topology's first; the cloud's
    D^0 and test set come from its seed), over the run's rounds."""
    p = source_params(topo) if params is None else params
    cfg = dict(frames_per_round=topo.model.rounds.frames_per_round, rounds=topo.model.rounds.count)
    if p is not None:
        cfg.update(seed=p.seed, drift=p.drift)
        if p.prevalence is not None:
            cfg["prevalence"] = tuple(p.prevalence)
    return scenario.ScenarioConfig(**cfg)


def initial_data(topo, params) -> InitialData:
    """D^0 and the test set for a trainer with `params` (bootstrap_per_class, bootstrap_targets,
    bootstrap_target_tracks, test_per_class, targets, bootstrap_dir, test_dir, seed)."""
    src = source_params(topo)
    spec = src.source if src is not None else BuiltinSpec()
    base = topo.path.parent
    if isinstance(spec, BuiltinSpec) and params.bootstrap_dir is None and params.test_dir is None:
        cfg = builtin_scenario(topo)
        return InitialData(
            scenario.CLASSES,
            scenario.bootstrap_set(
                cfg, per_class=params.bootstrap_per_class, target_count=params.bootstrap_targets
            ),
            scenario.test_set(cfg, per_class=params.test_per_class),
        )
    size = getattr(spec, "size", None) or 32
    splits = _source_splits(spec, base)
    bootstrap_tree, test_tree = _tree(params.bootstrap_dir, base), _tree(params.test_dir, base)
    trees = [t for t in (bootstrap_tree, test_tree) if t is not None] + (
        [splits[0]] if splits else []
    )
    classes = trees[0].classes
    for tree in trees[1:]:
        if tree.classes != classes:
            raise ValueError(
                f"{tree.root} has classes {tree.classes[:5]}..., {trees[0].root} has {classes[:5]}...: "
                "D^0, the test set and the stream must share one class list"
            )
    bootstrap = _entries(bootstrap_tree, splits, "bootstrap", "D^0", "bootstrap_dir")
    test = _entries(test_tree, splits, "test", "an independent test set", "test_dir")
    targets = {t: params.bootstrap_target_tracks for t in params.targets}
    d0 = select(
        bootstrap, per_class=params.bootstrap_per_class, tracks_per_class=targets, seed=params.seed
    )
    held_out = select(test, per_class=params.test_per_class, seed=params.seed)
    return InitialData(
        classes,
        load_arrays(d0, size),
        load_arrays(held_out, size),
        bootstrap_tracks=[e.track for e in d0],
    )


def _entries(tree, splits, split: str, what: str, field: str) -> list[Entry]:
    """A tree the trainer names wins over the folder source's split of the same role."""
    if tree is not None:
        return tree.entries
    if splits and split in splits[1]:
        return splits[1][split]
    raise ValueError(
        f"the trainer needs {what}: give it {field} (a class-per-folder tree), or split the folder "
        f"source with a {split!r} fraction"
    )


def _tree(path: Path | None, base: Path) -> ImageTree | None:
    if path is None:
        return None
    return ImageTree(path if path.is_absolute() else base / path)


def _source_splits(spec, base: Path):
    """(tree, {split: entries}) of a folder source, or None."""
    if not isinstance(spec, FolderSpec):
        return None
    tree = ImageTree(spec.root if spec.root.is_absolute() else base / spec.root, spec.track_pattern)
    return tree, tree.split(spec.fractions, spec.split_seed) if spec.fractions else {}
