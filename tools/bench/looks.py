"""The target's recall per look, for each arm's final model, on the built-in scenario.

The built-in target changes its look from round to round (harvestnet/scenario.py), and its test set
holds every look alike. The looks an arm's final model misses are the targets its harvest left
out: a threshold on the model's own confidence caches the targets it already knows.

    python -m harvestnet.tools.bench.looks OUT     # OUT: a harvestnet-bench output on the built-in data
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from harvestnet import scenario, topology
from harvestnet.initial_data import builtin_scenario, source_params


def recall_per_look(run_topology: Path) -> tuple[list[float], list[int]]:
    """The final model's target recall on each look of the run's test set, and the targets per look."""
    from harvestnet import perception
    from harvestnet.storage.models import ModelRegistry

    topo = topology.load(run_topology)
    source = source_params(topo)
    if source is None or source.source.kind != "builtin":
        raise ValueError(
            f"{run_topology}: its source is not the built-in scenario, which has looks"
        )
    cfg = builtin_scenario(topo)
    trainer = next(s for s in topo.stages.values() if s.kind == "trainer")
    images, labels = scenario.test_set(cfg, per_class=trainer.params.test_per_class)
    registry = ModelRegistry(topo.cloud_database)
    try:
        _, payload, _ = registry.latest()
    finally:
        registry.close()
    model, _ = perception.model_from_bytes(payload)
    predicted, _, _ = perception.predict(model.eval(), images)
    # test_set spreads the looks evenly over its items: item i shows look i mod look_rounds
    look = np.arange(len(labels)) % scenario.look_rounds(cfg)
    targets = labels == scenario.TARGET_CLASS
    counts = [int(np.sum(targets & (look == k))) for k in range(scenario.look_rounds(cfg))]
    recalls = [
        float(np.mean(predicted[targets & (look == k)] == scenario.TARGET_CLASS))
        for k in range(len(counts))
    ]
    return recalls, counts


def table(out: Path) -> str:
    """Mean over seeds of each arm's recall per look, as markdown."""
    spec = json.loads((out / "results.json").read_text())["spec"]
    rows, counts = [], []
    for arm in spec["arms"]:
        per_seed = []
        for seed in spec["seeds"]:
            recalls, counts = recall_per_look(out / "runs" / f"seed-{seed}" / arm / "topology.yaml")
            per_seed.append(recalls)
        mean = np.mean(per_seed, axis=0)
        rows.append(f"| {arm} | " + " | ".join(f"{r:.2f}" for r in mean) + " |")
    head = "| arm | " + " | ".join(f"look {k} ({n})" for k, n in enumerate(counts)) + " |"
    return "\n".join([head, "|---" * (len(counts) + 1) + "|", *rows])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.looks",
        description="each arm's final target recall per look of the built-in target, mean over seeds "
        "(look k: round k's; in brackets the test set's targets of that look)",
    )
    parser.add_argument("out", type=Path, help="a harvestnet-bench output folder (built-in data)")
    args = parser.parse_args(argv)
    try:
        print(table(args.out))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
