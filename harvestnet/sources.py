"""Where the robot's frames come from: the built-in scenario, a class-per-folder image tree, video
files, a camera, or an MCAP recording — each a `Source` that hands the frame_source stage one round
of frames at a time. Pacing, encoding and publishing are the stage's; a source only says what the
frames are, in which order, and (when it knows) their truth, media time and origin.

`SourceSpec` is the configuration of a source (a pydantic union on `kind`) and `open_source` turns
one into a `Source`. `ImageTree`, `select` and `load_arrays` also serve the trainer, which draws its
D^0 and test sets from the same tree the source replays, split by track so no physical object is
both trained on and streamed.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import re
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Annotated, Any, Literal

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from harvestnet import scenario
from harvestnet.bus.codec import MalformedMessage, decode, encode
from harvestnet.bus.schemas import FRAME
from harvestnet.images import decode_image
from harvestnet.storage.round_cache import METADATA_NAME as ROUND_CACHE_METADATA
from harvestnet.storage.round_cache import CachedItem, read_round_cache

IMAGE_EXTENSIONS = (".ppm", ".pgm", ".png", ".jpg", ".jpeg", ".bmp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
# GTSRB names a file TTTTT_FFFFF.ppm: track T (one physical sign), frame F (the car approaching it).
GTSRB_TRACK_PATTERN = r"(?P<track>\d+)_(?P<frame>\d+)\.[^.]+"

Size = int | tuple[int, int]  # an int: a square; a pair: (width, height)


class SourceError(ValueError):
    """Input a source cannot use: a missing or empty folder, an unreadable file, an unknown class."""


@dataclass(frozen=True)
class SourceFrame:
    image: np.ndarray  # (H, W, 3) uint8 RGB, already resized
    truth: int | None  # class index when the source knows it (replayed labelled data)
    t_ns: int | None  # media time within its clip/recording, when known
    ref: str  # where it came from: a path, or "path#frame_index"
    track: (
        str | None
    )  # the physical object / stretch of clip it shows (GTSRB track, VIDEO_TRACK_S of a video)


class Source(ABC):
    classes: tuple[str, ...] | None = None  # names of the truth indices, when known
    fps: float | None = None  # the rate at which its frames play in real time; None: no such rate

    @abstractmethod
    def rounds(self) -> int | None:
        """How many rounds it can supply; None: unbounded (a camera)."""

    @abstractmethod
    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        """Round r's frames in order; the same every time for the same configuration and seed."""

    def close(self) -> None:  # noqa: B027 (most sources hold nothing open)
        """Releases what the source holds open (a camera)."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_round(self, r: int) -> None:
        n = self.rounds()
        if r < 0 or (n is not None and r >= n):
            raise IndexError(f"round {r} is out of range: this source has {n} rounds")


# ---- shared helpers -------------------------------------------------------------------------------


def size_wh(size: Size) -> tuple[int, int]:
    width, height = (size, size) if isinstance(size, int) else size
    if width < 1 or height < 1:
        raise ValueError(f"a size needs positive width and height, got {size!r}")
    return int(width), int(height)


def resize(image: np.ndarray, size: Size | None) -> np.ndarray:
    """The image at `size` (an int: square; a pair: (width, height)); None keeps it as it is.
    Shrinking uses INTER_AREA, which averages pixels instead of skipping them (no aliasing)."""
    if size is None:
        return image
    width, height = size_wh(size)
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    shrinking = width <= w and height <= h
    return cv2.resize(
        image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    )


def read_rgb(path: Path) -> np.ndarray:
    """An image file as RGB uint8; grey images (ORL's PGM) get their one channel replicated."""
    bgr = cv2.imread(
        str(path), cv2.IMREAD_COLOR
    )  # IMREAD_COLOR replicates grey into three channels
    if bgr is None:
        raise SourceError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_TIME_SLACK_NS = 1_000  # container timestamps come as float milliseconds (300.00000000000006)


class FrameSubsampler:
    """Which frames of one stream to keep: every n-th (every_n), or one whenever at least every_s
    seconds of media time have passed since the last one kept (every_s). One per clip: a clip's
    first frame is always kept."""

    def __init__(self, every_n: int = 1, every_s: float | None = None):
        if every_n < 1:
            raise ValueError(f"every_n must be >= 1, got {every_n}")
        if every_s is not None and every_s <= 0:
            raise ValueError(f"every_s must be > 0, got {every_s}")
        if every_s is not None and every_n != 1:
            raise ValueError("give every_n or every_s, not both")
        self.every_n, self.every_s = every_n, every_s
        self._last_kept_ns: int | None = None

    def keep(self, index: int, t_ns: int | None) -> bool:
        if self.every_s is None:
            return index % self.every_n == 0
        if t_ns is None:
            raise SourceError("every_s needs media time, and this stream has none")
        if (
            self._last_kept_ns is None
            or t_ns - self._last_kept_ns >= self.every_s * 1e9 - _TIME_SLACK_NS
        ):
            self._last_kept_ns = t_ns
            return True
        return False

    def kept_rate(self, native_fps: float | None) -> float | None:
        """The rate of kept frames in media time, for a stream at a constant native_fps."""
        if not native_fps:
            return None
        if self.every_s is None:
            return native_fps / self.every_n
        frames_apart = max(1, math.ceil(self.every_s * native_fps - 1e-6))
        return native_fps / frames_apart


def _hash_key(seed: int, track: str) -> int:
    # sha256, not hash(): the same order in every process, so the trainer and the source agree.
    return int.from_bytes(hashlib.sha256(f"{seed}\0{track}".encode()).digest()[:8], "big")


def _shown(names: Sequence[str], most: int = 12) -> str:
    return ", ".join(names[:most]) + (f", ... ({len(names)} in all)" if len(names) > most else "")


# ---- the built-in scenario ------------------------------------------------------------------------


class BuiltinSource(Source):
    """The procedurally rendered scenario of harvestnet/scenario.py."""

    classes = scenario.CLASSES

    def __init__(self, cfg: scenario.ScenarioConfig):
        self.cfg = cfg

    def rounds(self) -> int:
        return self.cfg.rounds

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        for i, (image, label) in enumerate(scenario.round_stream(self.cfg, r)):
            yield SourceFrame(
                image, label, None, f"builtin/seed-{self.cfg.seed}/round-{r}#{i}", None
            )


# ---- class-per-folder image trees -----------------------------------------------------------------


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
        self.track_pattern = _compile_track_pattern(track_pattern)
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
        _check_fractions(fractions)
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


def _compile_track_pattern(pattern: str) -> re.Pattern:
    try:
        compiled = re.compile(pattern)
    except re.error as exc:
        raise ValueError(f"track_pattern {pattern!r} is not a valid regex: {exc}") from None
    if "track" not in compiled.groupindex:
        raise ValueError(f"track_pattern {pattern!r} needs a named group (?P<track>...)")
    return compiled


def _check_fractions(fractions: Mapping[str, float]) -> None:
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


@dataclass(frozen=True)
class TrackCut:
    track: str
    label: int
    frames: int  # how many of its frames the round plays, from its first


@dataclass(frozen=True)
class RoundPlan:
    tracks: tuple[TrackCut, ...]  # in play order
    target_frames: int
    refilled: tuple[
        str, ...
    ]  # track pools ("target", "other" or "all") that ran dry and were refilled


class _TrackDeck:
    """Tracks dealt without replacement in a seeded order; an empty deck is reshuffled (counted)."""

    def __init__(self, name: str, tracks: list[str], rng: np.random.Generator):
        self.name, self.tracks, self.rng = name, tracks, rng
        self.refills = 0
        self._left: list[str] = []  # dealt from the end
        self._dealt_once = False

    def draw(self, in_round: set[str]) -> str:
        if not self.tracks:
            raise SourceError(f"the {self.name} pool has no tracks")
        if not self._left:
            if self._dealt_once:
                self.refills += 1
            shuffled = [self.tracks[i] for i in self.rng.permutation(len(self.tracks))]
            # A refill within a round deals the round's own tracks last, so a track plays twice in
            # one round only when the pool is smaller than the round.
            self._left = [t for t in shuffled if t in in_round] + [
                t for t in shuffled if t not in in_round
            ]
            self._dealt_once = True
        return self._left.pop()


class ImageFolderSource(Source):
    """Replays an image tree as rounds of whole tracks — each track's frames contiguous and in frame
    order, like a car approaching a sign. A round takes target tracks until its target share
    (`prevalence[r % len]` of frames_per_round, rounded) is met, the rest from non-target tracks,
    and plays them in a seeded order; the last target and the last non-target track are cut short
    so the share and the round's length are exact. prevalence None: tracks of any class, drawn
    from one pool, so the share is the tree's own. Tracks are drawn without replacement across
    rounds while a pool lasts, then the pool is refilled: `plans[r].refilled` and `refills` say
    when. The whole schedule is fixed at construction from the seed."""

    def __init__(
        self,
        tree_or_entries: ImageTree | Sequence[Entry],
        frames_per_round: int,
        rounds: int,
        targets: Sequence[int] = (),
        prevalence: Sequence[float] | None = None,
        seed: int = 0,
        size: Size | None = 32,
        classes: Sequence[str] | None = None,
    ):
        if isinstance(tree_or_entries, ImageTree):
            entries, classes = tree_or_entries.entries, tree_or_entries.classes
        else:
            entries = list(tree_or_entries)
        if not entries:
            raise SourceError("no images to replay: the entries are empty")
        if frames_per_round < 1 or rounds < 1:
            raise ValueError(
                f"frames_per_round and rounds must be >= 1, got {frames_per_round} and {rounds}"
            )
        if prevalence is not None:
            if not prevalence or not all(0 <= p <= 1 for p in prevalence):
                raise ValueError(f"prevalence needs at least one share in [0, 1], got {prevalence}")
            if not targets:
                raise ValueError("prevalence needs target classes")
        self.classes = tuple(classes) if classes is not None else None
        if self.classes is not None:
            bad = [t for t in targets if not 0 <= t < len(self.classes)]
            if bad:
                raise SourceError(
                    f"target indices {bad} are not classes (there are {len(self.classes)})"
                )
        self.frames_per_round, self.targets = frames_per_round, tuple(targets)
        self.prevalence = tuple(prevalence) if prevalence is not None else None
        self.size = size
        self._tracks = group_tracks(entries)
        self.plans: tuple[RoundPlan, ...] = self._plan(rounds, np.random.default_rng(seed))

    @property
    def refills(self) -> dict[str, int]:
        """How often each track pool ran dry and was refilled over the whole schedule."""
        counts: dict[str, int] = {}
        for plan in self.plans:
            for pool in plan.refilled:
                counts[pool] = counts.get(pool, 0) + 1
        return counts

    def rounds(self) -> int:
        return len(self.plans)

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        for cut in self.plans[r].tracks:
            for entry in self._tracks[cut.track][: cut.frames]:
                yield SourceFrame(
                    resize(read_rgb(entry.path), self.size),
                    entry.label,
                    None,
                    str(entry.path),
                    entry.track,
                )

    def _label(self, track: str) -> int:
        return self._tracks[track][0].label

    def _plan(self, rounds: int, rng: np.random.Generator) -> tuple[RoundPlan, ...]:
        tracks = list(self._tracks)
        if self.prevalence is None:
            decks = {"all": _TrackDeck("all", tracks, rng)}
        else:
            target = [t for t in tracks if self._label(t) in self.targets]
            decks = {
                "target": _TrackDeck(f"target (classes {list(self.targets)})", target, rng),
                "other": _TrackDeck(
                    "non-target", [t for t in tracks if self._label(t) not in self.targets], rng
                ),
            }
        plans = []
        for r in range(rounds):
            before = {name: deck.refills for name, deck in decks.items()}
            n = self.frames_per_round
            if self.prevalence is None:
                cuts = self._fill(decks["all"], n, r)
            else:
                goal = math.floor(self.prevalence[r % len(self.prevalence)] * n + 0.5)
                cuts = self._fill(decks["target"], goal, r) + self._fill(
                    decks["other"], n - goal, r
                )
            cuts = [cuts[i] for i in rng.permutation(len(cuts))]
            plans.append(
                RoundPlan(
                    tracks=tuple(cuts),
                    target_frames=sum(c.frames for c in cuts if c.label in self.targets),
                    refilled=tuple(
                        name for name, deck in decks.items() if deck.refills > before[name]
                    ),
                )
            )
        return tuple(plans)

    def _fill(self, deck: _TrackDeck, frames: int, r: int) -> list[TrackCut]:
        cuts: list[TrackCut] = []
        while frames > 0:
            try:
                track = deck.draw({c.track for c in cuts})
            except SourceError as exc:
                raise SourceError(f"round {r} needs {frames} more frames but {exc}") from None
            take = min(frames, len(self._tracks[track]))
            cuts.append(TrackCut(track, self._label(track), take))
            frames -= take
        return cuts


# ---- video files and cameras ----------------------------------------------------------------------


def _open_capture(what: str | int, describe: str) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(what)
    if not capture.isOpened():
        capture.release()
        raise SourceError(f"cannot open {describe}")
    return capture


def _media_time_ns(
    capture: cv2.VideoCapture, index: int, fps: float | None, last_ns: int | None
) -> int | None:
    """The grabbed frame's media time: the container's timestamp, or index / fps where the backend
    reports none that advances (some return 0 throughout)."""
    t_ns = round(capture.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
    if (index == 0 and t_ns >= 0) or (last_ns is not None and t_ns > last_ns):
        return t_ns
    return round(index * 1e9 / fps) if fps else None


def _clip_frames(
    path: Path, subsampler: FrameSubsampler, *, skip: int = 0, pixels: bool = True
) -> Iterator[tuple[int, int | None, np.ndarray | None]]:
    """(frame index, media time, BGR image) of a clip's kept frames after the first `skip` kept
    ones. Skipped and dropped frames are only grabbed, not converted; pixels=False grabs all."""
    capture = _open_capture(
        str(path), f"video {path} (not a video, or a codec this OpenCV build lacks)"
    )
    fps = capture.get(cv2.CAP_PROP_FPS) or None
    try:
        index, kept, last_ns = 0, 0, None
        while capture.grab():
            t_ns = last_ns = _media_time_ns(capture, index, fps, last_ns)
            if subsampler.keep(index, t_ns):
                if kept >= skip:
                    image = None
                    if pixels:
                        ok, image = capture.retrieve()
                        if not ok:
                            raise SourceError(f"video {path}: frame {index} could not be decoded")
                    yield index, t_ns, image
                kept += 1
            index += 1
        if index == 0:
            raise SourceError(f"video {path}: no frame could be decoded")
    finally:
        capture.release()


@dataclass(frozen=True)
class _ClipSpan:
    clip: Path
    skip: int  # kept frames of the clip before the span
    take: int | None  # kept frames in the span; None: to the clip's end


def _video_rounds(path: Path) -> list[list[Path]]:
    """A folder's clips per round: one sub-folder per round (its clips in name order), or, in a
    folder of clips only, one clip per round."""
    if not path.is_dir():
        raise SourceError(f"no video file or folder at {path}")
    children = sorted(p for p in path.iterdir() if not p.name.startswith("."))
    folders = [p for p in children if p.is_dir()]
    clips = [p for p in children if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS]
    if folders and clips:
        raise SourceError(
            f"{path} holds both clips and sub-folders; expected one or the other "
            "(sub-folders: one per round; clips: one per round)"
        )
    if clips:
        return [[clip] for clip in clips]
    if not folders:
        raise SourceError(f"{path} holds no video files ({' '.join(VIDEO_EXTENSIONS)})")
    rounds = []
    for folder in folders:
        found = sorted(
            p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS
        )
        if not found:
            raise SourceError(
                f"round folder {folder} holds no video files ({' '.join(VIDEO_EXTENSIONS)})"
            )
        rounds.append(found)
    return rounds


# A video's frames a few seconds apart are near-copies, minutes apart they are other scenes: each
# VIDEO_TRACK_S stretch of a clip is one track, so a long recording still splits into many.
VIDEO_TRACK_S = 10


def _video_track(clip: Path, t_ns: int | None) -> str:
    if t_ns is None:  # a clip with no media time: one track
        return str(clip)
    return f"{clip}@{_stretch_start(t_ns / 1e9)}s"


def _stretch_start(seconds: float) -> int:
    return int(seconds // VIDEO_TRACK_S * VIDEO_TRACK_S)


class VideoSource(Source):
    """Frames of video files, decoded by OpenCV. `path` a file: its frames, one round, or rounds of
    frames_per_round kept frames (the last may be shorter). `path` a folder: one round per
    sub-folder (its clips in name order; "a folder of clips with one sub-folder per day"), or one
    per clip when it holds clips only. truth_from="parent": a frame's truth is the index of its
    clip's folder name in `classes` (dashcam: negative/positive). `fps` is the rate of the kept
    frames in media time (the container's rate over the subsampling); t_ns is each frame's media
    time within its clip."""

    def __init__(
        self,
        path: str | Path,
        frames_per_round: int | None = None,
        every_n: int = 1,
        every_s: float | None = None,
        size: Size | None = None,
        classes: Sequence[str] | None = None,
        truth_from: Literal["none", "parent"] = "none",
    ):
        self.path = Path(path)
        self.every_n, self.every_s, self.size = every_n, every_s, size
        subsampler = FrameSubsampler(every_n, every_s)  # checks the settings now
        if truth_from not in ("none", "parent"):
            raise ValueError(f"truth_from must be 'none' or 'parent', got {truth_from!r}")
        if truth_from == "parent" and not classes:
            raise ValueError("truth_from='parent' needs the class names (classes)")
        self.classes = tuple(classes) if classes else None
        self.truth_from = truth_from
        if frames_per_round is not None and frames_per_round < 1:
            raise ValueError(f"frames_per_round must be >= 1, got {frames_per_round}")
        if self.path.is_file():
            if frames_per_round is None:
                self._rounds = [[_ClipSpan(self.path, 0, None)]]
            else:
                kept = sum(
                    1
                    for _ in _clip_frames(
                        self.path, FrameSubsampler(every_n, every_s), pixels=False
                    )
                )
                self._rounds = [
                    [_ClipSpan(self.path, start, frames_per_round)]
                    for start in range(0, kept, frames_per_round)
                ]
        else:
            if frames_per_round is not None:
                raise ValueError(
                    f"frames_per_round cuts a single file into rounds; the rounds of folder "
                    f"{self.path} are its sub-folders or clips"
                )
            self._rounds = [
                [_ClipSpan(clip, 0, None) for clip in clips] for clips in _video_rounds(self.path)
            ]
        clips = [span.clip for spans in self._rounds for span in spans]
        self._truth = {clip: self._parent_truth(clip) for clip in clips}
        rates = []
        for clip in dict.fromkeys(clips):  # fail now, naming the file, rather than rounds later
            capture = _open_capture(
                str(clip), f"video {clip} (not a video, or a codec this OpenCV build lacks)"
            )
            rates.append(capture.get(cv2.CAP_PROP_FPS) or None)
            capture.release()
        self.native_fps = rates[
            0
        ]  # the first clip's: a folder of one camera's clips shares one rate
        self.fps = subsampler.kept_rate(self.native_fps)
        self._resume: tuple[int, Iterator] | None = (
            None  # a chunked file's reader, where round r+1 starts
        )

    def _parent_truth(self, clip: Path) -> int | None:
        if self.truth_from != "parent":
            return None
        if clip.parent.name not in self.classes:
            raise SourceError(
                f"video {clip}: its folder {clip.parent.name!r} is none of the classes "
                f"{list(self.classes)}"
            )
        return self.classes.index(clip.parent.name)

    def rounds(self) -> int:
        return len(self._rounds)

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        for span in self._rounds[r]:
            if self._resume is not None and self._resume[0] == r:
                frames = self._resume[
                    1
                ]  # continue where round r-1 stopped instead of grabbing again
            else:
                frames = _clip_frames(
                    span.clip, FrameSubsampler(self.every_n, self.every_s), skip=span.skip
                )
            self._resume = None
            for index, t_ns, bgr in islice(frames, span.take):
                image = resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.size)
                yield SourceFrame(
                    image,
                    self._truth[span.clip],
                    t_ns,
                    f"{span.clip}#{index}",
                    _video_track(span.clip, t_ns),
                )
            if span.take is not None:
                self._resume = (r + 1, frames)


class CameraSource(Source):
    """A live camera (cv2.VideoCapture's device index or name; a video file works too). Rounds are
    consecutive stretches of frames_per_round kept frames and never run out; frames are whatever
    the camera shows when they are read, so there is no truth and no replay. A frame's track is the
    VIDEO_TRACK_S stretch of wall-clock time it was grabbed in, as a video's is of media time:
    frames seconds apart are near-copies, so the dataset keeps them on one side of its split."""

    def __init__(
        self,
        device: int | str,
        frames_per_round: int,
        size: Size | None = None,
        every_n: int = 1,
        clock=time.time,
    ):
        if frames_per_round < 1:
            raise ValueError(f"frames_per_round must be >= 1, got {frames_per_round}")
        self.subsampler = FrameSubsampler(every_n)
        self.device, self.frames_per_round, self.size = device, frames_per_round, size
        self._capture = _open_capture(device, f"camera {device!r}")
        self.fps = self.subsampler.kept_rate(self._capture.get(cv2.CAP_PROP_FPS) or None)
        self._index = 0  # frames read from the device so far, across rounds
        self._clock = (
            clock  # unix seconds: a restarted robot's stretches line up with its earlier ones
        )

    def rounds(self) -> None:
        return None

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        kept = 0
        while kept < self.frames_per_round:
            if not self._capture.grab():
                raise SourceError(
                    f"camera {self.device!r} stopped delivering frames after {self._index}"
                )
            grabbed_at = self._clock()
            index, self._index = self._index, self._index + 1
            if not self.subsampler.keep(index, None):
                continue
            ok, bgr = self._capture.retrieve()
            if not ok:
                raise SourceError(f"camera {self.device!r}: frame {index} could not be decoded")
            image = resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.size)
            yield SourceFrame(
                image,
                None,
                None,
                f"camera:{self.device}#{index}",
                f"camera:{self.device}@{_stretch_start(grabbed_at)}s",
            )
            kept += 1

    def close(self) -> None:
        self._capture.release()


# ---- MCAP recordings ------------------------------------------------------------------------------

IMAGE_SCHEMAS = ("foxglove.CompressedImage", "foxglove.RawImage")
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
_ROUND_CACHE_TOPICS = {"/camera/image": ("png", "jpeg"), "/camera/image_raw": ("raw",)}


@dataclass(frozen=True)
class _Recorded:
    """One image of a recording, located but not decoded."""

    file: Path
    ordinal: int  # position among the images this source reads from its file
    round: int | None  # a harvestnet.Frame's round
    seq: int | None  # a harvestnet.Frame's seq


@dataclass(frozen=True)
class _Decoded:
    image: np.ndarray
    truth: int | None
    t_ns: int
    track: str | None = None


class McapSource(Source):
    """Images recorded in MCAP: round caches (storage/round_cache.py: items with their
    /ground_truth), foxglove.CompressedImage / foxglove.RawImage channels in JSON encoding, and
    harvestnet.Frame messages as `harvestnet-tap record` writes them (their JSON form, checked
    against the bus schema). `path` is a file or a folder of *.mcap files (name order).

    topic None: a round cache's items (on either of its image topics), else each file's first
    image topic with a message. Rounds: chunks of frames_per_round images over all files when
    given; else by the Frames' `round` when every image is a harvestnet.Frame (in seq order);
    else one file per round. t_ns is the recorded stamp, and the track the one recorded with the
    frame (a round cache's /track, a Frame's track), if any."""

    def __init__(
        self,
        path: str | Path,
        topic: str | None = None,
        size: Size | None = None,
        frames_per_round: int | None = None,
    ):
        self.path, self.topic, self.size = Path(path), topic, size
        if frames_per_round is not None and frames_per_round < 1:
            raise ValueError(f"frames_per_round must be >= 1, got {frames_per_round}")
        if self.path.is_dir():
            files = sorted(p for p in self.path.iterdir() if p.is_file() and p.suffix == ".mcap")
            if not files:
                raise SourceError(f"{self.path} holds no .mcap files")
        elif self.path.is_file():
            files = [self.path]
        else:
            raise SourceError(f"no MCAP file or folder at {self.path}")
        self._round_caches: set[Path] = set()
        self._file_topic: dict[Path, str | None] = {}  # each other file's image topic, once found
        self.recorded_rounds: list[int] | None = (
            None  # the Frames' own round numbers, when rounds follow them
        )
        images: list[_Recorded] = []
        on_topic = f" on topic {topic}" if topic else ""
        for file in files:
            found = self._index(file)
            # An empty round cache is a round in which nothing was cached: an empty round, not an error.
            if not found and file not in self._round_caches:
                raise SourceError(f"{file} holds no images{on_topic}")
            images += found
        if not images:
            raise SourceError(f"{self.path} holds no images{on_topic}")
        if frames_per_round is not None:
            self._rounds = [
                images[i : i + frames_per_round] for i in range(0, len(images), frames_per_round)
            ]
        elif all(im.round is not None for im in images):
            by_round: dict[int, list[_Recorded]] = {}
            for im in images:
                by_round.setdefault(im.round, []).append(im)
            self._rounds = [sorted(by_round[k], key=lambda im: im.seq) for k in sorted(by_round)]
            self.recorded_rounds = sorted(by_round)
        else:
            self._rounds = [[im for im in images if im.file == file] for file in files]

    def rounds(self) -> int:
        return len(self._rounds)

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        wanted: dict[Path, list[int]] = {}
        for im in self._rounds[r]:
            wanted.setdefault(im.file, []).append(im.ordinal)
        for file, ordinals in wanted.items():  # an empty round cache's round wants nothing
            # A small reorder buffer: a round in seq order may differ a little from arrival order.
            pending: dict[int, _Decoded] = {}
            order = iter(ordinals)
            next_up = next(order)
            for ordinal, decoded in self._decode(file, set(ordinals)):
                pending[ordinal] = decoded
                while next_up in pending:
                    d = pending.pop(next_up)
                    yield SourceFrame(
                        resize(d.image, self.size), d.truth, d.t_ns, f"{file}#{next_up}", d.track
                    )
                    next_up = next(order, None)

    # A round cache is read through storage/round_cache.py: it knows which items were committed
    # (the decision is the item's commit marker) and joins each image with its /ground_truth.

    def _cache_items(self, file: Path) -> list[CachedItem]:
        try:
            items = read_round_cache(file)
        except (McapError, ValueError, KeyError, OSError) as exc:
            raise SourceError(f"cannot read round cache {file}: {exc}") from None
        if self.topic is None:
            return items
        if self.topic not in _ROUND_CACHE_TOPICS:
            raise SourceError(
                f"round cache {file} has no image topic {self.topic}; "
                f"it has {', '.join(_ROUND_CACHE_TOPICS)}"
            )
        return [item for item in items if item.image_format in _ROUND_CACHE_TOPICS[self.topic]]

    def _index(self, file: Path) -> list[_Recorded]:
        try:
            with open(file, "rb") as f:
                reader = make_reader(f)
                is_cache = any(m.name == ROUND_CACHE_METADATA for m in reader.iter_metadata())
                if is_cache:
                    self._round_caches.add(file)
                    return [
                        _Recorded(file, i, None, None) for i in range(len(self._cache_items(file)))
                    ]
                found = []
                for _channel, body in self._image_messages(file, reader):
                    is_frame = body.get("schema") == FRAME.name
                    found.append(
                        _Recorded(
                            file,
                            len(found),
                            body.get("round") if is_frame else None,
                            body.get("seq") if is_frame else None,
                        )
                    )
                return found
        except (McapError, OSError) as exc:
            raise SourceError(f"cannot read MCAP file {file}: {exc}") from None

    def _image_messages(self, file: Path, reader) -> Iterator[tuple[Any, dict]]:
        """(channel, JSON body) of the file's image messages on the chosen topic, in file order."""
        topic = self._file_topic.get(file, self.topic)
        seen: set[str] = set()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            is_image = schema is not None and schema.name in IMAGE_SCHEMAS
            if is_image:
                seen.add(channel.topic)
            if not is_image or (topic is not None and channel.topic != topic):
                continue
            if channel.message_encoding != "json":
                if topic is None:
                    continue  # the first image topic this source can read
                raise SourceError(
                    f"{file}: topic {topic} is {channel.message_encoding}-encoded; only JSON is read"
                )
            topic = channel.topic
            try:
                body = json.loads(message.data)
            except ValueError as exc:
                raise SourceError(f"{file}: a message on {topic} is not JSON: {exc}") from None
            yield channel, body
        if topic is not None and self.topic is not None and self.topic not in seen:
            raise SourceError(
                f"{file} has no image topic {self.topic}; image topics: {sorted(seen) or 'none'}"
            )
        self._file_topic[file] = topic

    def _decode(self, file: Path, ordinals: set[int]) -> Iterator[tuple[int, _Decoded]]:
        if file in self._round_caches:
            for ordinal, item in enumerate(self._cache_items(file)):
                if ordinal in ordinals:
                    yield (
                        ordinal,
                        _Decoded(_cached_image(item, file), item.truth, item.t_ns, item.track),
                    )
            return
        with open(file, "rb") as f:
            for ordinal, (channel, body) in enumerate(self._image_messages(file, make_reader(f))):
                if ordinal in ordinals:
                    try:
                        yield ordinal, _decode_recorded(body, channel)
                    except (MalformedMessage, ValueError, KeyError, TypeError) as exc:
                        raise SourceError(
                            f"{file}: image {ordinal} on {channel.topic} is unreadable: {exc}"
                        ) from None


def _cached_image(item: CachedItem, file: Path) -> np.ndarray:
    try:
        return decode_image(item.image, item.image_format, item.shape)
    except ValueError as exc:
        raise SourceError(
            f"round cache {file}: item {item.frame_id} is unreadable: {exc}"
        ) from None


def _stamp_ns(body: dict) -> int:
    stamp = body["timestamp"]
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"])


def _decode_recorded(body: dict, channel) -> _Decoded:
    data = base64.b64decode(body["data"], validate=True)
    if body.get("schema") == FRAME.name:
        return _decode_frame(body, data)
    if "encoding" in body:  # foxglove.RawImage
        return _Decoded(_raw_rgb(body, data), None, _stamp_ns(body))
    bgr = cv2.imdecode(
        np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR
    )  # foxglove.CompressedImage
    if bgr is None:
        raise ValueError(f"bytes are not a decodable {body.get('format')!r} image")
    return _Decoded(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, _stamp_ns(body))


def _raw_rgb(body: dict, data: bytes) -> np.ndarray:
    """A foxglove.RawImage's pixels as RGB; rows may be padded to `step` bytes."""
    width, height, step, encoding = body["width"], body["height"], body["step"], body["encoding"]
    if encoding not in _RAW_CHANNELS:
        raise ValueError(f"raw encoding {encoding!r}; readable: {', '.join(_RAW_CHANNELS)}")
    channels = _RAW_CHANNELS[encoding]
    rows = np.frombuffer(data, dtype=np.uint8)
    if rows.size < step * height or step < width * channels:
        raise ValueError(
            f"{rows.size} bytes do not hold {height} rows of step {step} ({width}x{height} {encoding})"
        )
    pixels = (
        rows[: step * height]
        .reshape(height, step)[:, : width * channels]
        .reshape(height, width, channels)
    )
    if encoding == "bgr8":
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    if encoding == "mono8":
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2RGB)
    return pixels.copy()


def _decode_frame(body: dict, image: bytes) -> _Decoded:
    """A harvestnet.Frame in tap record's JSON form (image under `data`, plus a foxglove timestamp),
    checked the way the bus checks it."""
    if body.get("v") != FRAME.version:
        raise ValueError(f"{FRAME.name} v{body.get('v')!r}; this build reads v{FRAME.version}")
    fields = {k: v for k, v in body.items() if k not in ("schema", "v", "data", "timestamp")}
    msg = decode(encode(FRAME, **fields, image=image), FRAME)
    return _Decoded(
        decode_image(msg["image"], msg["format"], tuple(msg["shape"])),
        msg["truth"],
        msg["t_ns"],
        msg.get("track"),
    )


# ---- configuration --------------------------------------------------------------------------------

PositiveInt = Annotated[int, Field(ge=1)]
SizeSpec = PositiveInt | tuple[PositiveInt, PositiveInt]
Share = Annotated[float, Field(ge=0, le=1)]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BuiltinSpec(_Spec):
    """The procedural scenario; its settings (seed, prevalence, drift) are the stage's own."""

    kind: Literal["builtin"] = "builtin"


class FolderSpec(_Spec):
    kind: Literal["folder"]
    root: Path  # the class-per-folder tree; relative paths are taken from base_dir
    split: str | None = None  # which split to replay (e.g. "stream"); None: the whole tree
    fractions: dict[str, Share] | None = (
        None  # the split, e.g. {bootstrap: .2, test: .2, stream: .6}
    )
    split_seed: int = (
        0  # the split's own seed, so the trainer's split agrees whatever the run's seed
    )
    targets: list[str | int] = Field(
        default_factory=list
    )  # class folder names ("00025") or indices
    prevalence: list[Share] | None = (
        None  # target share per round, cycled; None: the tree's own share
    )
    size: SizeSpec | None = 32  # None: as stored
    track_pattern: str = GTSRB_TRACK_PATTERN

    @model_validator(mode="after")
    def _consistent(self) -> FolderSpec:
        if (self.split is None) != (self.fractions is None):
            raise ValueError(
                "split and fractions go together: name the split to replay and the fractions"
            )
        if self.fractions is not None:
            _check_fractions(self.fractions)
            if self.split not in self.fractions:
                raise ValueError(
                    f"split {self.split!r} is not among the fractions {list(self.fractions)}"
                )
        if self.prevalence is not None and (not self.prevalence or not self.targets):
            raise ValueError("prevalence needs at least one share and the target classes")
        _compile_track_pattern(self.track_pattern)
        return self


class VideoSpec(_Spec):
    kind: Literal["video"]
    path: Path  # a file, a folder of clips (one per round) or of sub-folders (one per round)
    frames_per_round: PositiveInt | None = (
        None  # a single file only: cut it into rounds of this many
    )
    every_n: PositiveInt = 1
    every_s: Annotated[float, Field(gt=0)] | None = None
    size: SizeSpec | None = 32
    classes: list[str] | None = None
    truth_from: Literal["none", "parent"] = "none"

    @model_validator(mode="after")
    def _consistent(self) -> VideoSpec:
        if self.every_s is not None and self.every_n != 1:
            raise ValueError("give every_n or every_s, not both")
        if self.truth_from == "parent" and not self.classes:
            raise ValueError("truth_from 'parent' needs classes (the folder names, in index order)")
        return self


class CameraSpec(_Spec):
    kind: Literal["camera"]
    device: int | str = 0  # an OpenCV device index, or a device path / stream URL
    size: SizeSpec | None = 32
    every_n: PositiveInt = 1


class McapSpec(_Spec):
    kind: Literal["mcap"]
    path: Path  # a file or a folder of .mcap files
    topic: str | None = None  # None: a round cache's items, or the first image topic
    size: SizeSpec | None = 32
    frames_per_round: PositiveInt | None = None  # None: by the Frames' round, or one file per round


SourceSpec = Annotated[
    BuiltinSpec | FolderSpec | VideoSpec | CameraSpec | McapSpec, Field(discriminator="kind")
]
_SPEC = TypeAdapter(SourceSpec)


def parse_source_spec(data: Any) -> SourceSpec:
    """A SourceSpec from plain data (a topology's params); pydantic.ValidationError on bad input."""
    return _SPEC.validate_python(data)


def open_source(
    spec: SourceSpec | Mapping[str, Any],
    *,
    frames_per_round: int,
    rounds: int,
    seed: int,
    builtin: scenario.ScenarioConfig | None = None,
    base_dir: str | Path = ".",
) -> Source:
    """The Source a spec describes. frames_per_round and rounds are the run's (the topology's);
    a folder replay follows them, a camera takes frames_per_round, and video and MCAP sources
    have the rounds their files hold. Relative paths are taken from base_dir."""
    if not isinstance(spec, BaseModel):
        spec = parse_source_spec(spec)
    base = Path(base_dir)

    def at(path: Path) -> Path:
        path = path.expanduser()
        return path if path.is_absolute() else base / path

    if isinstance(spec, BuiltinSpec):
        if builtin is None:
            raise ValueError("a builtin source needs the scenario config (builtin=...)")
        return BuiltinSource(builtin)
    if isinstance(spec, FolderSpec):
        tree = ImageTree(at(spec.root), spec.track_pattern)
        entries = (
            tree.split(spec.fractions, spec.split_seed)[spec.split] if spec.split else tree.entries
        )
        if not entries:
            raise SourceError(f"split {spec.split!r} of {tree.root} holds no images")
        return ImageFolderSource(
            entries,
            frames_per_round,
            rounds,
            [tree.class_index(t) for t in spec.targets],
            spec.prevalence,
            seed,
            spec.size,
            classes=tree.classes,
        )
    if isinstance(spec, VideoSpec):
        return VideoSource(
            at(spec.path),
            spec.frames_per_round,
            spec.every_n,
            spec.every_s,
            spec.size,
            spec.classes,
            spec.truth_from,
        )
    if isinstance(spec, CameraSpec):
        return CameraSource(spec.device, frames_per_round, spec.size, spec.every_n)
    if isinstance(spec, McapSpec):
        return McapSource(at(spec.path), spec.topic, spec.size, spec.frames_per_round)
    raise TypeError(f"not a source spec: {spec!r}")
