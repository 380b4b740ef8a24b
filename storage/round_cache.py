"""The robot's per-round cache: one MCAP file per (sampler, round), readable by MCAP tools and Foxglove.

Each cached item is a run of JSON messages: the image ("/camera/image" as foxglove.CompressedImage,
or "/camera/image_raw" as foxglove.RawImage, written as a recording writes a frame), "/prediction"
(its confidences as `conf`, numbers, as in a recording), "/ground_truth" (only when the truth is
known), "/track" (only when the source named the frame's track) and "/decision". The decision
comes last and is the item's commit marker: after a crash an item counts only if its decision was
written whole.

A round lives in two files (their names, and the files beside them, are in storage/layout.py):

- While it is open, its journal ``round-NNNNN.mcap.part``: unchunked MCAP records, each item appended
  whole and handed to the OS at once (no user-space buffer), so a kill -9 loses nothing written; a
  power loss loses at most what was not yet synced. An eviction (a priority-queue sampler displacing
  a frame cached earlier in the round) is appended as a record of its own on "/evicted"
  {frame_id, by}, also a commit. It may name a frame not written yet (frames and decisions travel
  separately); that frame is then never written. A refused item (over a budget, or unencodable) is
  noted on "/refused" {frame_id, why}, so a resumed writer still counts it as dealt with.
- When it closes, the cache ``round-NNNNN.mcap``, made by compaction: only the items not evicted, in
  seq order, chunked (zstd) and indexed so Foxglove and the mcap CLI can seek in it. It is written
  as ``round-NNNNN.mcap.compacting``, fsynced, renamed into place, the folder fsynced, and only then
  is the journal removed: a crash at any point leaves the journal, the finished cache, or both (the
  journal is then stale).

After a crash, ``RoundCacheWriter.resume`` cuts the journal back to its last commit and appends to it
again; ``recover_partial`` closes it as it is. Either applies the journal's evictions.

Budgets: ``max_items`` bounds the live (not evicted) items; ``max_bytes`` bounds the final file, each
item counted at its uncompressed size plus its index entries so the compressed file stays under it.
An item over either is refused: none of it is written, only a note that it was refused. A write that
fails (disk full, file size limit, I/O error) cuts the journal back to where it was and raises
OSError: the journal stays a run of whole items, and later writes may succeed.
"""

from __future__ import annotations

import base64
import bisect
import errno
import io
import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from zstandard import ZstdError

from harvestnet.bus.records import (
    COMPRESSED_IMAGE,
    FLOAT_ARRAY,
    FOXGLOVE_IMAGES,
    RAW_IMAGE,
    foxglove_image,
)
from harvestnet.storage.layout import (
    cache_of_journal,
    compacting_path,
    journal_path,
    round_cache_path,
)

METADATA_NAME = "harvestnet.round"
# The final file's layout. zstd takes about a quarter off base64 images (its entropy coder undoes
# base64's 8-bits-for-6); see docs/design.md for the measured cost.
CHUNK_SIZE = 1024 * 1024
COMPRESSION = CompressionType.ZSTD

# topic -> (schema name, JSON schema); the images in Foxglove's JSON form (bus/records.py).
_CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/camera/image": (COMPRESSED_IMAGE, FOXGLOVE_IMAGES[COMPRESSED_IMAGE]),
    "/camera/image_raw": (RAW_IMAGE, FOXGLOVE_IMAGES[RAW_IMAGE]),
    "/prediction": (
        "harvestnet.Prediction",
        {
            "frame_id": {"type": "string"},
            "seq": {"type": "integer"},
            "label": {"type": "integer"},
            "conf": FLOAT_ARRAY,
            "model_version": {"type": "integer"},
        },
    ),
    "/ground_truth": (
        "harvestnet.GroundTruth",
        {
            "frame_id": {"type": "string"},
            "label": {"type": "integer"},
        },
    ),
    "/track": (
        "harvestnet.Track",
        {
            "frame_id": {"type": "string"},
            "track": {"type": "string"},
        },
    ),
    "/decision": (
        "harvestnet.Decision",
        {
            "frame_id": {"type": "string"},
            "seq": {"type": "integer"},
            "cached": {"type": "boolean"},
            "score": {"type": "number"},
            "threshold": {"type": "number"},
            "params_version": {"type": "integer"},
            "policy": {"type": "string"},
        },
    ),
}
# Journal only: registered with the round's first eviction (refusal), never copied into the final file.
_EVICTED = "/evicted"
_EVICTION = ("harvestnet.Eviction", {"frame_id": {"type": "string"}, "by": {"type": "string"}})
_REFUSED = "/refused"
_REFUSAL = ("harvestnet.Refusal", {"frame_id": {"type": "string"}, "why": {"type": "string"}})
_IMAGE_TOPIC = {COMPRESSED_IMAGE: "/camera/image", RAW_IMAGE: "/camera/image_raw"}
_IMAGE_TOPICS = tuple(_IMAGE_TOPIC.values())
# a Prediction's confidences, by the bus's name for them (recordings write that name too)
CONF_FIELD = "conf"

# Keys of the prediction/decision messages that the writer fills in from the item itself.
_PREDICTION_OWN = ("frame_id", "seq")
_DECISION_OWN = ("frame_id", "seq", "cached")

# Opcode (1) + record length (8) + channel id (2) + sequence (4) + log time (8) + publish time (8).
_MESSAGE_OVERHEAD = 31
# What the final file adds beyond its records, for the max_bytes bound: per message an index entry
# (log time + offset); per chunk its record header, a message index per channel and its index entry
# in the summary (about 290 bytes with all six channels, plus statistics per channel; rounded up).
_INDEX_ENTRY = 16
_CHUNK_OVERHEAD = 512


@dataclass(frozen=True)
class CachedItem:
    frame_id: str  # unique within a round: the key joining an item's messages
    seq: int
    t_ns: int
    image: bytes
    image_format: str  # "png", "jpeg" or "raw" (RGB8)
    shape: tuple[int, int, int] | None  # required for raw; compressed images read back with None
    truth: int | None
    prediction: dict  # label, confidences, model_version (frame_id and seq come from the item)
    decision: dict  # score, threshold, params_version, policy (frame_id, seq, cached likewise)
    # the physical object / stretch of clip it shows, when the source knows
    track: str | None = None


class Added(StrEnum):
    """What add() did with an item."""

    WRITTEN = "written"
    ALREADY_EVICTED = "already_evicted"  # its eviction came before its frame: it is not needed
    OVER_MAX_ITEMS = "over_max_items"
    OVER_MAX_BYTES = "over_max_bytes"


@dataclass(frozen=True)
class _Live:
    """What the writer keeps of a written, not evicted item: enough for the budgets and the report."""

    seq: int
    size: int  # bytes of its message records
    messages: int
    truth: int | None


class RoundCacheWriter:
    """Writes one round's cache: a journal while it is open, compacted into the final file on close().

    Not thread-safe; one writer per round file (a second one for the same round is refused).
    """

    def __init__(
        self,
        directory: Path,
        *,
        robot: str,
        sampler: str,
        round_index: int,
        max_items: int | None = None,
        max_bytes: int | None = None,
    ):
        final = round_cache_path(directory, sampler, round_index)
        if final.exists():
            raise FileExistsError(f"round cache {final} is already closed")
        final.parent.mkdir(parents=True, exist_ok=True)
        _fsync_dir(final.parent.parent)  # so a new sampler folder survives a power loss
        meta = {"robot": robot, "sampler": sampler, "round": str(round_index)}
        # Exclusive create: an existing journal holds a crashed writer's items; resume it, never truncate it.
        journal = _Journal.create(journal_path(final), meta)
        self._setup(final, journal, meta, _JournalScan(meta=meta), max_items, max_bytes)

    @classmethod
    def resume(
        cls, part: Path, *, max_items: int | None = None, max_bytes: int | None = None
    ) -> RoundCacheWriter:
        """Reopens a crashed writer's journal: its complete items and evictions stand, and the cut
        tail (a half-written item, or garbage after a power loss) is removed before appending.

        Raises ValueError when the journal ends before its metadata (it holds no items) and
        FileExistsError when the round's final file exists (the journal is a leftover).
        """
        part = Path(part)
        final = cache_of_journal(part)
        if final.exists():
            raise FileExistsError(
                f"round cache {final} is already closed; {part.name} is left over"
            )
        compacting_path(final).unlink(missing_ok=True)  # a compaction the crash cut short
        scan = _scan_journal(part)
        writer = cls.__new__(cls)
        writer._setup(final, _Journal.reopen(part, scan), scan.meta, scan, max_items, max_bytes)
        return writer

    def _setup(
        self,
        final: Path,
        journal: _Journal,
        meta: dict[str, str],
        scan: _JournalScan,
        max_items: int | None,
        max_bytes: int | None,
    ) -> None:
        self._final = final
        self._journal = journal
        self._meta = meta
        self._max_items = max_items
        self._max_bytes = max_bytes
        self._written = {found.item.frame_id for found in scan.items}  # live or evicted since
        self._evicted: dict[str, str] = dict(
            scan.evicted
        )  # frame id -> the frame that displaced it
        self._refused: set[str] = set(
            scan.refused
        )  # arrived but not written: over budget or a failed write
        self._live = {
            f.item.frame_id: _Live(f.item.seq, f.size, len(f.messages), f.item.truth)
            for f in scan.items
            if f.item.frame_id not in self._evicted
        }
        self._empty_final = _empty_final_size(meta)
        self._closed = False

    # ---- what the stage reads ----
    @property
    def round_index(self) -> int:
        return int(self._meta["round"])

    @property
    def robot(self) -> str:
        return self._meta["robot"]

    @property
    def count(self) -> int:
        """Items in the cache now: written and not evicted."""
        return len(self._live)

    @property
    def evicted_count(self) -> int:
        return len(self._evicted)

    @property
    def arrived(self) -> int:
        """Cached frames this round has dealt with: written (evicted since or not), refused, or made
        unnecessary by an eviction that came first. A resumed writer counts what its journal proves."""
        return len(self._written | self._evicted.keys() | self._refused)

    def dealt_with(self, frame_id: str) -> bool:
        """Whether a cached frame counts in `arrived`."""
        return frame_id in self._written or frame_id in self._evicted or frame_id in self._refused

    def evicted(self, frame_id: str) -> bool:
        return frame_id in self._evicted

    @property
    def truths(self) -> list[int | None]:
        return [live.truth for live in self._live.values()]

    @property
    def bytes_written(self) -> int:
        """Size of the journal so far."""
        return self._journal.end

    @property
    def final_size_bound(self) -> int:
        """The most the final file can take if the round closed now; max_bytes applies to this."""
        return self._bound(0, 0)

    # ---- writing ----
    def add(self, item: CachedItem) -> Added:
        """Appends an item to the journal unless its eviction came first or a budget refuses it.

        Raises ValueError for an item already seen (or one that cannot be encoded) and OSError when
        the write fails; the journal is then as it was before the call.
        """
        self._check_open()
        if item.frame_id in self._written or item.frame_id in self._refused:
            raise ValueError(f"frame {item.frame_id!r} is already in this round's cache")
        if item.frame_id in self._evicted:
            return Added.ALREADY_EVICTED
        try:
            messages = _item_messages(item)  # encode first: a bad item leaves the file untouched
        except ValueError:
            self._refuse(item.frame_id, "unwritable")
            raise
        data = _message_records(self._journal.channel_ids, item.t_ns, messages)
        if self._max_items is not None and len(self._live) + 1 > self._max_items:
            self._refuse(item.frame_id, Added.OVER_MAX_ITEMS.value)
            return Added.OVER_MAX_ITEMS
        if self._max_bytes is not None and self._bound(len(data), len(messages)) > self._max_bytes:
            self._refuse(item.frame_id, Added.OVER_MAX_BYTES.value)
            return Added.OVER_MAX_BYTES
        try:
            self._journal.append(data)
        except OSError:
            self._refused.add(item.frame_id)
            raise
        self._written.add(item.frame_id)
        self._live[item.frame_id] = _Live(item.seq, len(data), len(messages), item.truth)
        return Added.WRITTEN

    def refuse(self, frame_id: str, why: str) -> None:
        """Counts a cached frame as dealt with though it is not written (the writer lost it before
        it came to be written): noted on "/refused", so a resumed writer counts it too."""
        self._check_open()
        if frame_id not in self._written and frame_id not in self._refused:
            self._refuse(frame_id, why)

    def _refuse(self, frame_id: str, why: str) -> None:
        self._refused.add(frame_id)
        try:
            self._journal.append_refusal(frame_id, why)
        except OSError:
            pass  # it still holds for this run; only a restart would count the item as not yet dealt with

    def evict(self, frame_id: str, by: str) -> bool:
        """Takes a frame out of the round's cache, whether it is written yet or not. True if it was.

        Raises OSError when the eviction record cannot be written: the eviction still holds for
        this writer (close() leaves the frame out) but a crash before then would bring it back.
        """
        self._check_open()
        if frame_id in self._evicted:
            return False
        self._evicted[frame_id] = by
        removed = self._live.pop(frame_id, None) is not None
        self._journal.append_eviction(frame_id, by)
        return removed

    def close(self) -> Path:
        """Compacts the journal into the round's final file and removes the journal.

        On OSError (no room for the final file, say) nothing changed: the journal is intact and
        still open, and close() may be called again.
        """
        self._check_open()
        on_disk = {found.item.frame_id: found for found in _scan_journal(self._journal.path).items}
        # The journal holds every live item unless the disk lost what it had acknowledged; then
        # the cache holds what can still be read, and says so by its count.
        survivors = sorted(
            (on_disk[fid] for fid in self._live if fid in on_disk),
            key=lambda f: (f.item.seq, f.item.frame_id),
        )
        self._live = {fid: live for fid, live in self._live.items() if fid in on_disk}
        _compact(self._final, self._meta, survivors)
        # the round's file is on disk, synced: the journal is only a leftover now
        self._closed = True
        self._journal.close()
        try:
            self._journal.path.unlink(missing_ok=True)
            _fsync_dir(self._final.parent)
        except OSError:
            pass  # a journal left next to its finished cache is removed when a writer next starts
        return self._final

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"round cache {self._final} is closed")

    def _bound(self, extra_bytes: int, extra_messages: int) -> int:
        data = sum(live.size for live in self._live.values()) + extra_bytes
        messages = sum(live.messages for live in self._live.values()) + extra_messages
        chunks = 1 + data // CHUNK_SIZE  # a chunk closes once it passes CHUNK_SIZE
        return self._empty_final + data + _INDEX_ENTRY * messages + _CHUNK_OVERHEAD * chunks


def read_round_cache(path: Path) -> list[CachedItem]:
    """Items of a closed round cache in file order (seq order for a compacted one).

    Raises McapError for a truncated file (a journal: use recover_partial or RoundCacheWriter.resume)
    and ValueError when a CRC does not match or a chunk does not decompress.
    """
    with open(path, "rb") as f:
        try:
            scan = _scan(f, tolerate_truncation=False)
        except ZstdError as exc:
            raise ValueError(
                f"{path}: a chunk does not decompress ({exc}); the file is corrupt"
            ) from None
    return [found.item for found in scan.items if found.item.frame_id not in scan.evicted]


def iter_round_cache(path: Path) -> Iterator[CachedItem]:
    """read_round_cache's items one at a time: one chunk and one item in memory, not the round."""
    with open(path, "rb") as f:
        scan = _JournalScan()
        try:
            for found in _scan_items(f, scan, tolerate_truncation=False):
                if found.item.frame_id not in scan.evicted:  # a compacted file holds none
                    yield found.item
        except ZstdError as exc:
            raise ValueError(
                f"{path}: a chunk does not decompress ({exc}); the file is corrupt"
            ) from None


def read_round_cache_items(path: Path, wanted: Iterable[tuple[str, int]]) -> Iterator[CachedItem]:
    """These items of a closed round cache, by (frame id, log time), in log-time order; those the
    file does not hold are left out. They are found through its chunk index, and each chunk that
    holds some of them is decompressed once, not once per item: 3,000 thumbnails of a round, 8
    chunks, take one read of each (a read per item took 14 ms, so 42 s)."""
    wanted = set(wanted)
    if not wanted:  # a tick with nothing due opens no file
        return
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        starts = sorted(c.message_start_time for c in summary.chunk_indexes) if summary else []
        for lo, hi in _spans(sorted({t for _, t in wanted}), starts):
            at: dict[str, dict[str, Any]] = {}  # the wanted items at log time t, as they come
            t = lo
            for _, channel, message in reader.iter_messages(starting_at=lo, ending_at=hi):
                if channel.topic not in _CHANNELS:
                    continue
                if message.log_time != t:  # an item's messages share its log time
                    yield from _whole_items(at.values())
                    at, t = {}, message.log_time
                body = json.loads(message.data)
                if (body.get("frame_id"), t) not in wanted:
                    continue
                parts = at.setdefault(body["frame_id"], {"messages": [], "t_ns": t})
                parts[channel.topic] = body
                parts["messages"].append((channel.topic, message))
            yield from _whole_items(at.values())


def _spans(times: list[int], chunk_starts: list[int]) -> list[tuple[int, int]]:
    """Sorted log times as spans to read, so that a span never covers a whole chunk that holds
    none of them: consecutive times share a span when they lie in the same or adjacent chunks."""
    spans: list[tuple[int, int]] = []
    chunk = -2
    for t in times:
        at = bisect.bisect_right(chunk_starts, t) - 1
        if spans and at - chunk <= 1:
            spans[-1] = (spans[-1][0], t)
        else:
            spans.append((t, t))
        chunk = at
    return spans


def _whole_items(found: Iterable[dict[str, Any]]) -> Iterator[CachedItem]:
    for parts in found:
        if "/decision" in parts and any(t in parts for t in _IMAGE_TOPICS):
            yield _item(parts)


def read_journal(part: Path) -> tuple[list[CachedItem], set[str]]:
    """What an open (or crashed) round's journal holds now: its complete items in write order, and
    the frame ids evicted so far (some may never have been written). Never changes the file, so it
    may read a journal that is being written."""
    scan = _scan_journal(Path(part))
    return [found.item for found in scan.items], set(scan.evicted)


def recover_partial(part_path: Path) -> Path:
    """Closes a crashed writer's journal as the round's cache: its complete items, less the evicted ones.

    The cache is built under a temporary name and renamed into place before the journal is
    deleted, so a crash during recovery leaves the journal to recover again. Raises ValueError for
    a journal cut before its metadata (it holds no items; it is left in place).
    """
    return RoundCacheWriter.resume(part_path).close()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---- the journal ------------------------------------------------------------------------------


class _Journal:
    """An open round's .part file: MCAP records appended whole, each write going straight to the OS.

    Unchunked on purpose: a chunk would hold its messages in memory until it closes (lost on a
    crash), and a cut compressed chunk loses all of them; here a cut file is a run of whole records
    plus one cut record.
    """

    def __init__(
        self,
        path: Path,
        file: io.FileIO,
        end: int,
        channel_ids: dict[str, int],
        next_schema_id: int,
    ):
        self.path = path
        self.channel_ids = channel_ids
        self.end = end  # everything before this offset is whole records
        self._file = file
        self._next_schema_id = next_schema_id
        self._broken: OSError | None = None

    @classmethod
    def create(cls, path: Path, meta: dict[str, str]) -> _Journal:
        builder = RecordBuilder()
        Header(profile="", library="harvestnet").write(builder)
        channel_ids = {}
        for schema_id, (topic, (name, properties)) in enumerate(_CHANNELS.items(), start=1):
            Schema(
                id=schema_id, name=name, encoding="jsonschema", data=_json_schema(name, properties)
            ).write(builder)
            Channel(
                id=schema_id, topic=topic, message_encoding="json", schema_id=schema_id, metadata={}
            ).write(builder)
            channel_ids[topic] = schema_id
        # Written up front so even a crashed round's prefix says whose round it is.
        Metadata(name=METADATA_NAME, metadata=meta).write(builder)
        file = open(path, "xb", buffering=0)
        journal = cls(path, file, 0, channel_ids, len(_CHANNELS) + 1)
        try:
            journal.append(MCAP0_MAGIC + builder.end())
        except OSError:
            file.close()
            path.unlink(missing_ok=True)  # it holds nothing yet; a retry must be able to create it
            raise
        return journal

    @classmethod
    def reopen(cls, path: Path, scan: _JournalScan) -> _Journal:
        file = open(path, "r+b", buffering=0)
        try:
            os.ftruncate(file.fileno(), scan.commit_end)
            # Synced, so a power loss cannot bring the cut tail back in front of new records.
            os.fsync(file.fileno())
            file.seek(scan.commit_end)
        except OSError:
            file.close()
            raise
        journal = cls(path, file, scan.commit_end, dict(scan.channel_ids), scan.next_schema_id)
        try:
            journal.declare_missing()
        except OSError:
            journal.close()
            raise
        return journal

    def append_eviction(self, frame_id: str, by: str) -> None:
        self._append_note(_EVICTED, _EVICTION, {"frame_id": frame_id, "by": by})

    def append_refusal(self, frame_id: str, why: str) -> None:
        self._append_note(_REFUSED, _REFUSAL, {"frame_id": frame_id, "why": why})

    def declare_missing(self) -> None:
        """Declares the item channels that a journal written by an older version lacks (/track)."""
        for topic, schema in _CHANNELS.items():
            if topic not in self.channel_ids:
                builder = RecordBuilder()
                channel_id = self._declare(builder, topic, schema)
                self.append(builder.end())
                self.channel_ids[topic] = channel_id
                self._next_schema_id += 1

    def _append_note(self, topic: str, schema: tuple[str, dict], fields: dict) -> None:
        """A journal-only record (its channel declared with the first one), a commit of its own."""
        builder = RecordBuilder()
        channel_id = self.channel_ids.get(topic)
        new_channel = channel_id is None
        if new_channel:
            channel_id = self._declare(builder, topic, schema)
        body = json.dumps(fields, separators=(",", ":")).encode()
        Message(channel_id=channel_id, log_time=0, data=body, publish_time=0, sequence=0).write(
            builder
        )
        self.append(builder.end())
        if new_channel:
            self.channel_ids[topic] = channel_id
            self._next_schema_id += 1

    def _declare(self, builder: RecordBuilder, topic: str, schema: tuple[str, dict]) -> int:
        """Writes a new channel's schema and channel records; returns its channel id."""
        name, properties = schema
        channel_id = max(self.channel_ids.values()) + 1
        Schema(
            id=self._next_schema_id,
            name=name,
            encoding="jsonschema",
            data=_json_schema(name, properties),
        ).write(builder)
        Channel(
            id=channel_id,
            topic=topic,
            message_encoding="json",
            schema_id=self._next_schema_id,
            metadata={},
        ).write(builder)
        return channel_id

    def append(self, data: bytes) -> None:
        if self._broken is not None:
            raise OSError(
                errno.EIO,
                f"{self.path.name} takes no more writes: it could not be cut back "
                f"after a failed write ({self._broken})",
            )
        view = memoryview(data)
        try:
            while view:
                # a short write (file size limit) is followed by an error
                written = self._file.write(view)
                if not written:
                    raise OSError(errno.EIO, f"write to {self.path.name} made no progress")
                view = view[written:]
        except OSError:
            self._cut_back()
            raise
        self.end += len(data)

    def _cut_back(self) -> None:
        """Removes a failed write's partial record, so later records follow whole ones."""
        try:
            os.ftruncate(self._file.fileno(), self.end)
            self._file.seek(self.end)
        except OSError as exc:
            # Records appended after a cut one would be unreadable: stop writing to this journal.
            self._broken = exc

    def close(self) -> None:
        self._file.close()


def _json_schema(name: str, properties: dict[str, Any]) -> bytes:
    return json.dumps({"title": name, "type": "object", "properties": properties}).encode()


def _message_records(
    channel_ids: dict[str, int], t_ns: int, messages: list[tuple[str, bytes]]
) -> bytes:
    builder = RecordBuilder()
    for topic, data in messages:
        Message(
            channel_id=channel_ids[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=0
        ).write(builder)
    return builder.end()


# ---- the final file ---------------------------------------------------------------------------


def _start_final(
    file: IO[bytes], meta: dict[str, str], *, chunked: bool = True
) -> tuple[Writer, dict[str, int]]:
    writer = Writer(
        file,
        chunk_size=CHUNK_SIZE,
        compression=COMPRESSION if chunked else CompressionType.NONE,
        use_chunking=chunked,
        enable_data_crcs=True,
    )
    writer.start(profile="", library="harvestnet")
    channel_ids = {}
    for topic, (name, properties) in _CHANNELS.items():
        schema_id = writer.register_schema(name, "jsonschema", _json_schema(name, properties))
        channel_ids[topic] = writer.register_channel(topic, "json", schema_id)
    writer.add_metadata(METADATA_NAME, meta)
    return writer, channel_ids


def _compact(final: Path, meta: dict[str, str], items: list[_Found]) -> None:
    """Writes the final file under a temporary name, syncs it and renames it into place."""
    tmp = compacting_path(final)
    try:
        with open(tmp, "wb") as f:
            writer, channel_ids = _start_final(f, meta)
            for found in items:
                for topic, message in found.messages:  # copied as they are: no re-encoding
                    writer.add_message(
                        channel_ids[topic],
                        log_time=message.log_time,
                        data=message.data,
                        publish_time=message.publish_time,
                    )
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(final.parent)


def _empty_final_size(meta: dict[str, str]) -> int:
    """An item-less final file, unchunked: header, schemas, channels, metadata and summary."""
    buffer = io.BytesIO()
    writer, _ = _start_final(buffer, meta, chunked=False)
    writer.finish()
    return buffer.tell()


# ---- items ------------------------------------------------------------------------------------


def _item_messages(item: CachedItem) -> list[tuple[str, bytes]]:
    """(topic, JSON bytes) in write order; the decision last, as the item's commit marker."""
    schema, fields = foxglove_image(
        item.frame_id, item.t_ns, item.image, item.image_format, item.shape
    )
    image = (_IMAGE_TOPIC[schema], fields | {"data": base64.b64encode(item.image).decode("ascii")})
    own = {"frame_id": item.frame_id, "seq": item.seq}
    prediction = _with_own(item.prediction, own)
    prediction[CONF_FIELD] = prediction.pop("confidences")  # as a recording's Prediction names it
    messages = [image, ("/prediction", prediction)]
    if item.truth is not None:
        messages.append(("/ground_truth", {"frame_id": item.frame_id, "label": item.truth}))
    if item.track is not None:
        messages.append(("/track", {"frame_id": item.frame_id, "track": item.track}))
    messages.append(("/decision", _with_own(item.decision, {**own, "cached": True})))
    return [(topic, json.dumps(body, separators=(",", ":")).encode()) for topic, body in messages]


def _with_own(fields: dict, own: dict) -> dict:
    for key, value in own.items():
        if key in fields and fields[key] != value:
            raise ValueError(f"{key}={fields[key]!r} disagrees with the item's {value!r}")
    return {**fields, **own}


# ---- reading ----------------------------------------------------------------------------------


@dataclass
class _Found:
    """An item as read from a file: decoded, and its message records to copy as they are."""

    item: CachedItem
    messages: list[tuple[str, Message]]

    @property
    def size(self) -> int:
        return sum(_MESSAGE_OVERHEAD + len(message.data) for _, message in self.messages)


@dataclass
class _JournalScan:
    meta: dict[str, str] | None = None
    items: list[_Found] = field(default_factory=list)  # complete items, first of each frame id
    evicted: dict[str, str] = field(default_factory=dict)
    refused: set[str] = field(default_factory=set)
    # As of the last commit: where the whole records end, and the channels declared before it.
    commit_end: int = 0
    channel_ids: dict[str, int] = field(default_factory=dict)
    next_schema_id: int = 1


class _ExactReads:
    """A file whose short reads raise EndOfFile: mcap's reader would return a cut record's partial
    bytes as if they were the whole record."""

    def __init__(self, file: IO[bytes]):
        self._file = file

    def read(self, size: int = -1) -> bytes:
        data = self._file.read(size)
        if 0 < size and len(data) < size:
            raise EndOfFile()
        return data


def _scan_journal(part: Path) -> _JournalScan:
    with open(part, "rb") as f:
        scan = _scan(f, tolerate_truncation=True)
    if scan.meta is None:
        raise ValueError(f"{part} ends before its {METADATA_NAME} metadata: it holds no items")
    return scan


def _scan(file: IO[bytes], *, tolerate_truncation: bool) -> _JournalScan:
    """Reads records in file order, joining each item's messages by frame_id.

    With tolerate_truncation, stops at the first unreadable record (a crash's cut) and keeps the
    items whose decision was read; otherwise any error propagates. commit_end is meaningful for an
    unchunked journal only: the stream reader has read exactly up to the end of each record it yields.
    """
    scan = _JournalScan()
    scan.items.extend(_scan_items(file, scan, tolerate_truncation=tolerate_truncation))
    return scan


def _scan_items(
    file: IO[bytes], scan: _JournalScan, *, tolerate_truncation: bool
) -> Iterator[_Found]:
    """_scan's reading: yields each complete item as it is read (first of each frame id) and fills
    in the rest of `scan` (meta, evictions, refusals, commit points)."""
    topics: dict[int, str] = {}
    next_schema_id = 1
    pending: dict[str, dict[str, Any]] = {}
    seen: set[str] = set()
    # A cut or garbage length cannot be larger than the file: without this limit a garbage length
    # up to 4 GiB would be allocated before the read fails.
    size_limit = os.fstat(file.fileno()).st_size
    reader = StreamReader(
        _ExactReads(file), validate_crcs=not tolerate_truncation, record_size_limit=size_limit
    )

    def commit() -> None:
        scan.commit_end = file.tell()
        scan.channel_ids = {topic: cid for cid, topic in topics.items()}
        scan.next_schema_id = next_schema_id

    try:
        for record in reader.records:
            if isinstance(record, Schema):
                next_schema_id = max(next_schema_id, record.id + 1)
            elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                scan.meta = record.metadata
                commit()
            elif isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                topic = topics[record.channel_id]
                body = json.loads(record.data)
                if topic == _EVICTED:
                    scan.evicted.setdefault(body["frame_id"], body["by"])
                    commit()
                    continue
                if topic == _REFUSED:
                    scan.refused.add(body["frame_id"])
                    commit()
                    continue
                parts = pending.setdefault(body["frame_id"], {"messages": []})
                parts[topic] = body
                parts["messages"].append((topic, record))
                if topic in _IMAGE_TOPICS:
                    parts["t_ns"] = record.log_time
                elif topic == "/decision":
                    del pending[body["frame_id"]]
                    commit()
                    if body["frame_id"] not in seen:
                        seen.add(body["frame_id"])
                        yield _Found(_item(parts), parts["messages"])
    except (McapError, ValueError, KeyError):
        # A crash cuts the last record (EndOfFile). After a power loss the tail may also be garbage:
        # a bad record length (McapError), undecodable JSON (ValueError) or an unknown channel id.
        if not tolerate_truncation:
            raise


def _prediction_of(message: dict[str, Any]) -> dict[str, Any]:
    """A cached item's prediction (label, confidences, model_version) from its /prediction message;
    a cache written before the field took a recording's name has `confidences`."""
    prediction = {k: v for k, v in message.items() if k not in _PREDICTION_OWN}
    if CONF_FIELD in prediction:
        prediction["confidences"] = prediction.pop(CONF_FIELD)
    return prediction


def _item(parts: dict[str, Any]) -> CachedItem:
    if "/camera/image_raw" in parts:
        image = parts["/camera/image_raw"]
        fmt, shape = "raw", (image["height"], image["width"], 3)
    else:
        image = parts["/camera/image"]
        fmt, shape = image["format"], None
    prediction, decision = parts["/prediction"], parts["/decision"]
    truth, track = parts.get("/ground_truth"), parts.get("/track")
    return CachedItem(
        frame_id=image["frame_id"],
        seq=decision["seq"],
        t_ns=parts["t_ns"],
        image=base64.b64decode(image["data"], validate=True),
        image_format=fmt,
        shape=shape,
        truth=None if truth is None else truth["label"],
        prediction=_prediction_of(prediction),
        decision={k: v for k, v in decision.items() if k not in _DECISION_OWN},
        track=None if track is None else track["track"],
    )
