"""Every buffer that holds frames or images is bounded in bytes (`stages.<name>.buffers`), shown
with 1280x720 raw frames (2.76 MB each) through the stage test kit: a frames ring drops its oldest,
the reliable inbox holds its sender back and drops nothing, the cache writer's join buffer drops
its oldest undecided frame and the round's close counts what that lost, the web annotator's queue
refuses beyond its bound (unacknowledged, so sent again), and the uploader holds references."""

import logging
import threading
import time
import tracemalloc

import numpy as np
import pytest
from conftest import ROOT, wait_for

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import encode
from harvestnet.stages.base import MiB
from harvestnet.stages.testing import StageKit, make
from harvestnet.storage import layout
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter, read_round_cache

SHAPE = [720, 1280, 3]
FRAME_BYTES = 720 * 1280 * 3  # 2,764,800
DEFAULT = (ROOT / "topology.yaml").read_text()


def raw(i: int) -> bytes:
    """A distinct raw 720p RGB image (a flat colour and a few random pixels: cheap to make)."""
    image = np.full(SHAPE, i % 256, dtype=np.uint8)
    image[0, :16] = np.random.default_rng(i).integers(0, 256, (16, 3), dtype=np.uint8)
    return image.tobytes()


def big_frame(seq: int) -> dict:
    return make.frame(seq=seq, image=raw(seq), format="raw", shape=SHAPE)


def big_item(i: int) -> dict:
    image = raw(i)
    return make.item(item_id=content_hash(image), image=image, format="raw", shape=SHAPE, truth=1)


@pytest.fixture
def kits():
    made = []

    def kit(name, tmp_path, *overrides):
        k = StageKit(DEFAULT, name, tmp_path, overrides=list(overrides))
        made.append(k)
        k.start()
        return k

    yield kit
    for k in made:
        k.close()


# ---- the topology -------------------------------------------------------------------------------


def test_buffer_bounds_are_read_with_units_and_default_to_the_kinds_own(tmp_path):
    topo = topology.load(
        ROOT / "topology.yaml",
        ["stages.cache.buffers.join=64 MiB", "stages.inference.buffers.frames=100000000"],
    )
    assert topo.stages["cache"].config.buffers == {"join": 64 * MiB}
    assert topo.stages["inference"].config.buffers == {"frames": 100_000_000}
    kit = StageKit(DEFAULT, "cache", tmp_path, overrides=["stages.cache.buffers.inbox=1.5 GiB"])
    kit.start()
    assert kit.stage.buffer_bytes("inbox") == 3 << 29
    assert kit.stage.buffer_bytes("join") == kit.stage.buffers()["join"].default == 192 * MiB


@pytest.mark.parametrize(
    "assignment,message",
    [
        (
            "stages.cache.buffers.jion=64MiB",
            "cache_writer has no buffer 'jion' (did you mean 'join'?)",
        ),
        ("stages.sampler.buffers.frames=64MiB", "sampler has no buffer 'frames'; buffers: inbox"),
        ("stages.cache.buffers.join=lots", "should be a size in bytes (e.g. 192 MiB, 1.5 GB)"),
        ("stages.cache.buffers.join=0", "a buffer's bound is 1 MiB to 1 TiB, got 0 bytes"),
        ("stages.cache.buffers.frames=-5", "should be a size in bytes"),
        ("stages.cache.buffers.frames=3 PiB", "a buffer's bound is 1 MiB to 1 TiB"),
    ],
)
def test_a_bad_buffer_bound_is_refused_at_load_naming_the_field(assignment, message):
    field = assignment.partition("=")[0]
    with pytest.raises(topology.TopologyError) as err:
        topology.load(ROOT / "topology.yaml", [assignment])
    assert err.value.field == field and err.value.file == "--set", str(err.value)
    assert message in err.value.message, str(err.value)


def test_a_bad_buffer_bound_in_the_file_names_its_line(tmp_path):
    text = DEFAULT.replace(
        "    kind: cache_writer\n", "    kind: cache_writer\n    buffers: {join: 12 parsecs}\n"
    )
    path = tmp_path / "t.yaml"
    path.write_text(text)
    with pytest.raises(topology.TopologyError) as err:
        topology.load(path)
    line = text.splitlines().index("    buffers: {join: 12 parsecs}") + 1
    assert str(err.value).startswith(f"{path}:{line}: stages.cache.buffers.join: should be a size")


# ---- a frames ring ----------------------------------------------------------------------------


def test_a_frames_ring_keeps_its_byte_bound_by_dropping_the_oldest(kits, tmp_path):
    kit = kits("cache", tmp_path, "stages.cache.buffers.frames=10 MiB")
    for seq in range(8):  # arriving faster than the worker takes them: nothing drained
        kit.stage.receive("frames", "k", encode(schemas.FRAME, **big_frame(seq)))
    counters = kit.counters()
    assert counters["dropped.frames"] == 5  # 3 frames of 2.76 MB (+ msgpack) fit in 10 MiB
    assert 3 * FRAME_BYTES < counters["peak_bytes.frames"] <= 10 * MiB
    kit.drain()
    assert list(kit.stage.frames) == [big_frame(s)["frame_id"] for s in (5, 6, 7)]  # the newest


def test_a_frame_larger_than_its_ring_still_gets_through(kits, tmp_path):
    kit = kits("cache", tmp_path, "stages.cache.buffers.frames=1 MiB")
    for seq in range(3):
        kit.stage.receive("frames", "k", encode(schemas.FRAME, **big_frame(seq)))
    assert kit.counters()["dropped.frames"] == 2
    kit.drain()
    assert list(kit.stage.frames) == [big_frame(2)["frame_id"]]


# ---- the reliable inbox ---------------------------------------------------------------------------


def test_the_reliable_inbox_holds_its_sender_back_at_its_bound_and_drops_nothing(kits, tmp_path):
    kit = kits("annotator", tmp_path, "stages.annotator.buffers.inbox=7 MiB")
    items = [big_item(i) for i in range(6)]
    payloads = [encode(schemas.ITEM, **item) for item in items]
    sent = []

    def zenoh_thread():  # what a subscriber's callback does, on a thread of its own
        for payload in payloads:
            kit.stage.receive("items", "k", payload)
            sent.append(time.monotonic())

    feeder = threading.Thread(target=zenoh_thread, daemon=True)
    feeder.start()
    assert wait_for(lambda: kit.counters()["waited.inbox"] == 1, timeout=10)
    time.sleep(0.2)
    assert len(sent) == 2 and kit.stage.inbox.pending() == 2  # the third would pass 7 MiB
    while len(sent) < len(payloads) or kit.stage.inbox.pending():
        item = kit.stage.inbox.get(timeout=5)
        assert item is not None, "the feeder never got room"
        kit.stage.dispatch(*item)
    feeder.join(timeout=5)
    counters = kit.counters()
    assert counters["peak_bytes.inbox"] <= 7 * MiB and counters["waited.inbox"] >= 1
    assert counters["stored"] == 6 and not any(k.startswith("dropped") for k in counters)
    assert [a["item_id"] for a in kit.published("acks")] == [i["item_id"] for i in items]


def test_a_stopping_stage_releases_a_sender_waiting_for_room(kits, tmp_path):
    kit = kits("annotator", tmp_path, "stages.annotator.buffers.inbox=4 MiB")
    payloads = [encode(schemas.ITEM, **big_item(i)) for i in range(3)]
    feeder = threading.Thread(
        target=lambda: [kit.stage.receive("items", "k", p) for p in payloads], daemon=True
    )
    feeder.start()
    assert wait_for(lambda: kit.counters()["waited.inbox"] == 1, timeout=10)
    kit.stage.inbox.close()
    feeder.join(timeout=5)
    assert not feeder.is_alive()


# ---- the cache writer's join buffer -------------------------------------------------------------


def test_the_join_buffer_drops_its_oldest_frames_and_the_round_closes_counting_them_lost(
    kits, tmp_path
):
    kit = kits("cache", tmp_path, "stages.cache.buffers.join=16 MiB")
    for seq in range(10):  # frames ahead of their decisions: the buffer holds 6 of 2.76 MB
        kit.feed("frames", big_frame(seq))
    assert kit.counters()["join_dropped"] == 4 and kit.stage.frames_bytes <= 16 * MiB
    for seq in range(10):
        kit.feed("decisions", make.decision(seq=seq, cached=seq % 2 == 0, policy="threshold"))
    kit.feed("rounds", make.marker(frames=10, cached=5, decided=5, lost=0))  # closes at once
    closed = kit.published("closed")
    assert [c["items"] for c in closed] == [3], (kit.counters(), kit.logs())
    counters = kit.counters()
    assert counters["join_lost"] == 2 and "frames_missing" not in counters  # seq 0 and 2
    assert counters["peak_bytes.join"] <= 16 * MiB
    cache = layout.round_cache_path(layout.cache_dir(kit.topo.storage_root, "local"), "sampler", 0)
    items = read_round_cache(cache)
    assert [it.seq for it in items] == [4, 6, 8] and items[0].image == raw(4)
    assert any("2 cached frames were lost in the join buffer" in m for m in kit.logs())
    assert not kit.stage.frames and kit.stage.frames_bytes == 0  # the round's leftovers are gone


def test_a_closed_rounds_undecided_frames_leave_the_join_buffer(kits, tmp_path):
    kit = kits("cache", tmp_path)
    kit.feed("frames", big_frame(0))  # its decision is lost on the way
    kit.feed("frames", big_frame(1))
    kit.feed("decisions", make.decision(seq=1, policy="threshold"))
    kit.feed("rounds", make.marker(frames=2, cached=1, decided=1, lost=0))
    assert [c["items"] for c in kit.published("closed")] == [1]
    assert not kit.stage.frames and kit.stage.frames_bytes == 0


# ---- the web annotator's queue ------------------------------------------------------------------


def test_the_web_queue_refuses_past_its_bound_and_gives_up_undo_first(kits, tmp_path):
    kit = kits(
        "annotator",
        tmp_path,
        "stages.annotator.params.mode=web",
        "stages.annotator.buffers.queue=7 MiB",
    )
    items = [big_item(i) for i in range(4)]
    for item in items[:3]:
        kit.feed("items", item)
    counters = kit.counters()
    assert counters["queued"] == 2 and counters["queue_full"] == 1  # the third would pass 7 MiB
    assert not kit.published("acks"), "a refused item is not acknowledged: it comes again"
    assert any("items beyond it are not acknowledged" in m for m in kit.logs(logging.WARNING))
    desk = kit.stage.desk
    desk.label(items[0]["item_id"], 1)  # now in the undo history: its image is still held
    kit.tick()
    assert kit.counters()["bytes.queue"] == 2 * FRAME_BYTES
    kit.feed("items", items[2])  # its resend: the oldest undo entry makes room
    assert kit.counters()["queued"] == 3
    with pytest.raises(LookupError):
        desk.undo()
    kit.tick()
    assert kit.counters()["peak_bytes.queue"] <= 7 * MiB


# ---- the uploader -------------------------------------------------------------------------------


def test_the_uploader_queues_references_and_sends_full_size_images_read_back(kits, tmp_path):
    ITEMS = 16
    writer = RoundCacheWriter(
        layout.cache_dir(tmp_path / "harvestnet-run", "local"),
        robot="local",
        sampler="sampler",
        round_index=0,
    )
    for i in range(ITEMS):
        writer.add(
            CachedItem(
                frame_id=f"f{i}",
                seq=i,
                t_ns=1_000 + i,
                image=raw(i),
                image_format="raw",
                shape=tuple(SHAPE),
                truth=1,
                prediction={"label": 1, "confidences": [0.5, 0.5], "model_version": 0},
                decision={"score": 0.9, "threshold": 0.5, "params_version": 1, "policy": "t"},
            )
        )
    writer.close()
    tracemalloc.start()
    try:
        kit = kits("uploader", tmp_path)
        held, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert held < 1 * MiB, f"the queue of {ITEMS} raw 720p items holds references, not images"
    # Reading one raw item takes ~4 copies of it (its chunk, the JSON's base64, the image) and the
    # next one's chunk overlaps: measured 24 MB, where the whole cache's items would take ~100 MB.
    assert peak < 12 * FRAME_BYTES, f"{peak} bytes: the reader held more than an item at a time"
    kit.tick()
    sent = kit.published("items")
    assert sorted(m["image"] for m in sent) == sorted(raw(i) for i in range(ITEMS))
    assert all(m["shape"] == SHAPE and m["item_id"] == content_hash(m["image"]) for m in sent)


def test_a_restarted_inference_holds_early_frames_within_its_byte_bound(tmp_path):
    # restarted, with the cloud's model not replayed yet: frames wait for it, 3 MiB of them
    kit = StageKit(
        (ROOT / "topology.yaml").read_text(),
        "inference",
        tmp_path,
        overrides=["stages.inference.buffers={early: 3 MiB}"],
        restarts=1,
    )
    try:
        stage = kit.start()
        for seq in range(5):
            kit.feed("frames", make.frame(seq=seq, frame_id=f"f{seq}", image=bytes(MiB)))
        assert [m["seq"] for m in stage.early.items] == [2, 3, 4]  # the newest 3 MiB
        assert kit.counters()["dropped_waiting_for_feedback"] == 2
    finally:
        kit.close()
