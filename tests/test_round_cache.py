import base64
import dataclasses
import errno
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import mcap.reader as mcap_reader
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from harvestnet.images import encode_image
from harvestnet.storage import round_cache
from harvestnet.storage.layout import round_cache_path
from harvestnet.storage.round_cache import (
    Added,
    CachedItem,
    RoundCacheWriter,
    read_journal,
    read_round_cache,
    recover_partial,
)

FORMATS = ["png", "jpeg", "raw"]
HERE = str(Path(__file__).parent)


def make_item(
    i: int, fmt: str = "png", truth: int | None = None, side: int = 8, track: str | None = None
) -> CachedItem:
    rgb = np.random.default_rng(i).integers(0, 256, size=(side, side + 4, 3), dtype=np.uint8)
    return CachedItem(
        frame_id=f"cam0-{i:04d}",
        seq=i,
        t_ns=1_700_000_000_123_456_789 + i * 50_000_000,
        image=encode_image(rgb, fmt),
        image_format=fmt,
        shape=(side, side + 4, 3) if fmt == "raw" else None,
        truth=truth,
        prediction={"label": i % 3, "confidences": [0.5, 0.25, 0.25], "model_version": 2},
        decision={
            "score": 0.9 + i / 100,
            "threshold": 0.75,
            "params_version": 1,
            "policy": "entropy",
        },
        track=track,
    )


def sample_items(n: int) -> list[CachedItem]:
    """Every combination of format, truth and track (known for two items in three)."""
    return [
        make_item(
            i,
            FORMATS[i % 3],
            truth=i % 3 if i % 2 == 0 else None,
            track=f"sign-{i // 2}" if i % 3 != 1 else None,
        )
        for i in range(n)
    ]


def messages_of(item: CachedItem) -> int:
    """Image, prediction and decision, plus the ground truth and the track where known."""
    return 3 + (item.truth is not None) + (item.track is not None)


def open_writer(directory: Path, **limits) -> RoundCacheWriter:
    return RoundCacheWriter(directory, robot="robot-7", sampler="entropy", round_index=3, **limits)


def part_of(directory: Path) -> Path:
    return directory / "entropy" / "round-00003.mcap.part"


def test_roundtrip(tmp_path):
    items = sample_items(6)
    writer = open_writer(tmp_path)
    assert all(writer.add(item) is Added.WRITTEN for item in items)
    assert writer.count == 6
    path = writer.close()
    assert (
        path
        == round_cache_path(tmp_path, "entropy", 3)
        == tmp_path / "entropy" / "round-00003.mcap"
    )
    assert list(path.parent.iterdir()) == [path]  # the journal is gone, no temporary left
    assert read_round_cache(path) == items


def test_readable_by_standard_mcap_reader_chunked_and_indexed(tmp_path):
    items = sample_items(6)
    writer = open_writer(tmp_path)
    for item in items:
        writer.add(item)
    writer.evict(items[5].frame_id, by="cam0-0099")  # the final file holds no eviction records
    items = items[:5]
    path = writer.close()

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        assert {topic: summary.schemas[c.schema_id].name for topic, c in channels.items()} == {
            "/camera/image": "foxglove.CompressedImage",
            "/camera/image_raw": "foxglove.RawImage",
            "/prediction": "harvestnet.Prediction",
            "/ground_truth": "harvestnet.GroundTruth",
            "/track": "harvestnet.Track",
            "/decision": "harvestnet.Decision",
        }
        assert {c.message_encoding for c in channels.values()} == {"json"}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        image_schema = json.loads(schemas["foxglove.CompressedImage"].data)
        assert image_schema["properties"]["data"]["contentEncoding"] == "base64"
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("harvestnet.round", {"robot": "robot-7", "sampler": "entropy", "round": "3"})
        ]
        # Chunked and indexed: what Foxglove and `mcap info` use to seek.
        assert summary.chunk_indexes and {ci.compression for ci in summary.chunk_indexes} == {
            "zstd"
        }
        with_messages = {
            channels[t].id
            for t in (
                "/camera/image",
                "/camera/image_raw",
                "/prediction",
                "/ground_truth",
                "/track",
                "/decision",
            )
        }
        assert (
            set().union(*(ci.message_index_offsets for ci in summary.chunk_indexes))
            == with_messages
        )
        assert summary.statistics.message_count == sum(map(messages_of, items))
        # One topic through the index (no decoding), in log-time order.
        decisions = [
            json.loads(m.data)["frame_id"] for _, _, m in reader.iter_messages(topics=["/decision"])
        ]
        assert decisions == [i.frame_id for i in items]

        by_topic: dict[str, list[tuple[int, dict]]] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )

    compressed = [i for i in items if i.image_format != "raw"]
    raw = [i for i in items if i.image_format == "raw"]
    assert [
        (t, m["frame_id"], m["format"], base64.b64decode(m["data"]))
        for t, m in by_topic["/camera/image"]
    ] == [(i.t_ns, i.frame_id, i.image_format, i.image) for i in compressed]
    first = by_topic["/camera/image"][0][1]["timestamp"]
    assert first["sec"] * 1_000_000_000 + first["nsec"] == compressed[0].t_ns
    assert [
        (
            m["frame_id"],
            m["width"],
            m["height"],
            m["encoding"],
            m["step"],
            base64.b64decode(m["data"]),
        )
        for _, m in by_topic["/camera/image_raw"]
    ] == [(i.frame_id, 12, 8, "rgb8", 36, i.image) for i in raw]
    # the confidences under the name (and as the numbers) a recording's Prediction has them
    assert [m for _, m in by_topic["/prediction"]] == [
        {
            "label": i.prediction["label"],
            "conf": i.prediction["confidences"],
            "model_version": i.prediction["model_version"],
            "frame_id": i.frame_id,
            "seq": i.seq,
        }
        for i in items
    ]
    assert [m for _, m in by_topic["/decision"]] == [
        {**i.decision, "frame_id": i.frame_id, "seq": i.seq, "cached": True} for i in items
    ]
    assert [m for _, m in by_topic["/ground_truth"]] == [
        {"frame_id": i.frame_id, "label": i.truth} for i in items if i.truth is not None
    ]
    assert [m for _, m in by_topic["/track"]] == [
        {"frame_id": i.frame_id, "track": i.track} for i in items if i.track is not None
    ]

    # A reader that cannot seek (a pipe) reads the same messages front to back.
    class Pipe(io.RawIOBase):
        def __init__(self, data: bytes):
            self._data = io.BytesIO(data)

        def readable(self) -> bool:
            return True

        def readinto(self, buffer) -> int:
            return self._data.readinto(buffer)

    streamed = make_reader(io.BufferedReader(Pipe(path.read_bytes())), validate_crcs=True)
    assert type(streamed).__name__ == "NonSeekingReader"
    assert sum(1 for _ in streamed.iter_messages()) == summary.statistics.message_count


# ---- evictions and compaction -----------------------------------------------------------------


def test_eviction_of_a_written_frame_leaves_it_out_of_the_closed_cache(tmp_path):
    items = [make_item(i) for i in range(4)]
    writer = open_writer(tmp_path)
    for item in items[:3]:
        writer.add(item)
    assert writer.evict(items[1].frame_id, by=items[3].frame_id) is True
    assert writer.add(items[3]) is Added.WRITTEN
    assert (writer.count, writer.evicted_count, writer.arrived) == (3, 1, 4)
    assert read_round_cache(writer.close()) == [items[0], items[2], items[3]]


def test_eviction_that_arrives_before_its_frame_means_the_frame_is_never_written(tmp_path):
    items = [make_item(i) for i in range(3)]
    writer = open_writer(tmp_path)
    writer.add(items[0])
    assert writer.evict(items[1].frame_id, by=items[2].frame_id) is False  # not written yet
    assert writer.arrived == 2  # the evicted frame is no longer awaited
    size = writer.bytes_written
    assert writer.add(items[1]) is Added.ALREADY_EVICTED
    assert writer.bytes_written == part_of(tmp_path).stat().st_size == size
    assert writer.arrived == 2
    assert writer.evict(items[1].frame_id, by="again") is False  # a repeat changes nothing
    writer.add(items[2])
    assert read_round_cache(writer.close()) == [items[0], items[2]]


def test_compaction_writes_survivors_in_seq_order(tmp_path):
    items = [make_item(i) for i in range(5)]
    writer = open_writer(tmp_path)
    for i in (3, 0, 4, 2, 1):  # frames and decisions met in another order than the sampler's
        writer.add(items[i])
    writer.evict(items[4].frame_id, by="cam0-0009")
    path = writer.close()
    assert read_round_cache(path) == items[:4]
    assert sorted(p.name for p in path.parent.iterdir()) == ["round-00003.mcap"]
    with pytest.raises(ValueError):
        writer.add(make_item(7))  # closed


def test_close_syncs_the_final_file_before_renaming_it_and_removes_the_journal_last(
    tmp_path, monkeypatch
):
    events = []
    real_fsync, real_replace, real_unlink = os.fsync, os.replace, os.unlink
    monkeypatch.setattr(
        os,
        "fsync",
        lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))), real_fsync(fd))[
            1
        ],
    )
    monkeypatch.setattr(
        os,
        "replace",
        lambda a, b: (events.append(("replace", str(a), str(b))), real_replace(a, b))[1],
    )
    monkeypatch.setattr(
        os, "unlink", lambda p, **kw: (events.append(("unlink", str(p))), real_unlink(p, **kw))[1]
    )
    writer = open_writer(tmp_path)
    writer.add(make_item(0))
    events.clear()
    final = writer.close()
    folder, part, tmp = str(final.parent), str(part_of(tmp_path)), str(final) + ".compacting"
    assert events == [
        ("fsync", tmp),
        ("replace", tmp, str(final)),
        ("fsync", folder),
        ("unlink", part),
        ("fsync", folder),
    ]


# ---- budgets ----------------------------------------------------------------------------------


def test_max_items_counts_live_items(tmp_path):
    items = [make_item(i) for i in range(5)]
    writer = open_writer(tmp_path, max_items=2)
    assert [writer.add(item) for item in items[:3]] == [
        Added.WRITTEN,
        Added.WRITTEN,
        Added.OVER_MAX_ITEMS,
    ]
    assert writer.arrived == 3  # the refused frame arrived: it is not awaited any more
    writer.evict(items[0].frame_id, by=items[3].frame_id)
    assert writer.add(items[3]) is Added.WRITTEN  # the eviction made room
    assert writer.add(items[4]) is Added.OVER_MAX_ITEMS
    assert writer.count == 2
    assert read_round_cache(writer.close()) == [items[1], items[3]]


def test_a_refused_item_still_counts_as_arrived_after_a_crash(tmp_path):
    items = [make_item(i) for i in range(4)]
    writer = open_writer(tmp_path, max_items=2)
    assert [writer.add(item) for item in items[:3]] == [
        Added.WRITTEN,
        Added.WRITTEN,
        Added.OVER_MAX_ITEMS,
    ]
    # the writer is abandoned (a kill -9): the journal alone must say the third frame was dealt with
    again = RoundCacheWriter.resume(part_of(tmp_path), max_items=2)
    assert (again.count, again.arrived) == (2, 3)
    with pytest.raises(ValueError, match="already in this round's cache"):
        again.add(items[2])
    assert again.add(items[3]) is Added.OVER_MAX_ITEMS
    assert RoundCacheWriter.resume(part_of(tmp_path), max_items=2).arrived == 4
    assert (
        read_round_cache(again.close()) == items[:2]
    )  # the refusal notes stay out of the final file


def test_max_bytes_bounds_the_final_file_and_nothing_is_written_when_refused(tmp_path):
    probe = open_writer(tmp_path / "probe")
    empty = probe.final_size_bound
    probe.add(make_item(0))
    one_item = probe.final_size_bound - empty

    budget = empty + 2 * one_item + one_item // 2  # room for two items of this size, not three
    writer = open_writer(tmp_path, max_bytes=budget)
    items = [make_item(i) for i in range(4)]
    assert writer.add(items[0]) is writer.add(items[1]) is Added.WRITTEN
    size = part_of(tmp_path).stat().st_size
    assert writer.add(items[2]) is Added.OVER_MAX_BYTES
    # none of the refused item is written: only the note that it was refused, a fraction of an item
    assert writer.bytes_written == part_of(tmp_path).stat().st_size < size + one_item // 2
    assert read_journal(part_of(tmp_path))[0] == items[:2]
    writer.evict(items[0].frame_id, by=items[3].frame_id)
    assert writer.add(items[3]) is Added.WRITTEN  # the journal is larger now, the final file is not
    assert writer.final_size_bound <= budget
    path = writer.close()
    assert path.stat().st_size <= budget
    assert read_round_cache(path) == [items[1], items[3]]


@pytest.mark.parametrize("compression", ["NONE", "ZSTD"])
def test_final_size_bound_holds_across_chunks(tmp_path, monkeypatch, compression):
    # Small chunks, so the per-chunk overhead counts; uncompressed, so nothing hides an underestimate.
    monkeypatch.setattr(round_cache, "CHUNK_SIZE", 2048)
    monkeypatch.setattr(
        round_cache, "COMPRESSION", getattr(round_cache.CompressionType, compression)
    )
    writer = open_writer(tmp_path)
    for item in sample_items(30):
        writer.add(item)
    bound = writer.final_size_bound
    path = writer.close()
    with open(path, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 10
    assert path.stat().st_size <= bound


def test_items_read_back_by_reference_decompress_each_chunk_once(tmp_path, monkeypatch):
    """The uploader's read: any set of items by (frame id, log time), each chunk that holds some of
    them decompressed once; a reference the file does not hold is left out."""
    monkeypatch.setattr(round_cache, "CHUNK_SIZE", 2048)
    items = sample_items(30)
    writer = open_writer(tmp_path)
    for item in items:
        writer.add(item)
    path = writer.close()
    with open(path, "rb") as f:
        chunks = len(make_reader(f).get_summary().chunk_indexes)
    assert chunks > 10
    decompressed = []
    breakup = mcap_reader.breakup_chunk
    monkeypatch.setattr(
        mcap_reader, "breakup_chunk", lambda c, **kw: decompressed.append(c) or breakup(c, **kw)
    )

    def read(wanted):
        decompressed.clear()
        return list(
            round_cache.read_round_cache_items(path, [(i.frame_id, i.t_ns) for i in wanted])
        )

    assert read(items) == items and len(decompressed) == chunks
    assert read(items[::-1]) == items  # in log-time order, whatever the order asked
    assert read([items[4], items[25]]) == [items[4], items[25]] and len(decompressed) <= 4
    assert read([items[7]]) == [items[7]] and len(decompressed) <= 2
    stranger = dataclasses.replace(items[3], frame_id="not-cached")
    elsewhen = dataclasses.replace(items[5], t_ns=items[5].t_ns + 1)
    assert read([items[2], stranger, elsewhen]) == [items[2]]
    assert read([]) == []


# ---- duplicates, bad items, corruption --------------------------------------------------------


def test_refuses_duplicate_frame_and_a_second_writer_for_the_round(tmp_path):
    writer = open_writer(tmp_path)
    writer.add(make_item(0))
    with pytest.raises(ValueError):
        writer.add(make_item(0))
    # The open (or crashed) writer's journal must not be truncated by a new writer.
    with pytest.raises(FileExistsError):
        open_writer(tmp_path)
    writer.close()
    with pytest.raises(FileExistsError):
        open_writer(tmp_path)


def test_prediction_disagreeing_with_item_is_rejected(tmp_path):
    writer = open_writer(tmp_path)
    item = make_item(0)
    bad = CachedItem(**{**item.__dict__, "prediction": {**item.prediction, "frame_id": "other"}})
    with pytest.raises(ValueError):
        writer.add(bad)
    assert writer.count == 0
    assert writer.arrived == 1  # it arrived; waiting for it again would hold the round up
    assert read_round_cache(writer.close()) == []


def test_read_round_cache_rejects_unfinished_file(tmp_path):
    writer = open_writer(tmp_path)
    writer.add(make_item(0))
    with pytest.raises(McapError):
        read_round_cache(part_of(tmp_path))
    writer.close()


def test_read_round_cache_detects_corruption(tmp_path):
    writer = open_writer(tmp_path)
    for item in sample_items(3):
        writer.add(item)
    path = writer.close()
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2  # inside the compressed messages
    data[middle] ^= 0x5A
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="crc|decompress"):
        read_round_cache(path)


# ---- crashes: every add reaches the OS, recovery and resumption --------------------------------

# The writer runs in a child process that dies with os._exit right after its last add(): no close,
# no Python buffer flushed at exit, so only what add() itself wrote reaches the file.
_CRASHING_WRITER = """
import json, os, sys
sys.path.insert(0, sys.argv[2])
from pathlib import Path
from test_round_cache import open_writer, sample_items
writer = open_writer(Path(sys.argv[1]))
ends = [writer.bytes_written]
for item in sample_items(6):
    writer.add(item)
    ends.append(writer.bytes_written)
print(json.dumps(ends), flush=True)
os._exit(1)
"""

# Items and evictions in both orders, then a crash; prints each step and the journal size after it.
_CRASHING_EVICTING_WRITER = """
import json, os, sys
sys.path.insert(0, sys.argv[2])
from pathlib import Path
from test_round_cache import make_item, open_writer
writer = open_writer(Path(sys.argv[1]))
steps = [("start", None, writer.bytes_written)]
def add(i):
    writer.add(make_item(i)); steps.append(("add", i, writer.bytes_written))
def evict(i, by):
    writer.evict(make_item(i).frame_id, by=make_item(by).frame_id); steps.append(("evict", i, writer.bytes_written))
add(0); add(1); add(2); evict(1, 3); add(3); evict(5, 6); add(4); add(5); add(6)
print(json.dumps(steps), flush=True)
os._exit(1)
"""


def crash(tmp_path_factory, script: str):
    directory = tmp_path_factory.mktemp("robot")
    child = subprocess.run(
        [sys.executable, "-c", script, str(directory), HERE],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert child.returncode == 1, child.stderr
    return part_of(directory).read_bytes(), json.loads(child.stdout)


@pytest.fixture(scope="module")
def crashed(tmp_path_factory) -> tuple[bytes, int, list[int]]:
    """The journal bytes of a writer killed after 6 items, the offset where items start and each
    item's end offset."""
    data, (start, *ends) = crash(tmp_path_factory, _CRASHING_WRITER)
    assert len(data) == ends[-1]
    return data, start, ends


@pytest.fixture(scope="module")
def crashed_evicting(tmp_path_factory) -> tuple[bytes, list]:
    data, steps = crash(tmp_path_factory, _CRASHING_EVICTING_WRITER)
    assert len(data) == steps[-1][2]
    return data, steps


def journal_at(tmp_path: Path, name: str, data: bytes) -> Path:
    part = part_of(tmp_path / name)
    part.parent.mkdir(parents=True)
    part.write_bytes(data)
    return part


def recover_from(tmp_path: Path, name: str, data: bytes) -> list[CachedItem]:
    part = journal_at(tmp_path, name, data)
    path = recover_partial(part)
    assert path == part.with_name("round-00003.mcap")
    assert not part.exists()
    assert list(part.parent.iterdir()) == [path]
    return read_round_cache(path)


def test_recover_partial_keeps_every_item_written_before_the_cut(tmp_path, crashed):
    data, start, ends = crashed
    items = sample_items(6)
    begins = [start] + ends[:-1]
    cuts = {start, len(data) - 1, len(data)}
    for begin, end in zip(begins, ends):
        cuts |= {begin + 1, begin + 20, (begin + end) // 2, end - 1, end}
    for cut in sorted(cuts):
        complete = sum(end <= cut for end in ends)
        assert recover_from(tmp_path, f"cut{cut}", data[:cut]) == items[:complete], cut


def survivors_at(steps: list, cut: int) -> list[int]:
    """What a journal cut at `cut` must recover to: the items added whole, less those evicted whole."""
    done = [(kind, i) for kind, i, end in steps[1:] if end <= cut]
    evicted = {i for kind, i in done if kind == "evict"}
    return sorted(i for kind, i in done if kind == "add" and i not in evicted)


def test_recover_partial_applies_evictions_written_before_the_cut(tmp_path, crashed_evicting):
    data, steps = crashed_evicting
    assert survivors_at(steps, len(data)) == [0, 2, 3, 4, 6]  # 5 was evicted before its frame came
    ends = [end for _, _, end in steps]
    cuts = {len(data)} | {end + d for end in ends for d in (-1, 0, 1, 40)}
    for cut in sorted(c for c in cuts if ends[0] <= c <= len(data)):
        expected = [make_item(i) for i in survivors_at(steps, cut)]
        assert recover_from(tmp_path, f"cut{cut}", data[:cut]) == expected, cut


def test_recover_partial_ignores_a_zeroed_tail(tmp_path, crashed):
    # After a power loss the unsynced tail of a file can read back as zeros.
    data, _, ends = crashed
    assert recover_from(tmp_path, "zeros", data[: ends[1] + 7] + bytes(4096)) == sample_items(2)


def test_recover_partial_of_a_file_cut_before_its_metadata(tmp_path, crashed):
    data, start, _ = crashed
    for cut in (0, 5, start - 1):
        part = journal_at(tmp_path, f"early{cut}", data[:cut])
        with pytest.raises(ValueError):
            recover_partial(part)
        assert part.exists()


def test_recovered_file_is_a_normal_round_cache(tmp_path, crashed):
    data, _, ends = crashed
    final = recover_partial(journal_at(tmp_path, "r", data[: ends[2] + 3]))
    with open(final, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary().statistics.message_count == sum(
            map(messages_of, sample_items(3))
        )
        assert [m.metadata for m in reader.iter_metadata()] == [
            {"robot": "robot-7", "sampler": "entropy", "round": "3"}
        ]
    # The round is closed now: a new writer for it is refused.
    with pytest.raises(FileExistsError):
        open_writer(tmp_path / "r")


def test_resume_cuts_the_torn_tail_and_goes_on_appending(tmp_path, crashed):
    data, _, ends = crashed
    items = sample_items(6)
    for cut in (ends[2], ends[2] + 1, (ends[2] + ends[3]) // 2, ends[3] - 1):
        part = journal_at(tmp_path, f"cut{cut}", data[:cut] + bytes(100))
        writer = RoundCacheWriter.resume(part)
        assert part.stat().st_size == writer.bytes_written == ends[2]  # the tail is gone
        assert (writer.count, writer.arrived) == (3, 3)
        assert writer.add(items[3]) is Added.WRITTEN  # re-sent after the crash: not a duplicate
        assert writer.add(make_item(10)) is Added.WRITTEN
        assert read_round_cache(writer.close()) == items[:4] + [make_item(10)]


def test_resume_of_a_journal_from_before_tracks_declares_the_track_channel(tmp_path, monkeypatch):
    # A journal an older version began (no /track channel), resumed by this one mid-round.
    older = {topic: schema for topic, schema in round_cache._CHANNELS.items() if topic != "/track"}
    monkeypatch.setattr(round_cache, "_CHANNELS", older)
    writer = open_writer(tmp_path)
    writer.add(make_item(0))
    monkeypatch.undo()
    resumed = RoundCacheWriter.resume(part_of(tmp_path))
    assert resumed.add(make_item(1, track="sign-1")) is Added.WRITTEN
    assert read_journal(part_of(tmp_path))[0] == [make_item(0), make_item(1, track="sign-1")]
    assert read_round_cache(resumed.close()) == [make_item(0), make_item(1, track="sign-1")]


def test_resume_keeps_evictions_and_counts_them_as_arrived(tmp_path, crashed_evicting):
    data, steps = crashed_evicting
    after_evicting_5 = next(end for kind, i, end in steps if (kind, i) == ("evict", 5))
    writer = RoundCacheWriter.resume(journal_at(tmp_path, "a", data[:after_evicting_5]))
    # Written 0, 1, 2, 3; 1 evicted; 5 evicted before its frame: 5 cached frames dealt with.
    assert (writer.count, writer.evicted_count, writer.arrived) == (3, 2, 5)
    assert writer.add(make_item(5)) is Added.ALREADY_EVICTED
    assert (
        writer.evict(make_item(0).frame_id, by=make_item(4).frame_id) is True
    )  # a frame of the prefix
    writer.add(make_item(4))
    # A second crash (the writer simply abandoned) and a second resumption keep every count.
    again = RoundCacheWriter.resume(journal_at(tmp_path, "b", part_of(tmp_path / "a").read_bytes()))
    assert (again.count, again.evicted_count, again.arrived) == (3, 3, 6)
    assert read_round_cache(again.close()) == [make_item(i) for i in (2, 3, 4)]


def test_resume_refuses_a_round_already_closed_and_clears_a_cut_compaction(tmp_path, crashed):
    data, _, ends = crashed
    part = journal_at(tmp_path, "r", data[: ends[1]])
    compacting = part.with_name("round-00003.mcap.compacting")
    compacting.write_bytes(data[:100])  # a compaction the crash cut short
    writer = RoundCacheWriter.resume(part)
    assert not compacting.exists()
    final = writer.close()
    part.write_bytes(data)  # a journal left over from a crash between the rename and its removal
    with pytest.raises(FileExistsError):
        RoundCacheWriter.resume(part)
    assert read_round_cache(final) == sample_items(2)


# ---- a failing disk ---------------------------------------------------------------------------

# A real write failure without root: a file size limit (RLIMIT_FSIZE) makes writes past it fail
# with EFBIG, after a short write up to the limit, much as a full disk fails with ENOSPC.
_LIMITED_WRITER = """
import errno, json, os, resource, signal, sys
sys.path.insert(0, sys.argv[2])
from pathlib import Path
from test_round_cache import make_item, open_writer, part_of
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel kills the process at the limit
directory = Path(sys.argv[1])
out = {}
def attempt(name, call):
    try:
        out[name] = str(call())
    except OSError as exc:
        out[name] = errno.errorcode[exc.errno]
probe = open_writer(directory / "probe")
empty = probe.bytes_written
probe.add(make_item(2))
one = probe.bytes_written - empty  # one small item's records
writer = open_writer(directory)
writer.add(make_item(0)); writer.add(make_item(1))
before = writer.bytes_written
resource.setrlimit(resource.RLIMIT_FSIZE, (before + one + one // 2, resource.RLIM_INFINITY))
attempt("big", lambda: writer.add(make_item(3, "raw", side=64)))  # ~12 KB: cut at the limit
out["size_after_big"] = part_of(directory).stat().st_size - before
attempt("small", lambda: writer.add(make_item(2)))
attempt("next", lambda: writer.add(make_item(4)))  # past the limit again
attempt("evict", lambda: writer.evict(make_item(0).frame_id, by=make_item(2).frame_id))
out["count"] = writer.count
out["arrived"] = writer.arrived
# No room for the final file either: close fails and leaves the journal as it was.
resource.setrlimit(resource.RLIMIT_FSIZE, (1000, resource.RLIM_INFINITY))
journal = part_of(directory).read_bytes()
attempt("close", writer.close)
attempt("other_round", lambda: open_writer(directory / "other"))
out["left"] = sorted(p.name for p in (directory / "entropy").iterdir())
out["other_left"] = sorted(str(p.relative_to(directory)) for p in (directory / "other").rglob("*.part"))
out["journal_unchanged"] = part_of(directory).read_bytes() == journal
# The disk has room again: the same writer closes the round with everything it had cached.
resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
attempt("close_again", lambda: writer.close().name)
print(json.dumps(out), flush=True)
"""


def test_a_failing_disk_loses_nothing_already_cached(tmp_path):
    child = subprocess.run(
        [sys.executable, "-c", _LIMITED_WRITER, str(tmp_path), HERE],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert child.returncode == 0, child.stderr
    out = json.loads(child.stdout)
    assert out["big"] == "EFBIG" and out["size_after_big"] == 0  # its partial record was cut off
    assert out["small"] == "written"  # a later add that fits succeeds
    assert out["next"] == "EFBIG"
    assert out["evict"] == "True"  # a small eviction record still fits
    assert (out["count"], out["arrived"]) == (
        2,
        5,
    )  # the two failed frames arrived, and are not awaited
    assert out["close"] == "EFBIG" and out["journal_unchanged"]
    assert out["left"] == ["round-00003.mcap.part"]  # no partial final file, no temporary
    assert out["other_round"] == "EFBIG" and out["other_left"] == []
    assert out["close_again"] == "round-00003.mcap"
    assert read_round_cache(round_cache_path(tmp_path, "entropy", 3)) == [
        make_item(1),
        make_item(2),
    ]


def test_a_journal_that_cannot_be_cut_back_takes_no_more_writes(tmp_path, monkeypatch):
    # A mock for a corner no real failure here reaches: a write fails (ENOSPC) and the truncation
    # that removes its partial record fails too. Later records would follow a torn one, so the
    # journal refuses them; what it held is still closed into the cache.
    writer = open_writer(tmp_path)
    writer.add(make_item(0))
    journal = writer._journal

    class FullDisk:
        def __init__(self, file):
            self._file = file

        def write(self, data):
            self._file.write(bytes(data[:10]))  # a torn record
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):
            return getattr(self._file, name)

    real_file = journal._file
    journal._file = FullDisk(real_file)
    monkeypatch.setattr(
        os, "ftruncate", lambda fd, n: (_ for _ in ()).throw(OSError(errno.EIO, "I/O error"))
    )
    with pytest.raises(OSError) as first:
        writer.add(make_item(1))
    assert first.value.errno == errno.ENOSPC
    journal._file = real_file
    monkeypatch.undo()
    with pytest.raises(OSError, match="takes no more writes"):
        writer.add(make_item(2))
    assert (writer.count, writer.arrived) == (1, 3)
    assert read_round_cache(writer.close()) == [make_item(0)]


def test_tap_info_describes_a_cache_its_journal_and_a_cut_file(tmp_path):
    """harvestnet-tap info, a file and no bus: the cache from its summary, the journal and a file cut
    mid-record by scanning as far as they are whole; what is no MCAP is one line, exit 1."""
    writer = open_writer(tmp_path)
    for i in range(4):
        writer.add(make_item(i, fmt="raw" if i == 3 else "png", truth=1))
    part = part_of(tmp_path)
    journal = tmp_path / "journal.mcap.part"
    journal.write_bytes(part.read_bytes())
    path = writer.close()

    def info(file: Path, *flags: str) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "harvestnet.tools.tap", "info", str(file), *flags]
        return subprocess.run(argv, capture_output=True, text=True, timeout=60)

    described = info(path, "--json")
    assert described.returncode == 0, described.stderr
    body = json.loads(described.stdout)
    assert body["summary"] is True and body["messages"] == 4 * 4
    assert body["metadata"][round_cache.METADATA_NAME] == {
        "robot": "robot-7",
        "sampler": "entropy",
        "round": "3",
    }
    counts = {c["topic"]: (c["schema"], c["messages"]) for c in body["channels"]}
    assert counts["/camera/image"] == ("foxglove.CompressedImage", 3)
    assert counts["/camera/image_raw"] == ("foxglove.RawImage", 1)
    assert counts["/prediction"] == ("harvestnet.Prediction", 4)
    assert body["duration_s"] == pytest.approx(3 * 0.05)

    scanned = json.loads(info(journal, "--json").stdout)
    assert scanned["summary"] is False and scanned["truncated"] is None
    assert scanned["messages"] == body["messages"] and scanned["metadata"] == body["metadata"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(journal.read_bytes()[: journal.stat().st_size - 10])
    text = info(cut)
    assert text.returncode == 0 and "a damaged or cut-off record follows" in text.stdout
    assert "messages on 6 channels" in text.stdout.splitlines()[0]

    not_mcap = info(Path(__file__))
    assert not_mcap.returncode == 1 and not_mcap.stderr.startswith("error: ")
    assert "is not an MCAP file" in not_mcap.stderr and len(not_mcap.stderr.splitlines()) == 1
