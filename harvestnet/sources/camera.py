"""The `camera` kind: a live camera (an OpenCV device index, a device path or a stream URL; a video
file works too), read in rounds of frames_per_round kept frames that never run out.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Literal

import cv2

from harvestnet.images import Size, resize
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.capture import FrameSubsampler, capture_fps, open_capture, stretch_start
from harvestnet.sources.spec import PositiveInt, RunContext, SizeSpec, Spec


class CameraSpec(Spec):
    kind: Literal["camera"]
    device: int | str = 0  # an OpenCV device index, or a device path / stream URL
    size: SizeSpec | None = 32
    every_n: PositiveInt = 1

    @property
    def gives_truth(self) -> bool:
        return False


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
        self._capture = open_capture(device, f"camera {device!r}")
        self.fps = self.subsampler.kept_rate(capture_fps(self._capture))
        self._index = 0  # frames read from the device so far, across rounds
        # unix seconds: a restarted robot's stretches line up with its earlier ones
        self._clock = clock

    @classmethod
    def from_spec(cls, spec: CameraSpec, run: RunContext) -> CameraSource:
        """Rounds of the run's frames_per_round."""
        return cls(spec.device, run.frames_per_round, spec.size, spec.every_n)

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
            grabbed_at = self._clock()  # at capture, before the frame is decoded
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
                f"camera:{self.device}@{stretch_start(grabbed_at)}s",
                captured_ns=round(grabbed_at * 1e9),
            )
            kept += 1

    def close(self) -> None:
        self._capture.release()
