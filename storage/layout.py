"""Where things live under the topology's storage root, and the names of the files there.

A round's cache and the files beside it (<root>/robots/<robot>/caches/<sampler>/):

    round-NNNNN.mcap              the closed cache (storage/round_cache.py)
    round-NNNNN.mcap.part         its journal while the round is open
    round-NNNNN.mcap.compacting   the closed cache being written, renamed into place when whole
    round-NNNNN.mcap.acks         the item ids the cloud acknowledged (stages/uploader.py)
    round-NNNNN.mcap.uploaded     written once every item is acknowledged
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from harvestnet.bus import keys

ROUND_CACHE_GLOB = "round-*.mcap"
JOURNAL_SUFFIX = ".part"
COMPACTING_SUFFIX = ".compacting"
ACKS_SUFFIX = ".acks"
UPLOADED_SUFFIX = ".uploaded"
_ROUND_CACHE = re.compile(r"round-(\d+)\.mcap")


def root_problem(root: Path) -> str | None:
    """Why the storage root cannot hold a run (a file in its place, a folder this user may not
    write, or one that cannot be made), or None."""
    if root.exists():
        if not root.is_dir():
            return f"{root} is a file, not a folder"
        if not os.access(root, os.W_OK | os.X_OK):
            return f"{root} is a folder this user may not write to"
        return None
    parent = next(p for p in root.parents if p.exists())
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return f"{root} cannot be made: {parent} is not a folder this user may write to"
    return None


def cache_dir(root: Path, robot: str) -> Path:
    """A robot's round caches: <root>/robots/<robot>/caches/<sampler>/round-NNNNN.mcap.
    ValueError for a robot that is no plain name (it must not lead out of the root)."""
    if not keys.is_name(robot):
        raise ValueError(f"{robot!r} is no robot name")
    return root / "robots" / robot / "caches"


def database_path(root: Path) -> Path:
    """The cloud's database when it is embedded (storage.database null): the dataset, the models,
    each tuner's θ and the annotators' claims, in one SQLite file (storage/database.py)."""
    return root / "cloud" / "dataset.sqlite"


def bus_facts_path(root: Path) -> Path:
    """While a launcher runs the pipeline: its router's endpoints, pipeline and run id, where the
    tools run beside the topology find them (tools/client.py)."""
    return root / "bus.json"


def logs_dir(root: Path) -> Path:
    return root / "logs"


def progress_path(root: Path, robot: str, stage: str) -> Path:
    """Where a frame source notes the round and frame it is at, so a restart resumes there."""
    return root / "robots" / robot / f"{stage}.progress"


def round_notes_path(root: Path, robot: str, stage: str) -> Path:
    """Where a sampler notes what it decided in the current round, so a restart goes on with its budget."""
    return root / "robots" / robot / f"{stage}.round"


def sampler_cache_dirs(root: Path, sampler: str) -> list[Path]:
    """Every robot's folder of the caches filed under `sampler`."""
    return sorted(root.glob(f"robots/*/caches/{sampler}"))


def round_cache_path(directory: Path, sampler: str, round_index: int) -> Path:
    """Round r's cache; `directory` is a robot's cache_dir."""
    if not keys.is_name(sampler):
        raise ValueError(f"{sampler!r} is no sampler name")
    return Path(directory) / sampler / f"round-{round_index:05d}.mcap"


def round_caches(directory: Path) -> list[Path]:
    """The closed caches in one sampler's folder, oldest round first."""
    return sorted(directory.glob(ROUND_CACHE_GLOB))


def journals(directory: Path) -> list[Path]:
    """The journals of the rounds still open in one sampler's folder, oldest round first."""
    return sorted(directory.glob(ROUND_CACHE_GLOB + JOURNAL_SUFFIX))


def round_of(cache: Path) -> int:
    """The round a cache's file holds (ValueError for a name that is not a round cache's)."""
    match = _ROUND_CACHE.fullmatch(Path(cache).name)
    if match is None:
        raise ValueError(f"{cache} is not a round cache (round-NNNNN.mcap)")
    return int(match.group(1))


def journal_path(cache: Path) -> Path:
    return cache.with_name(cache.name + JOURNAL_SUFFIX)


def cache_of_journal(journal: Path) -> Path:
    """The cache a journal becomes (ValueError for a name that is not a journal's)."""
    if not journal.name.endswith(".mcap" + JOURNAL_SUFFIX):
        raise ValueError(f"{journal} is not a round cache journal (.mcap{JOURNAL_SUFFIX})")
    return journal.with_name(journal.name.removesuffix(JOURNAL_SUFFIX))


def compacting_path(cache: Path) -> Path:
    return cache.with_name(cache.name + COMPACTING_SUFFIX)


def acks_path(cache: Path) -> Path:
    return cache.with_name(cache.name + ACKS_SUFFIX)


def uploaded_path(cache: Path) -> Path:
    return cache.with_name(cache.name + UPLOADED_SUFFIX)
