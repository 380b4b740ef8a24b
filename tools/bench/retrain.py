"""How much of a finished run's final-round score is retraining noise: its last model trained again,
from the same previous model on the same final dataset with the trainer's own settings, under other
training seeds, and scored on the same test set. A sampler's lead smaller than this spread is not
the sampler's.
"""

from __future__ import annotations

from pathlib import Path

import torch

from harvestnet import perception, topology
from harvestnet.stages.trainer import fit, round_lr, training_seed
from harvestnet.storage.dataset import Dataset
from harvestnet.storage.layout import database_path
from harvestnet.storage.models import ModelRegistry


def retrain_final(
    topology_path: Path, times: int, *, first: int = 0, storage: Path | None = None
) -> list[dict]:
    """The test scores of `times` retrainings of the run's last model, the i-th with the seed of the
    (first + i + 1)-th version after it: never one the run trained with, the same on every call.
    storage: the run's, where it is no longer where its topology says (a bench folder moved)."""
    topo = topology.load(topology_path)
    storage = storage or topo.storage_root
    params = topo.stages["trainer"].params  # a bench topology's
    torch.set_num_threads(params.threads)
    registry = ModelRegistry(database_path(storage))
    last = registry.versions()[-1]
    if last < 1:
        raise ValueError(f"{topology_path}: the run has no model after a round to retrain")
    previous, _ = registry.load(last - 1)
    dataset = Dataset(database_path(storage))
    try:
        test = dataset.arrays("test")[:2]
        scores = []
        for i in range(times):
            model, _ = perception.model_from_bytes(previous)
            fit(
                model,
                dataset,
                params,
                epochs=params.epochs,
                lr=round_lr(params),
                fine_tune=params.fine_tune,
                seed=training_seed(params, last + 1 + first + i),
            )
            scores.append(perception.evaluate(model, *test, target=params.targets))
        return scores
    finally:
        dataset.close()
