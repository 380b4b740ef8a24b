"""The class-per-folder image tree (GTSRB's 000NN/, ORL's sX/) as an index of names: `ImageTree`,
its `Entry`s grouped into tracks, the seeded `split` by track, `select` of whole tracks per class and
`load_arrays` of a selection. The folder source replays one split; the trainer (through
harvestnet/initial_data.py) draws its D^0 and test set from the others of the same tree, so no
physical object is both trained on and streamed.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvestnet.sources.base import Size, SourceError, read_rgb, resize, size_wh

IMAGE_EXTENSIONS = (".ppm", ".pgm", ".png", ".jpg", ".jpeg", ".bmp")
# GTSRB names a file TTTTT_FFFFF.ppm: track T (one physical sign), frame F (the car approaching it).
GTSRB_TRACK_PATTERN = r"(?P<track>\d+)_(?P<frame>\d+)\.[^.]+"


def _hash_key(seed: int, track: str) -> int:
    # sha256, not hash(): the same order in every process, so the trainer and the source agree.
    return int.from_bytes(hashlib.sha256(f"{seed}\0{track}".encode()).digest()[:8], "big")


def _shown(names: Sequence[str], most: int = 12) -> str:
    return ", ".join(names[:most]) + (f", ... ({len(names)} in all)" if len(names) > most else "")


@dataclass(frozen=True, order=True)
class Entry:
    label: int  # index of its class folder in the tree's sorted class names
    track: str  # "<class folder>/<track id>", or "<class folder>/<file name>" for a file of its own
    frame: int  # position within its track, in frame order
    path: Path


class ImageTree:
    """An index of a class-per-folder image tree (GTSRB's 000NN/, ORL's sX/): class names are the
    sorted sub-folder names, a class index their position. Track ids come from file names through
    `track_pattern` (a regex with a `track` group and optionally a `frame` group, matched against
    the whole name); a file that does not match is a track of its own. Only the names are read
    here; pixels are read when a frame is played or loaded."""

    def __init__(self, root: str | Path, track_pattern: str = GTSRB_TRACK_PATTERN):
        self.root = Path(root)
        self.track_pattern = compile_track_pattern(track_pattern)
        if not self.root.is_dir():
            raise SourceError(f"image folder {self.root} does not exist")
        with os.scandir(self.root) as it:
            children = sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
        class_dirs = [e.name for e in children if e.is_dir()]
        loose = [
            e.name for e in children if e.is_file() and e.name.lower().endswith(IMAGE_EXTENSIONS)
        ]
        if loose:
            raise SourceError(
                f"{self.root} holds images outside class folders ({_shown(loose, 3)}); "
                "expected one sub-folder per class"
            )
        if not class_dirs:
            raise SourceError(f"{self.root} has no class sub-folders")
        self.classes: tuple[str, ...] = tuple(class_dirs)
        entries: list[Entry] = []
        for label, name in enumerate(self.classes):
            found = self._index_class(label, self.root / name)
            if not found:
                raise SourceError(
                    f"class folder {self.root / name} holds no images ({' '.join(IMAGE_EXTENSIONS)})"
                )
            entries += found
        self.entries: list[Entry] = sorted(entries)

    def _index_class(self, label: int, class_dir: Path) -> list[Entry]:
        tracks: dict[str, list[tuple[int, str, Path]]] = {}
        for dirpath, dirnames, filenames in os.walk(class_dir):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            folder = Path(dirpath).relative_to(self.root).as_posix()
            for name in filenames:
                if not name.lower().endswith(IMAGE_EXTENSIONS):
                    continue  # GTSRB's GT-000NN.csv, ORL's README
                match = self.track_pattern.fullmatch(name)
                track = f"{folder}/{match['track'] if match else name}"
                frame = match.groupdict().get("frame") if match else None
                order = int(frame) if frame and frame.isdigit() else 0
                tracks.setdefault(track, []).append((order, name, Path(dirpath) / name))
        return [
            Entry(label, track, i, path)
            for track, files in tracks.items()
            for i, (_, _, path) in enumerate(sorted(files))
        ]

    def tracks(self) -> dict[str, list[Entry]]:
        return group_tracks(self.entries)

    def class_index(self, cls: str | int) -> int:
        """A class given by folder name ("00025") or index (25)."""
        if isinstance(cls, int):
            if not 0 <= cls < len(self.classes):
                raise SourceError(
                    f"{self.root} has {len(self.classes)} classes; no class index {cls}"
                )
            return cls
        if cls not in self.classes:
            raise SourceError(
                f"{self.root} has no class folder {cls!r}; classes: {_shown(self.classes)}"
            )
        return self.classes.index(cls)

    def split(self, fractions: Mapping[str, float], seed: int = 0) -> dict[str, list[Entry]]:
        """Disjoint splits by track, never by image, so no physical object lands in two of them.
        Within each class the tracks are ordered by a hash of (seed, track id) and cut in the given
        fractions of its track count (largest remainder), so every class is represented in each
        split in proportion; the same tree and seed always give the same split."""
        check_fractions(fractions)
        names = list(fractions)
        out: dict[str, list[Entry]] = {name: [] for name in names}
        by_class: dict[int, dict[str, list[Entry]]] = {}
        for track, entries in self.tracks().items():
            by_class.setdefault(entries[0].label, {})[track] = entries
        for tracks in by_class.values():
            order = sorted(tracks, key=lambda t: _hash_key(seed, t))
            start = 0
            for name, count in zip(names, _apportion(len(order), [fractions[n] for n in names])):
                for track in order[start : start + count]:
                    out[name] += tracks[track]
                start += count
        return {name: sorted(entries) for name, entries in out.items()}


def compile_track_pattern(pattern: str) -> re.Pattern:
    try:
        compiled = re.compile(pattern)
    except re.error as exc:
        raise ValueError(f"track_pattern {pattern!r} is not a valid regex: {exc}") from None
    if "track" not in compiled.groupindex:
        raise ValueError(f"track_pattern {pattern!r} needs a named group (?P<track>...)")
    return compiled


def check_fractions(fractions: Mapping[str, float]) -> None:
    if not fractions:
        raise ValueError("a split needs at least one named fraction")
    if any(not 0 <= f <= 1 for f in fractions.values()):
        raise ValueError(f"split fractions must lie in [0, 1], got {dict(fractions)}")
    if abs(sum(fractions.values()) - 1) > 1e-6:
        raise ValueError(
            f"split fractions must add up to 1, got {dict(fractions)} (sum {sum(fractions.values()):g})"
        )


def _apportion(n: int, fractions: list[float]) -> list[int]:
    """n items in the given fractions, as whole counts adding up to n (largest remainder first)."""
    exact = [f * n for f in fractions]
    counts = [math.floor(x) for x in exact]
    by_remainder = sorted(range(len(exact)), key=lambda i: (-(exact[i] - counts[i]), i))
    for i in by_remainder[: n - sum(counts)]:
        counts[i] += 1
    return counts


def group_tracks(entries: Sequence[Entry]) -> dict[str, list[Entry]]:
    """Entries by track (tracks in first-seen order), each track's entries in frame order."""
    tracks: dict[str, list[Entry]] = {}
    for entry in entries:
        tracks.setdefault(entry.track, []).append(entry)
    return {track: sorted(frames) for track, frames in tracks.items()}


def select(
    entries: Sequence[Entry],
    per_class: int | None = None,
    tracks_per_class: Mapping[int, int] | None = None,
    seed: int = 0,
) -> list[Entry]:
    """Whole tracks drawn per class in a seeded order: `tracks_per_class[c]` tracks of class c
    (e.g. {25: 2}: the target from only two signs), then at most `per_class` images of each class
    (the last track drawn is cut to fit). Classes absent from tracks_per_class keep all their tracks."""
    if per_class is not None and per_class < 0:
        raise ValueError(f"per_class must be >= 0, got {per_class}")
    by_class: dict[int, dict[str, list[Entry]]] = {}
    for track, frames in group_tracks(entries).items():
        by_class.setdefault(frames[0].label, {})[track] = frames
    wanted_tracks = dict(tracks_per_class or {})
    unknown = sorted(set(wanted_tracks) - set(by_class))
    if unknown:
        raise SourceError(f"tracks_per_class names classes {unknown} that have no images here")
    chosen: list[Entry] = []
    for label, tracks in by_class.items():
        order = sorted(tracks, key=lambda t: _hash_key(seed, t))
        if label in wanted_tracks:
            k = wanted_tracks[label]
            if not 0 <= k <= len(order):
                raise SourceError(f"class {label} has {len(order)} tracks here; cannot select {k}")
            order = order[:k]
        taken: list[Entry] = []
        for track in order:
            if per_class is not None and len(taken) >= per_class:
                break
            frames = tracks[track]
            taken += frames if per_class is None else frames[: per_class - len(taken)]
        chosen += taken
    return sorted(chosen)


def load_arrays(entries: Sequence[Entry], size: Size) -> tuple[np.ndarray, np.ndarray]:
    """(images uint8 (N, H, W, 3) RGB at `size`, labels int64 (N,)), e.g. for D^0 or a test set."""
    if not entries:
        raise SourceError("no images to load: the selection is empty")
    width, height = size_wh(size)
    images = np.empty((len(entries), height, width, 3), dtype=np.uint8)
    for i, entry in enumerate(entries):
        images[i] = resize(read_rgb(entry.path), (width, height))
    return images, np.array([e.label for e in entries], dtype=np.int64)
