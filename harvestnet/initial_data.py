"""Where the cloud's first data come from: D^0 (Algorithm 1, line 1) and the independent test set.

- the built-in scenario: drawn from the scenario itself (its own seed streams, never a round's frame);
- a class-per-folder source split by track: its `bootstrap` and `test` splits, which no round replays;
- anything else (video, camera, MCAP): class-per-folder trees of images or clips the trainer names
  (`bootstrap_dir`, `test_dir`); those also override the source's splits.
D^0 holds every class but only a few target examples (the paper's premise: targets are rare).

`plan` finds the data from names alone (no pixels), so `harvestnet-launch --check` refuses a trainer
that has none, with the topology line of the field to set; `initial_data` then loads the pixels, at
the size of the trainer's model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvestnet import scenario
from harvestnet.sources import BuiltinSpec, FolderSpec, SourceError
from harvestnet.sources.tree import Entry, ImageTree, load_arrays, select


@dataclass(frozen=True)
class InitialData:
    classes: tuple[str, ...]
    bootstrap: tuple[np.ndarray, np.ndarray]  # images uint8 (N, H, W, 3), labels
    test: tuple[np.ndarray, np.ndarray]
    bootstrap_tracks: list[str] | None = None  # each D^0 image's track, so train/val split by track


@dataclass(frozen=True)
class DataPlan:
    """Where D^0 and the test set come from: the built-in scenario (entries None), or these entries
    of class-per-folder trees (of images or clips) sharing `classes`."""

    classes: tuple[str, ...]
    bootstrap: list[Entry] | None = None
    test: list[Entry] | None = None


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


def plan(topo, params, stage: str = "trainer") -> DataPlan:
    """Where the trainer `stage` with `params` finds D^0 and its test set; a TopologyError at the
    field to set when it finds none, when a tree cannot be indexed, or when the class lists of the
    trees, the stream and the targets disagree."""

    def fail(field: str, message: str):
        return topo.error(("stages", stage, "params", field), message)

    src = source_params(topo)
    spec = src.source if src is not None else BuiltinSpec()
    if isinstance(spec, BuiltinSpec) and params.bootstrap_dir is None and params.test_dir is None:
        classes = scenario.CLASSES
        _check_targets(params, classes, fail)
        return DataPlan(classes)
    trees, splits = {}, {}
    for field, path in (("bootstrap_dir", params.bootstrap_dir), ("test_dir", params.test_dir)):
        if path is not None:
            try:
                trees[field] = ImageTree(
                    topo.path_of(path), every_n=params.clip_every_n, every_s=params.clip_every_s
                )
            except SourceError as exc:
                raise fail(field, str(exc)) from None
    if isinstance(spec, FolderSpec):
        try:
            tree = spec.tree(topo.path.parent)
        except SourceError as exc:
            raise topo.error(
                ("stages", _source_name(topo), "params", "source", "root"), str(exc)
            ) from None
        trees["source"] = tree
        splits = tree.split(spec.fractions, spec.split_seed) if spec.fractions else {}
    bootstrap = _entries(trees, splits, "bootstrap", "D^0", spec, fail)
    test = _entries(trees, splits, "test", "an independent test set", spec, fail)
    classes = _shared_classes(trees, spec, fail)
    _check_targets(params, classes, fail)
    return DataPlan(classes, bootstrap, test)


def initial_data(topo, params, stage: str = "trainer") -> InitialData:
    """D^0 and the test set for a trainer with `params` (those `plan` reads, and bootstrap_per_class,
    bootstrap_targets, bootstrap_target_tracks, test_per_class, seed), at its model's input size."""
    where = plan(topo, params, stage)
    if where.bootstrap is None:
        cfg = builtin_scenario(topo)
        return InitialData(
            where.classes,
            scenario.bootstrap_set(
                cfg, per_class=params.bootstrap_per_class, target_count=params.bootstrap_targets
            ),
            scenario.test_set(cfg, per_class=params.test_per_class),
        )
    # torch: only the trainer loads the pixels (harvestnet/model_spec.py)
    from harvestnet import perception

    size = perception.ARCHITECTURES[params.arch].INPUT_SIZE
    targets = {t: params.bootstrap_target_tracks for t in params.targets}
    d0 = select(
        where.bootstrap,
        per_class=params.bootstrap_per_class,
        tracks_per_class=targets,
        seed=params.seed,
    )
    held_out = select(where.test, per_class=params.test_per_class, seed=params.seed)
    return InitialData(
        where.classes,
        load_arrays(d0, size),
        load_arrays(held_out, size),
        bootstrap_tracks=[e.track for e in d0],
    )


def _source_name(topo) -> str:
    return next(name for name, st in topo.stages.items() if st.kind == "frame_source")


def _entries(trees, splits, split: str, what: str, spec, fail) -> list[Entry]:
    """A tree the trainer names wins over the folder source's split of the same role."""
    field = f"{split}_dir"
    if field in trees:
        return trees[field].entries
    if split in splits:
        return splits[split]
    if isinstance(spec, FolderSpec):
        also = f", or give the folder source a {split!r} fraction"
    else:
        also = ""
    raise fail(
        field,
        f"the trainer needs {what} and the {spec.kind} source gives none: set {field} to a "
        f"class-per-folder tree of labelled images or clips{also}",
    )


def _shared_classes(trees: dict, spec, fail) -> tuple[str, ...]:
    """One class list for D^0, the test set and the stream's truth (a video source's `classes`)."""
    named = {field: tree.classes for field, tree in trees.items()}  # the trainer's trees first
    if getattr(spec, "classes", None):
        named["source"] = tuple(spec.classes)
    first, *others = named
    for field in others:
        if named[field] != named[first]:
            raise fail(
                field if field != "source" else first,
                f"classes {list(named[field])[:6]} ({field}) differ from {list(named[first])[:6]} "
                f"({first}): D^0, the test set and the stream must share one class list (the "
                "class folders' sorted names)",
            )
    return named[first]


def _check_targets(params, classes, fail) -> None:
    bad = [t for t in params.targets if not 0 <= t < len(classes)]
    if bad:
        raise fail(
            "targets",
            f"{bad} are not class indices: there are {len(classes)} classes (0-{len(classes) - 1})",
        )
