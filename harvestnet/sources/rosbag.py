"""The `rosbag` kind: camera images recorded in ROS 2 bags (rosbag2, MCAP or SQLite storage),
read with the `rosbags` library — one bag, or a folder of bags played one per round.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from statistics import median
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, model_validator

from harvestnet import ros2
from harvestnet.images import Size
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.capture import FrameSubsampler, stretch_start
from harvestnet.sources.spec import PositiveInt, RunContext, SizeSpec, Spec, resolve

if TYPE_CHECKING:
    from rosbags.rosbag2 import Reader

BAG_METADATA = "metadata.yaml"  # what makes a folder one rosbag2 bag
BAG_FILES = (".mcap", ".db3")  # a bag's storage files, each readable on its own


class RosbagSpec(Spec):
    kind: Literal["rosbag"]
    path: Path  # a bag (its folder, or one .mcap/.db3 file), or a folder of bags (one round each)
    topic: str | None = None  # None: the bag's image topic, when it holds only one
    size: SizeSpec | None = 32
    frames_per_round: PositiveInt | None = None  # None: one bag per round
    every_n: PositiveInt = 1
    every_s: Annotated[float, Field(gt=0)] | None = None

    @property
    def gives_truth(self) -> bool:
        return False

    @model_validator(mode="after")
    def _consistent(self) -> RosbagSpec:
        FrameSubsampler(self.every_n, self.every_s)  # every_n or every_s, not both
        return self

    def check(self, base_dir: Path) -> None:
        """The bags are there and hold the topic, an image topic (their messages are not read)."""
        for bag in find_bags(resolve(self.path, base_dir)):
            with _open(bag) as reader:
                _image_topic(bag, reader, self.topic)


@dataclass(frozen=True)
class _Kept:
    """One kept image of a bag, located by its position among the topic's messages."""

    bag: Path
    ordinal: int
    log_ns: int


def find_bags(path: Path) -> list[Path]:
    """The bags at `path`: itself when it is one, else the bags in it (name order)."""
    if _is_bag(path):
        return [path]
    if not path.exists():
        raise SourceError(f"no ROS 2 bag or folder of bags at {path}")
    if not path.is_dir():
        raise SourceError(
            f"{path} is not a ROS 2 bag ({BAG_METADATA} folder, {' or '.join(BAG_FILES)})"
        )
    bags = sorted(p for p in path.iterdir() if _is_bag(p))
    if not bags:
        raise SourceError(
            f"{path} holds no ROS 2 bags (folders with a {BAG_METADATA}, or {' '.join(BAG_FILES)} files)"
        )
    return bags


def _is_bag(path: Path) -> bool:
    return (path / BAG_METADATA).is_file() or (path.is_file() and path.suffix in BAG_FILES)


class RosbagSource(Source):
    """The images of one topic of ROS 2 bags, sensor_msgs/msg/Image (the raw encodings of
    harvestnet/images.py, Bayer included) or sensor_msgs/msg/CompressedImage (jpeg, png). Rounds:
    one bag each, or chunks of frames_per_round kept images over all bags. A frame keeps its
    header stamp (the bag's log time where the camera left it 0); its track is its bag and the
    VIDEO_TRACK_S window of that stamp. A message that does not decode is counted (`undecodable`)
    and skipped; a topic that is not there, or holds an encoding no reader here knows, is refused
    when the source opens."""

    def __init__(
        self,
        path: str | Path,
        topic: str | None = None,
        size: Size | None = None,
        frames_per_round: int | None = None,
        every_n: int = 1,
        every_s: float | None = None,
    ):
        self.path, self.size = Path(path), size
        self.counters: Counter = Counter()
        self._topics: dict[Path, tuple[str, str]] = {}  # bag -> (its image topic, the type)
        kept: list[_Kept] = []
        bags = find_bags(self.path)
        for bag in bags:
            found = self._index(bag, topic, FrameSubsampler(every_n, every_s))
            if not found:
                raise SourceError(f"{bag}: topic {self._topics[bag][0]} holds no messages")
            kept += found
        if frames_per_round is None:
            self._rounds = [[k for k in kept if k.bag == bag] for bag in bags]
        else:
            self._rounds = [
                kept[i : i + frames_per_round] for i in range(0, len(kept), frames_per_round)
            ]
        gaps = [b.log_ns - a.log_ns for a, b in zip(kept, kept[1:]) if a.bag == b.bag]
        self.fps = 1e9 / median(gaps) if gaps and median(gaps) > 0 else None

    @classmethod
    def from_spec(cls, spec: RosbagSpec, run: RunContext) -> RosbagSource:
        """The rounds its bags hold (not the run's)."""
        return cls(
            run.at(spec.path),
            spec.topic,
            spec.size,
            spec.frames_per_round,
            spec.every_n,
            spec.every_s,
        )

    def rounds(self) -> int:
        return len(self._rounds)

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        wanted: dict[Path, set[int]] = {}
        for k in self._rounds[r]:
            wanted.setdefault(k.bag, set()).add(k.ordinal)
        for bag, ordinals in wanted.items():
            topic, msgtype = self._topics[bag]
            with _open(bag) as reader:
                for ordinal, (_, log_ns, raw) in enumerate(reader.messages(_on(reader, topic))):
                    if ordinal not in ordinals:
                        continue
                    try:
                        msg = ros2.deserialize(raw, msgtype)
                        pixels, encoded = ros2.frame_image(msg, msgtype, self.size)
                    except ValueError:
                        self.counters["undecodable"] += 1
                        continue
                    t_ns = ros2.stamp_ns(msg) or log_ns
                    yield SourceFrame(
                        pixels,
                        None,
                        t_ns,
                        f"{bag}#{ordinal}",
                        f"{bag.name}@{stretch_start(t_ns / 1e9)}s",
                        captured_ns=t_ns,
                        encoded=encoded,
                    )

    def _index(self, bag: Path, topic: str | None, subsampler: FrameSubsampler) -> list[_Kept]:
        """The bag's kept images; the topic (and its type) checked and noted in self._topics."""
        with _open(bag) as reader:
            chosen, msgtype = self._topics[bag] = _image_topic(bag, reader, topic)
            kept = []
            for ordinal, (_, log_ns, raw) in enumerate(reader.messages(_on(reader, chosen))):
                if ordinal == 0:
                    try:  # an encoding nothing here reads is the topic's, not one frame's
                        ros2.check_image(ros2.deserialize(raw, msgtype), msgtype)
                    except ValueError as exc:
                        raise SourceError(f"{bag}: topic {chosen}: {exc}") from None
                if subsampler.keep(ordinal, log_ns):
                    kept.append(_Kept(bag, ordinal, log_ns))
            return kept


def _image_topic(bag: Path, reader: Reader, topic: str | None) -> tuple[str, str]:
    """(topic, its type): the one asked for, or the bag's only image topic; SourceError naming the
    bag's image topics otherwise."""
    images = {c.topic: c.msgtype for c in reader.connections if c.msgtype in ros2.IMAGE_TYPES}
    listed = ", ".join(f"{t} ({images[t]})" for t in sorted(images)) or "none"
    if topic is None:
        if len(images) != 1:
            raise SourceError(f"{bag}: set the source's topic; the bag's image topics: {listed}")
        topic = next(iter(images))
    elif topic not in images:
        others = {c.topic: c.msgtype for c in reader.connections}
        what = f" is {others[topic]}, not an image" if topic in others else " is not there"
        raise SourceError(f"{bag}: topic {topic}{what}; the bag's image topics: {listed}")
    return topic, images[topic]


@contextmanager
def _open(bag: Path) -> Iterator[Reader]:
    from rosbags.rosbag2 import Reader  # at the first bag read: checking a topology needs none

    try:
        reader = Reader(bag)
        reader.open()
    except Exception as exc:  # rosbags' errors for a bag it cannot read have no common base
        raise SourceError(f"cannot read ROS 2 bag {bag}: {type(exc).__name__}: {exc}") from None
    try:
        yield reader
    finally:
        reader.close()


def _on(reader: Reader, topic: str) -> list:
    return [c for c in reader.connections if c.topic == topic]
