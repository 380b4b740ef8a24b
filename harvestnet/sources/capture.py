"""What the video and camera kinds share, both being read through cv2.VideoCapture: opening a
capture, a grabbed frame's media time, `FrameSubsampler` (which frames to keep), and the
`VIDEO_TRACK_S` stretch of time a kept frame's track names.
"""

from __future__ import annotations

import math

import cv2

from harvestnet.sources.base import SourceError

# A video's frames a few seconds apart are near-copies, minutes apart they are other scenes: each
# VIDEO_TRACK_S stretch of a clip (of a camera's wall-clock time) is one track, so a long recording
# still splits into many.
VIDEO_TRACK_S = 10
# the files the video kind plays and a class-per-folder tree indexes as clips
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


def stretch_start(seconds: float) -> int:
    """The start, in whole seconds, of the VIDEO_TRACK_S stretch that `seconds` falls in."""
    return int(seconds // VIDEO_TRACK_S * VIDEO_TRACK_S)


def open_capture(what: str | int, describe: str) -> cv2.VideoCapture:
    """An opened capture of a file, device index or URL; SourceError "cannot open <describe>"."""
    capture = cv2.VideoCapture(what)
    if not capture.isOpened():
        capture.release()
        raise SourceError(f"cannot open {describe}")
    return capture


def capture_fps(capture: cv2.VideoCapture) -> float | None:
    """The rate the capture reports; None where it reports none (0)."""
    return capture.get(cv2.CAP_PROP_FPS) or None


def media_time_ns(
    capture: cv2.VideoCapture, index: int, fps: float | None, last_ns: int | None
) -> int | None:
    """The grabbed frame's media time: the container's timestamp, or index / fps where the backend
    reports none that advances (some return 0 throughout)."""
    t_ns = round(capture.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
    if (index == 0 and t_ns >= 0) or (last_ns is not None and t_ns > last_ns):
        return t_ns
    return round(index * 1e9 / fps) if fps else None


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
