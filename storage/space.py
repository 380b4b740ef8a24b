"""Room on the disk a stage writes to: a full disk is a state the pipeline pauses on, not a hang.

Each stage that writes measures the free space under its storage root at every heartbeat (one
statvfs, microseconds) and carries it in the heartbeat; below `storage.min_free` it says so in one
line that names the path, and the frame source holds its round until every stage has room again.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from harvestnet.bus.schemas import MiB


@dataclass(frozen=True)
class Room:
    path: Path
    free: int  # bytes
    needed: int  # storage.min_free

    @property
    def low(self) -> bool:
        return self.free < self.needed

    def describe(self) -> str:
        return (
            f"{self.path} has {self.free / MiB:.1f} MiB free, "
            f"below storage.min_free ({self.needed / MiB:.0f} MiB)"
        )


def room(path: Path, needed: int) -> Room:
    """The free space of the disk `path` is on (or will be on: the nearest folder that exists)."""
    where = Path(path).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    return Room(Path(path), shutil.disk_usage(where).free, needed)
