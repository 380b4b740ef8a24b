"""The `video` kind: frames of video files decoded by OpenCV — one file (one round, or cut into
rounds), a folder of clips (one per round) or a folder of sub-folders (one per round). What makes a
file a usable video (its extension, that OpenCV can open it) is checked here, once.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Annotated, Literal

import cv2
import numpy as np
from pydantic import Field, model_validator

from harvestnet.images import Size, resize
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.capture import (
    VIDEO_EXTENSIONS,
    FrameSubsampler,
    capture_fps,
    media_time_ns,
    open_capture,
    stretch_start,
)
from harvestnet.sources.spec import PositiveInt, RunContext, SizeSpec, Spec


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def _no_videos(where: str) -> SourceError:
    return SourceError(f"{where} holds no video files ({' '.join(VIDEO_EXTENSIONS)})")


def _open_video(path: Path) -> cv2.VideoCapture:
    return open_capture(
        str(path), f"video {path} (not a video, or a codec this OpenCV build lacks)"
    )


def check_truth_from(truth_from: str, classes: Sequence[str] | None) -> None:
    """Where truth comes from: "none", or "parent" (a clip's folder name, among `classes`)."""
    if truth_from not in ("none", "parent"):
        raise ValueError(f"truth_from must be 'none' or 'parent', got {truth_from!r}")
    if truth_from == "parent" and not classes:
        raise ValueError("truth_from 'parent' needs classes (the folder names, in index order)")


class VideoSpec(Spec):
    kind: Literal["video"]
    path: Path  # a file, a folder of clips (one per round) or of sub-folders (one per round)
    # a single file only: cut it into rounds of this many
    frames_per_round: PositiveInt | None = None
    every_n: PositiveInt = 1
    every_s: Annotated[float, Field(gt=0)] | None = None
    size: SizeSpec | None = 32
    classes: list[str] | None = None
    truth_from: Literal["none", "parent"] = "none"

    @property
    def gives_truth(self) -> bool:
        return self.truth_from != "none"

    @model_validator(mode="after")
    def _consistent(self) -> VideoSpec:
        FrameSubsampler(self.every_n, self.every_s)  # every_n or every_s, not both
        check_truth_from(self.truth_from, self.classes)
        return self


def _clip_frames(
    path: Path, subsampler: FrameSubsampler, *, skip: int = 0, pixels: bool = True
) -> Iterator[tuple[int, int | None, np.ndarray | None]]:
    """(frame index, media time, BGR image) of a clip's kept frames after the first `skip` kept
    ones. Skipped and dropped frames are only grabbed, not converted; pixels=False grabs all."""
    capture = _open_video(path)
    fps = capture_fps(capture)
    try:
        index, kept, last_ns = 0, 0, None
        while capture.grab():
            t_ns = last_ns = media_time_ns(capture, index, fps, last_ns)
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
    clips = [p for p in children if _is_video(p)]
    if folders and clips:
        raise SourceError(
            f"{path} holds both clips and sub-folders; expected one or the other "
            "(sub-folders: one per round; clips: one per round)"
        )
    if clips:
        return [[clip] for clip in clips]
    if not folders:
        raise _no_videos(str(path))
    rounds = []
    for folder in folders:
        found = sorted(p for p in folder.iterdir() if _is_video(p))
        if not found:
            raise _no_videos(f"round folder {folder}")
        rounds.append(found)
    return rounds


def _video_track(clip: Path, t_ns: int | None) -> str:
    if t_ns is None:  # a clip with no media time: one track
        return str(clip)
    return f"{clip}@{stretch_start(t_ns / 1e9)}s"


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
        check_truth_from(truth_from, classes)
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
            capture = _open_video(clip)
            rates.append(capture_fps(capture))
            capture.release()
        # the first clip's: a folder of one camera's clips shares one rate
        self.native_fps = rates[0]
        self.fps = subsampler.kept_rate(self.native_fps)
        # a chunked file's reader, where round r+1 starts
        self._resume: tuple[int, Iterator] | None = None

    @classmethod
    def from_spec(cls, spec: VideoSpec, run: RunContext) -> VideoSource:
        """The rounds its files hold (not the run's)."""
        return cls(
            run.at(spec.path),
            spec.frames_per_round,
            spec.every_n,
            spec.every_s,
            spec.size,
            spec.classes,
            spec.truth_from,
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
                # continue where round r-1 stopped instead of grabbing again
                frames = self._resume[1]
            else:
                frames = _clip_frames(
                    span.clip, FrameSubsampler(self.every_n, self.every_s), skip=span.skip
                )
            self._resume = None
            for index, t_ns, bgr in islice(frames, span.take):
                # in place: the decoded frame is ours, and a fresh 2.7 MB array a 720p frame cost
                # twice the conversion itself (1.0 vs 2.5 ms, measured on 2 loaded cores)
                image = resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr), self.size)
                yield SourceFrame(
                    image,
                    self._truth[span.clip],
                    t_ns,
                    f"{span.clip}#{index}",
                    _video_track(span.clip, t_ns),
                )
            if span.take is not None:
                self._resume = (r + 1, frames)
