"""What every source kind shares at run time: the `Source` a frame_source stage plays, the
`SourceFrame` it hands over, `SourceError` for input a source cannot use; frames are resized with
harvestnet/images.py's `resize`. A kind is a `Source` subclass whose `from_spec` builds it from its configuration
(harvestnet/sources/spec.py); harvestnet/sources/__init__.py lists the kinds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import astuple, dataclass
from pathlib import Path
from types import MappingProxyType

import cv2
import numpy as np

from harvestnet.images import Encoded, decode_image
from harvestnet.sources.spec import RunContext, Spec


class SourceError(ValueError):
    """Input a source cannot use: a missing or empty folder, an unreadable file, an unknown class."""


@dataclass(frozen=True)
class SourceFrame:
    # (H, W, 3) uint8 RGB, already resized; None where the frame comes only `encoded`
    pixels: np.ndarray | None
    truth: int | None  # class index when the source knows it (replayed labelled data)
    t_ns: int | None  # media time within its clip/recording, when known
    ref: str  # where it came from: a path, or "path#frame_index"
    # the physical object / stretch of clip it shows (GTSRB track, VIDEO_TRACK_S of a video)
    track: str | None
    captured_ns: int | None = None  # a live camera's: unix time (ns) at capture
    # The image as it came, when the source has it encoded at the frame's size: a stage that
    # sends that format passes the bytes on, neither decoding nor encoding the frame.
    encoded: Encoded | None = None

    def __post_init__(self):
        if self.pixels is None and self.encoded is None:
            raise ValueError("a frame needs its pixels or its encoded image")

    @property
    def image(self) -> np.ndarray:
        """The pixels, decoded from `encoded` where the source gave only that."""
        if self.pixels is None:  # decoded once: a frozen dataclass's own cache
            object.__setattr__(self, "pixels", decode_image(*astuple(self.encoded)))
        return self.pixels

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.pixels.shape) if self.pixels is not None else self.encoded.shape


class Source(ABC):
    classes: tuple[str, ...] | None = None  # names of the truth indices, when known
    fps: float | None = None  # the rate at which its frames play in real time; None: no such rate
    # what it counted on its own (frames it could not decode and skipped), for the stage's heartbeat
    counters: Mapping[str, int] = MappingProxyType({})

    @classmethod
    @abstractmethod
    def from_spec(cls, spec: Spec, run: RunContext) -> Source:
        """The source `spec` (this kind's Spec) describes, for the run."""

    @abstractmethod
    def rounds(self) -> int | None:
        """How many rounds it can supply; None: unbounded (a camera)."""

    @abstractmethod
    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        """Round r's frames in order; the same every time for the same configuration and seed."""

    def interrupt(self) -> None:  # noqa: B027 (a source that never waits long has nothing to do)
        """The stage is stopping: a round_frames waiting for a live frame ends soon after (without
        its frame). Called from any thread, a signal handler included, so it only sets a flag."""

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


def read_rgb(path: Path) -> np.ndarray:
    """An image file as RGB uint8; grey images (ORL's PGM) get their one channel replicated."""
    # IMREAD_COLOR replicates grey into three channels
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SourceError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
