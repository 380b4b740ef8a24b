"""The `mcap` kind: images recorded in MCAP — round caches (storage/round_cache.py), foxglove image
channels in JSON encoding, and harvestnet.Frame messages as `harvestnet-tap record` writes them.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from harvestnet.bus import records
from harvestnet.bus.codec import MalformedMessage, decode, encode
from harvestnet.bus.schemas import FRAME
from harvestnet.images import Size, decode_image, raw_to_rgb, resize
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.spec import PositiveInt, RunContext, SizeSpec, Spec
from harvestnet.storage.round_cache import METADATA_NAME as ROUND_CACHE_METADATA
from harvestnet.storage.round_cache import CachedItem, read_round_cache

IMAGE_SCHEMAS = ("foxglove.CompressedImage", "foxglove.RawImage")
_ROUND_CACHE_TOPICS = {"/camera/image": ("png", "jpeg"), "/camera/image_raw": ("raw",)}


class McapSpec(Spec):
    kind: Literal["mcap"]
    path: Path  # a file or a folder of .mcap files
    topic: str | None = None  # None: a round cache's items, or the first image topic
    size: SizeSpec | None = 32
    frames_per_round: PositiveInt | None = None  # None: by the Frames' round, or one file per round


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
        # the Frames' own round numbers, when rounds follow them
        self.recorded_rounds: list[int] | None = None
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

    @classmethod
    def from_spec(cls, spec: McapSpec, run: RunContext) -> McapSource:
        """The rounds its files hold (not the run's)."""
        return cls(run.at(spec.path), spec.topic, spec.size, spec.frames_per_round)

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
    if body.get("schema") == FRAME.name:
        return _decode_frame(body)
    data = base64.b64decode(body["data"], validate=True)
    if "encoding" in body:  # foxglove.RawImage
        return _Decoded(_raw_rgb(body, data), None, _stamp_ns(body))
    # foxglove.CompressedImage
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"bytes are not a decodable {body.get('format')!r} image")
    return _Decoded(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), None, _stamp_ns(body))


def _raw_rgb(body: dict, data: bytes) -> np.ndarray:
    """A foxglove.RawImage's pixels as RGB (ROS 2's encodings; rows may be padded to `step`)."""
    return raw_to_rgb(data, body["width"], body["height"], body["step"], body["encoding"])


def _decode_frame(body: dict) -> _Decoded:
    """A harvestnet.Frame in the recorded form (bus/records.py), checked the way the bus checks it."""
    _, fields = records.message_of(body)
    msg = decode(encode(FRAME, **fields), FRAME)
    return _Decoded(
        decode_image(msg["image"], msg["format"], tuple(msg["shape"])),
        msg["truth"],
        msg["t_ns"],
        msg.get("track"),
    )
