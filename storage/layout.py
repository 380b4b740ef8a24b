"""Where things live under the topology's storage root."""

from __future__ import annotations

from pathlib import Path


def cache_dir(root: Path, robot: str) -> Path:
    """A robot's round caches: <root>/robots/<robot>/caches/<sampler>/round-NNNNN.mcap."""
    return root / "robots" / robot / "caches"


def dataset_path(root: Path) -> Path:
    return root / "cloud" / "dataset.sqlite"


def models_dir(root: Path) -> Path:
    return root / "cloud" / "models"


def params_note_path(root: Path, stage: str) -> Path:
    """Where a threshold tuner notes the θ it published last, so a restart publishes the same again."""
    return root / "cloud" / f"{stage}.params"


def logs_dir(root: Path) -> Path:
    return root / "logs"


def progress_path(root: Path, robot: str, stage: str) -> Path:
    """Where a frame source notes the round and frame it is at, so a restart resumes there."""
    return root / "robots" / robot / f"{stage}.progress"


def round_notes_path(root: Path, robot: str, stage: str) -> Path:
    """Where a sampler notes what it decided in the current round, so a restart goes on with its budget."""
    return root / "robots" / robot / f"{stage}.round"
