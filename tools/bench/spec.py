"""A harvestnet-bench spec, and the topology each (seed, arm) of it runs.

A spec names the data, the target(s), the rounds, the cache and the arms (docs/bench.md); every arm
runs the same pipeline on the same stream, and differs only in its sampler's policy:

    harvestnet    θ on the score, re-fitted every round by AdaptThresh (the tuner)
    harvestnet_fill  the same θ, the cache topped up with the round's best frames below it
    harvestnet_diverse  the same θ and fill, the frames that pass kept spread out on the model's
                  embedding (distinct evidence, not near-copies of one sign)
    harvestnet_explore  the same θ, a share of the cache (the spec's `explore`) kept for a sample
                  of the frames below it, drawn in proportion to non-adaptive's caching probability
    harvestnet_diverse_explore  both
    random        a uniform reservoir of N_cache frames per round
    non_adaptive  cache with probability = confidence (a distance score: its quantile)
    priority      keep the N_cache best-scored frames of the round
    oracle        the first N_cache true targets (needs ground truth: an upper bound on the harvest's purity)
    no_harvest    caches nothing: each round retrains on D^0 alone, so it shows what retraining gives
                  without any new data (the share of every other arm's gain that is not the harvest's)
    everything    every frame of every round labelled and added (the paper's all-cloud case): the
                  bound the other arms are read against, at its label, storage and training cost

Errors name the spec file, the line and the field, as the topology's do.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from harvestnet import policies, scenario, sources, topology

EVERY_FRAME = None  # an arm's cache_size: the round's length, so every frame is cached
# each arm's sampler params over the spec's (policy threshold, N_cache, no options)
SAMPLER = {
    "harvestnet": {},
    "harvestnet_fill": {"fill": True},
    "harvestnet_diverse": {"fill": True, "diverse": True},
    "harvestnet_explore": {"explore": True},  # True: the spec's share
    "harvestnet_diverse_explore": {"diverse": True, "explore": True},
    "random": {"policy": "random"},
    "non_adaptive": {"policy": "non_adaptive"},
    "priority": {"policy": "priority"},
    "oracle": {"policy": "oracle"},
    "no_harvest": {"cache_size": 0},
    # a reservoir as large as the round keeps every frame
    "everything": {"policy": "random", "cache_size": EVERY_FRAME},
}
ARMS = tuple(SAMPLER)
# the arms whose θ the tuner fits: the ones measured against the rest
HARVESTNET = tuple(arm for arm in ARMS if arm.startswith("harvestnet"))
BASELINES = ("random", "non_adaptive")  # what the paired differences are taken against


class InitialDataSpec(topology.Strict):
    """D^0: every class, but few targets (the paper's premise)."""

    per_class: int = Field(120, ge=1)
    targets: int = Field(12, ge=0)  # built-in scenario: target images
    target_tracks: int = Field(2, ge=0)  # image trees: whole target tracks
    # D^0 from this class-per-folder tree instead of the data's own split
    folder: Path | None = None


class BenchSpec(topology.Strict):
    name: str = Field("bench", pattern=topology.NAME)
    data: sources.SourceSpec = Field(default_factory=sources.BuiltinSpec)
    test: Path | None = None  # an independent test folder; default: the data's own held-out split
    test_per_class: int = Field(100, ge=1)
    targets: list[str | int] = Field(default_factory=lambda: ["road_work"], min_length=1)
    rounds: int = Field(6, ge=1)
    frames_per_round: int = Field(1500, ge=1)
    # target share per round, cycled; None: the data's own
    prevalence: list[sources.spec.Share] | None = None
    cache_size: int = Field(40, ge=1)
    # the explore arms' share of N_cache for frames below θ
    explore: float = Field(policies.EXPLORE_SHARE, gt=0.0, lt=1.0)
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    arms: list[Literal[ARMS]] = Field(default_factory=lambda: list(ARMS), min_length=1)
    score: Literal["confidence", "distance"] = "confidence"
    d0: InitialDataSpec = Field(default_factory=InitialDataSpec)
    # stage params passed through as they are (docs/topology.md), e.g. trainer: {arch: resnet20}
    trainer: dict[str, Any] = Field(default_factory=dict)
    tuner: dict[str, Any] = Field(default_factory=dict)
    inference: dict[str, Any] = Field(default_factory=dict)
    deadline_s: float = Field(900.0, gt=0)  # a lockstep round waits this long for its feedback
    # each run's final model retrained this many more times with other training seeds (retrain.py):
    # the retraining noise an arm's final-round lead must exceed
    retrain_seeds: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _distinct(self):
        for field in ("seeds", "arms"):
            if len(set(getattr(self, field))) != len(getattr(self, field)):
                raise ValueError(f"{field}: each may appear once")
        return self


def load(path: str | Path, overrides: list[str] = ()) -> tuple[BenchSpec, Path]:
    """The spec and the folder its relative paths start from."""
    path = Path(path)
    return topology.read_model(path, BenchSpec, overrides), path.resolve().parent


def class_names(spec: BenchSpec, base: Path) -> tuple[str, ...] | None:
    """The class names of the data, when it has them: what targets may be named by."""
    data = spec.data
    if isinstance(data, sources.BuiltinSpec):
        return scenario.CLASSES
    if isinstance(data, sources.FolderSpec):
        return sources.tree.ImageTree(_absolute(data.root, base), data.track_pattern).classes
    if isinstance(data, sources.VideoSpec) and data.classes:
        return tuple(data.classes)
    return None


def target_indices(spec: BenchSpec, classes: tuple[str, ...] | None) -> list[int]:
    indices = []
    for t in spec.targets:
        if isinstance(t, int):
            indices.append(t)
        elif classes is None:
            raise ValueError(
                f"targets: {spec.data.kind} data has no class names; give the target as an index"
            )
        elif t not in classes:
            near = ", ".join(classes[:8]) + (", ..." if len(classes) > 8 else "")
            raise ValueError(f"targets: no class {t!r} in the data (classes: {near})")
        else:
            indices.append(classes.index(t))
    return indices


def cache_size(spec: BenchSpec, arm: str) -> int:
    """The arm's N_cache: the spec's, or its own (no_harvest's 0, everything's round length)."""
    size = SAMPLER[arm].get("cache_size", spec.cache_size)
    return spec.frames_per_round if size is EVERY_FRAME else size


def topology_for(
    spec: BenchSpec,
    base: Path,
    targets: list[int],
    *,
    seed: int,
    arm: str,
    storage: Path,
    endpoint: str,
) -> dict:
    """The topology one arm of one seed runs: the default pipeline's eight stages, in lockstep."""
    data = spec.data.model_dump(mode="json")
    for field in ("root", "path"):
        if field in data:
            data[field] = str(_absolute(Path(data[field]), base))
    source = {"source": data, "seed": seed}
    if isinstance(spec.data, sources.FolderSpec):
        data["targets"] = list(targets)
        if spec.prevalence is not None:
            data["prevalence"] = list(spec.prevalence)
    elif spec.prevalence is not None:
        source["prevalence"] = list(spec.prevalence)
    trainer = {
        "targets": targets,
        "seed": seed,
        "bootstrap_per_class": spec.d0.per_class,
        "bootstrap_targets": spec.d0.targets,
        "bootstrap_target_tracks": spec.d0.target_tracks,
        "test_per_class": spec.test_per_class,
        **spec.trainer,
    }
    for field, value in (
        ("bootstrap_dir", spec.d0.folder),
        ("test_dir", spec.test),
        ("weights", trainer.get("weights")),
    ):
        if value is not None:
            trainer[field] = str(_absolute(Path(value), base))
    sampler = {
        "policy": "threshold",
        "score": spec.score,
        "targets": targets,
        "cache_size": spec.cache_size,
        "seed": seed,
        "fill": False,
        **SAMPLER[arm],
    }
    sampler["cache_size"] = cache_size(spec, arm)
    if sampler.get("explore") is True:
        sampler["explore"] = spec.explore
    tuner = {
        "method": "logistic",
        "class_weight": "balanced",
        "score": spec.score,
        **spec.tuner,
        "targets": targets,
    }
    return {
        "pipeline": f"bench-{spec.name}-s{seed}-{arm}".replace("_", "-"),
        "zenoh": {"mode": "peer", "router": {"embedded": True, "listen": [endpoint]}},
        "hosts": {"local": {}},
        "rounds": {
            "count": spec.rounds,
            "frames_per_round": spec.frames_per_round,
            "mode": "lockstep",
            "deadline_s": spec.deadline_s,
        },
        "storage": {"root": str(storage)},
        "stages": {
            "source": {
                "kind": "frame_source",
                "params": source,
                "inputs": {
                    "ready": ["inference.ready", "sampler.ready"],
                    "progress": "inference.predictions",
                },
            },
            "inference": {
                "kind": "inference",
                "params": dict(spec.inference),
                "inputs": {
                    "frames": "source.frames",
                    "rounds": "source.rounds",
                    "model": "trainer.model",
                },
            },
            "sampler": {
                "kind": "sampler",
                "params": sampler,
                "inputs": {
                    "predictions": "inference.predictions",
                    "rounds": "inference.rounds",
                    "params": "tuner.params",
                },
            },
            "cache": {
                "kind": "cache_writer",
                "inputs": {
                    "frames": "source.frames",
                    "decisions": "sampler.decisions",
                    "rounds": "sampler.rounds",
                },
            },
            "uploader": {
                "kind": "uploader",
                "inputs": {"caches": "cache.closed", "acks": "annotator.acks"},
            },
            "annotator": {
                "kind": "annotator",
                "params": {"mode": "ground_truth"},
                "inputs": {"manifests": "uploader.manifests", "items": "uploader.items"},
            },
            "trainer": {
                "kind": "trainer",
                "params": trainer,
                "inputs": {"labelled": "annotator.labelled"},
            },
            "tuner": {
                "kind": "threshold_tuner",
                "params": tuner,
                "inputs": {"model": "trainer.model"},
            },
        },
    }


def _absolute(path: Path, base: Path) -> Path:
    return path if path.is_absolute() else (base / path).resolve()
