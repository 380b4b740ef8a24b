"""harvestnet-dataset: look into the cloud dataset of a run, and export it as a class-per-folder tree.

    harvestnet-dataset summary [--topology FILE [--set KEY=VALUE] | --storage DIR | --database URL]
    harvestnet-dataset export OUT [--topology FILE | --storage DIR | --database URL]
                              [--split train val test] [--numbers] [--format folder | rosbag2]
    harvestnet-dataset model OUT [--version N] [--topology FILE | --storage DIR | --database URL]

The dataset is in the cloud's database: the SQLite file under the topology's storage root, or the
PostgreSQL server its `storage.database` names (docs/design.md); reading it while the pipeline runs
is safe. `model` writes a model version's file (the latest by default), which
`harvestnet.perception.model_from_bytes` loads. Classes are named as the latest model in the registry names
them (the trainer records them), else by number. The export writes OUT/<split>/<label>-<class>/<id>.png|jpg
(folders that sort in label order), OUT/classes.txt and OUT/manifest.csv (a row per image: split,
round, robot, label, the robot's prediction and confidence, track, sampler; docs/tools.md).
`--format rosbag2` writes OUT as a ROS 2 bag (MCAP) that ROS tools, Foxglove and the rosbag
source read: each item's image on /harvestnet/image (sensor_msgs/CompressedImage as stored; a raw
one as sensor_msgs/Image) and its label on /harvestnet/label (std_msgs/String, JSON: the manifest's
fields), both stamped with when it was added.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from harvestnet.images import decode_image
from harvestnet.storage import layout
from harvestnet.storage.database import DatabaseUnreachable, check_url, is_server_url
from harvestnet.storage.dataset import CLASSES, MANIFEST, MANIFEST_COLUMNS, SPLITS, Dataset
from harvestnet.storage.models import ModelRegistry
from harvestnet.tools.console import add_version


class DatasetError(Exception):
    pass


def cloud_database(
    topology_file: str | None, storage: str | None, url: str | None, overrides: list[str] = ()
) -> Path | str:
    """Where the run's cloud database is: a server's URL, a storage root's file, or the topology's."""
    if url is not None:
        if problem := check_url(url):
            raise DatasetError(f"--database: {problem}")
        return url
    if storage is not None:
        return layout.database_path(Path(storage))
    from harvestnet import (
        topology,
    )  # imports every stage kind (torch): only when a topology is read

    try:
        return topology.load(topology_file or "topology.yaml", list(overrides)).cloud_database
    except (topology.TopologyError, OSError) as exc:
        raise DatasetError(str(exc)) from None


def open_database(where: Path | str) -> tuple[Dataset, ModelRegistry]:
    if not is_server_url(where) and not Path(where).is_file():
        # Dataset() would create an empty one: say where we looked instead
        raise DatasetError(f"no dataset at {where} (has the pipeline run with this storage root?)")
    try:
        return Dataset(where), ModelRegistry(where)
    except (ValueError, DatabaseUnreachable) as exc:
        raise DatasetError(str(exc)) from None


def class_names(registry: ModelRegistry) -> list[str] | None:
    """The classes as the trainer named them in its latest model's meta, or None."""
    latest = registry.latest()
    return latest[2].get("classes") if latest else None


def write_model(registry: ModelRegistry, out: Path, version: int | None) -> str:
    versions = registry.versions()
    if not versions:
        raise DatasetError("the registry holds no model yet")
    version = versions[-1] if version is None else version
    if version not in versions:
        raise DatasetError(
            f"no model v{version}; the registry holds v{versions[0]}..v{versions[-1]}"
        )
    payload, meta = registry.load(version)
    out.write_bytes(payload)
    metrics = meta.get("metrics", {})
    return (
        f"wrote model v{version} (through round {meta.get('through_round')}, target F1 "
        f"{metrics.get('target_f1', float('nan')):.3f}) to {out}: {len(payload)} bytes"
    )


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


def export(
    dataset: Dataset, out: Path, names: list[str] | None, splits: list[str], fmt: str = "folder"
) -> int:
    if out.exists() and (fmt == "rosbag2" or any(out.iterdir())):  # never mixes two exports
        raise DatasetError(
            f"{out} {'exists' if fmt == 'rosbag2' else 'is not empty'}; export into a new folder"
        )
    labels = {label for entry in dataset.rounds_summary() for label in entry["labels"]}
    if names is not None and labels and max(labels) >= len(names):
        raise DatasetError(
            f"label {max(labels)} has no name among the model's {len(names)} classes; try --numbers"
        )
    if fmt == "rosbag2":
        return export_rosbag(dataset, out, names, splits)
    return dataset.export(out, names, splits)


IMAGE_TOPIC, LABEL_TOPIC = "/harvestnet/image", "/harvestnet/label"


def export_rosbag(dataset: Dataset, out: Path, names: list[str] | None, splits: list[str]) -> int:
    """The items as a ROS 2 bag; returns how many images it holds."""
    from harvestnet import ros2  # rosbags' typestore: only for this format

    String = ros2.typestore().types[ros2.STRING]

    def messages():
        last = 0
        for item in dataset.items(splits):
            # A dataset keeps when an item was added, not when it was captured; the log times
            # only need to be increasing.
            t_ns = last = max(round(item["added_at"] * 1e9), last + 1)
            image, fmt = item["image"], item["image_format"]
            if fmt == "raw":
                msg = ros2.image_message(decode_image(image, fmt, item["shape"]), t_ns, "camera")
            else:
                msg = ros2.compressed_message(image, fmt, t_ns, "camera")
            label = item["label"]
            about = {k: item[k] for k in MANIFEST_COLUMNS if k in item}  # as an export's manifest
            about["class"] = names[label] if names is not None else str(label)
            yield IMAGE_TOPIC, msg, t_ns
            yield LABEL_TOPIC, String(data=json.dumps(about)), t_ns

    return ros2.write_bag(out, messages()) // 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-dataset", description=__doc__.split("\n\n")[0])
    add_version(ap)
    sub = ap.add_subparsers(dest="command", required=True)
    commands = {
        "summary": sub.add_parser(
            "summary", help="items per split and per round, with their classes"
        ),
        "export": sub.add_parser("export", help="write a class-per-folder tree"),
        "model": sub.add_parser("model", help="write a model version's file"),
    }
    commands["model"].add_argument("out", type=Path, help="the file to write")
    commands["model"].add_argument("--version", type=int, help="default: the latest")
    commands["export"].add_argument("out", type=Path, help="a new or empty folder")
    commands["export"].add_argument("--split", nargs="+", choices=SPLITS, default=list(SPLITS))
    commands["export"].add_argument(
        "--format",
        choices=("folder", "rosbag2"),
        default="folder",
        help="a class-per-folder tree (default), or a ROS 2 bag in MCAP",
    )
    for p in commands.values():
        where = p.add_mutually_exclusive_group()
        where.add_argument(
            "--topology", help="the run's topology (default topology.yaml): its storage root"
        )
        where.add_argument("--storage", help="the storage root itself")
        where.add_argument("--database", help="the PostgreSQL server's URL")
        p.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a topology value, as harvestnet-launch does (e.g. storage.root=...)",
        )
        if p is not commands["model"]:
            p.add_argument(
                "--numbers", action="store_true", help="name class folders by label number"
            )
    args = ap.parse_args(argv)
    try:
        if args.set and (args.storage or args.database):
            raise DatasetError(
                "--set changes the topology: it goes with --topology, not --storage or --database"
            )
        where = cloud_database(args.topology, args.storage, args.database, args.set)
        dataset, registry = open_database(where)
        try:
            names = None if getattr(args, "numbers", False) else class_names(registry)
            if args.command == "summary":
                print("\n".join(summary(dataset, names)))
            elif args.command == "model":
                print(write_model(registry, args.out, args.version))
            else:
                n = export(dataset, args.out, names, args.split, args.format)
                print(f"wrote {n} images to {args.out} ({', '.join(args.split)})", end="")
                print("" if args.format == "rosbag2" else f", with {MANIFEST} and {CLASSES}")
        finally:
            dataset.close()
            registry.close()
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
