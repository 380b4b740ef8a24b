"""harvestnet-dataset: look into the cloud dataset of a run, and export it as a class-per-folder tree.

    harvestnet-dataset summary [--topology FILE | --storage DIR]
    harvestnet-dataset export OUT [--topology FILE | --storage DIR] [--split train val test] [--numbers]

The dataset is the SQLite file under the topology's storage root (docs/design.md); reading it
while the pipeline runs is safe (WAL). Classes are named as the latest model in the registry names
them (the trainer records them), else by number. The export writes OUT/<split>/<class>/<id>.png|jpg,
the layout a folder source or any training script reads back.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from harvestnet.storage import layout
from harvestnet.storage.dataset import SPLITS, Dataset
from harvestnet.storage.models import ModelRegistry


class DatasetError(Exception):
    pass


def storage_root(topology_file: str | None, storage: str | None) -> Path:
    if storage is not None:
        return Path(storage)
    from harvestnet import (
        topology,
    )  # imports every stage kind (torch): only when a topology is read

    try:
        return topology.load(topology_file or "topology.yaml").storage_root
    except (topology.TopologyError, OSError) as exc:
        raise DatasetError(str(exc)) from None


def open_dataset(root: Path) -> Dataset:
    path = layout.dataset_path(root)
    if not path.is_file():  # Dataset() would create an empty one: say where we looked instead
        raise DatasetError(f"no dataset at {path} (has the pipeline run with storage.root {root}?)")
    return Dataset(path)


def class_names(root: Path) -> list[str] | None:
    """The classes as the trainer named them in its latest model's meta, or None."""
    models = layout.models_dir(root)
    latest = ModelRegistry(models).latest() if models.is_dir() else None
    return latest[2].get("classes") if latest else None


def summary(dataset: Dataset, names: list[str] | None) -> list[str]:
    def name(c):
        return names[c] if names and c < len(names) else str(c)

    lines = [
        f"{dataset.count()} items, version {dataset.version()}: "
        + ", ".join(f"{s} {dataset.count(s)}" for s in SPLITS)
    ]
    for entry in dataset.rounds_summary():
        label = "D0" if entry["round"] < 0 else f"round {entry['round']}"
        counts = ", ".join(
            f"{name(c)} {n}" for c, n in sorted(entry["labels"].items(), key=lambda kv: -kv[1])
        )
        lines.append(f"  {label:>9}: {entry['items']:>6} items  ({counts})")
    return lines


def export(dataset: Dataset, out: Path, names: list[str] | None, splits: list[str]) -> int:
    if out.exists() and any(out.iterdir()):
        raise DatasetError(
            f"{out} is not empty; export into a new folder"
        )  # never mixes two exports
    labels = {label for entry in dataset.rounds_summary() for label in entry["labels"]}
    if names is not None and labels and max(labels) >= len(names):
        raise DatasetError(
            f"label {max(labels)} has no name among the model's {len(names)} classes; try --numbers"
        )
    return dataset.export(out, names, splits)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-dataset", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    commands = {
        "summary": sub.add_parser(
            "summary", help="items per split and per round, with their classes"
        ),
        "export": sub.add_parser("export", help="write a class-per-folder tree"),
    }
    commands["export"].add_argument("out", type=Path, help="a new or empty folder")
    commands["export"].add_argument("--split", nargs="+", choices=SPLITS, default=list(SPLITS))
    for p in commands.values():
        where = p.add_mutually_exclusive_group()
        where.add_argument(
            "--topology", help="the run's topology (default topology.yaml): its storage root"
        )
        where.add_argument("--storage", help="the storage root itself")
        p.add_argument("--numbers", action="store_true", help="name class folders by label number")
    args = ap.parse_args(argv)
    try:
        root = storage_root(args.topology, args.storage)
        names = None if args.numbers else class_names(root)
        dataset = open_dataset(root)
        try:
            if args.command == "summary":
                print("\n".join(summary(dataset, names)))
            else:
                n = export(dataset, args.out, names, args.split)
                print(f"wrote {n} images to {args.out} ({', '.join(args.split)})")
        finally:
            dataset.close()
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
