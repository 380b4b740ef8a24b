"""The class-per-folder tree of images or clips (GTSRB's 000NN/, ORL's sX/, dashcam's
positive/negative/*.mp4) as an index of names: `ImageTree`, its `Entry`s grouped into tracks, the
seeded `split` by track, `select` of whole tracks per class, `read_entries` and `load_arrays` of a
selection. The folder source replays one split; the trainer (through harvestnet/initial_data.py)
draws its D^0 and test set from the others of the same tree, so no physical object is both trained
on and streamed. A clip's kept frames (`every_n`/`every_s`) are entries too; each VIDEO_TRACK_S
stretch of a clip is a track, as the video kind's are.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from harvestnet.images import Size, resize, size_wh
from harvestnet.sources.base import SourceError, read_rgb
from harvestnet.sources.capture import (
    VIDEO_EXTENSIONS,
    FrameSubsampler,
    capture_fps,
    open_capture,
    stretch_start,
)

IMAGE_EXTENSIONS = (".ppm", ".pgm", ".png", ".jpg", ".jpeg", ".bmp")
MEDIA = IMAGE_EXTENSIONS + VIDEO_EXTENSIONS  # what a class folder may hold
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
    # "<class folder>/<track id>", "<class folder>/<file name>" for a file of its own, or
    # "<class folder>/<clip name>@<stretch start>s" for a clip's frames
    track: str
    frame: int  # position within its track, in frame order
    path: Path
    at: int | None = None  # a clip's frame: its index in the clip
    t_ns: int | None = None  # a clip's frame: its media time (index / the clip's rate)


class ImageTree:
    """An index of a class-per-folder image tree (GTSRB's 000NN/, ORL's sX/): class names are the
    sorted sub-folder names, a class index their position. Track ids come from file names through
    `track_pattern` (a regex with a `track` group and optionally a `frame` group, matched against
    the whole name); a file that does not match is a track of its own. A clip's frames, kept by
    every_n / every_s, are entries of the clip's VIDEO_TRACK_S stretches. Only names and a clip's
    frame count and rate are read here; pixels are read when a frame is played or loaded. `fps` is
    the kept frames' rate when the tree holds clips of one rate (None otherwise)."""

    def __init__(
        self,
        root: str | Path,
        track_pattern: str = GTSRB_TRACK_PATTERN,
        every_n: int = 1,
        every_s: float | None = None,
    ):
        self.root = Path(root)
        self.track_pattern = compile_track_pattern(track_pattern)
        FrameSubsampler(every_n, every_s)  # checks them now
        self.every_n, self.every_s = every_n, every_s
        self._rates: set[float] = set()
        if not self.root.is_dir():
            raise SourceError(f"image folder {self.root} does not exist")
        with os.scandir(self.root) as it:
            children = sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
        class_dirs = [e.name for e in children if e.is_dir()]
        loose = [e.name for e in children if e.is_file() and e.name.lower().endswith(MEDIA)]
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
                    f"class folder {self.root / name} holds no images or clips ({' '.join(MEDIA)})"
                )
            entries += found
        self.entries: list[Entry] = sorted(entries)
        rate = next(iter(self._rates)) if len(self._rates) == 1 else None
        self.fps = FrameSubsampler(every_n, every_s).kept_rate(rate)

    def _index_class(self, label: int, class_dir: Path) -> list[Entry]:
        tracks: dict[str, list[tuple[int, str, Path]]] = {}
        clips: list[Path] = []
        for dirpath, dirnames, filenames in os.walk(class_dir):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            folder = Path(dirpath).relative_to(self.root).as_posix()
            for name in filenames:
                if name.lower().endswith(VIDEO_EXTENSIONS):
                    clips.append(Path(dirpath) / name)
                    continue
                if not name.lower().endswith(IMAGE_EXTENSIONS):
                    continue  # GTSRB's GT-000NN.csv, ORL's README
                match = self.track_pattern.fullmatch(name)
                track = f"{folder}/{match['track'] if match else name}"
                frame = match.groupdict().get("frame") if match else None
                order = int(frame) if frame and frame.isdigit() else 0
                tracks.setdefault(track, []).append((order, name, Path(dirpath) / name))
        images = [
            Entry(label, track, i, path)
            for track, files in tracks.items()
            for i, (_, _, path) in enumerate(sorted(files))
        ]
        return images + [e for clip in clips for e in self._index_clip(label, clip)]

    def _index_clip(self, label: int, clip: Path) -> list[Entry]:
        """The clip's kept frames, from its container's frame count and rate (a constant rate, as
        a camera records)."""
        capture = open_capture(
            str(clip), f"video {clip} (not a video, or a codec this OpenCV build lacks)"
        )
        try:
            count, fps = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), capture_fps(capture)
        finally:
            capture.release()
        if count <= 0 or fps is None:
            raise SourceError(f"video {clip}: its container gives no frame count or rate")
        self._rates.add(fps)
        name = clip.relative_to(self.root).as_posix()
        subsampler, per_track = FrameSubsampler(self.every_n, self.every_s), {}
        entries = []
        for index in range(count):
            t_ns = round(index * 1e9 / fps)
            if subsampler.keep(index, t_ns):
                track = f"{name}@{stretch_start(t_ns / 1e9)}s"
                frame = per_track[track] = per_track.get(track, -1) + 1
                entries.append(Entry(label, track, frame, clip, index, t_ns))
        return entries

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


def read_entries(entries: Iterable[Entry]) -> Iterator[np.ndarray]:
    """Each entry's pixels, RGB uint8, in the order given: an image file read, a clip's frame
    decoded by reading on through the clip (reopened only when the order goes back in it)."""
    capture, clip, position = None, None, 0  # position: the index of the next frame to grab
    try:
        for entry in entries:
            if entry.at is None:
                yield read_rgb(entry.path)
                continue
            if entry.path != clip or entry.at < position:
                if capture is not None:
                    capture.release()
                capture, clip, position = (
                    open_capture(str(entry.path), f"video {entry.path}"),
                    entry.path,
                    0,
                )
            while position <= entry.at:
                if not capture.grab():
                    raise SourceError(
                        f"video {clip}: frame {entry.at} could not be read (it holds {position})"
                    )
                position += 1
            ok, bgr = capture.retrieve()
            if not ok:
                raise SourceError(f"video {clip}: frame {entry.at} could not be decoded")
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        if capture is not None:
            capture.release()


def load_arrays(entries: Sequence[Entry], size: Size) -> tuple[np.ndarray, np.ndarray]:
    """(images uint8 (N, H, W, 3) RGB at `size`, labels int64 (N,)), e.g. for D^0 or a test set."""
    if not entries:
        raise SourceError("no images to load: the selection is empty")
    width, height = size_wh(size)
    images = np.empty((len(entries), height, width, 3), dtype=np.uint8)
    for i, rgb in enumerate(read_entries(entries)):
        images[i] = resize(rgb, (width, height))
    return images, np.array([e.label for e in entries], dtype=np.int64)
