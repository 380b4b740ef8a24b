"""The uploader's bandwidth limit, with the real uploader and annotator processes on a real router."""

import re
import signal
import sqlite3
import time

import numpy as np
from conftest import ROOT, start_stage, wait_for

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode_all, encode
from harvestnet.images import encode_image
from harvestnet.stages.testing import make
from harvestnet.storage import layout
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter, read_round_cache

RATE = 20_000  # bytes/s


def write_cache(storage, n: int, round_index: int = 0) -> tuple:
    writer = RoundCacheWriter(
        layout.cache_dir(storage, "local"),
        robot="local",
        sampler="sampler",
        round_index=round_index,
    )
    sizes = []
    for i in range(n):
        png = encode_image(
            np.random.default_rng((round_index, i)).integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "png",
        )
        sizes.append(len(png))
        writer.add(
            CachedItem(
                frame_id=f"f{i}",
                seq=i,
                t_ns=i,
                image=png,
                image_format="png",
                shape=None,
                truth=i % 4,
                prediction={"label": 0, "confidences": [1.0, 0, 0, 0], "model_version": 0},
                decision={
                    "score": 0.9,
                    "threshold": 0.5,
                    "params_version": 1,
                    "policy": "threshold",
                },
            )
        )
    return writer.close(), sizes


def test_a_bandwidth_limit_holds_the_upload_to_its_rate_and_loses_nothing(tmp_path, bus):
    cache, sizes = write_cache(tmp_path, 40)
    assert sum(sizes) > 5 * RATE  # long enough that the limit, not start-up, sets the pace
    overrides = [
        f"storage.root={tmp_path}",
        *bus.overrides,
        f"stages.uploader.params.max_bytes_per_s={RATE}",
    ]
    procs = [start_stage("annotator", overrides), start_stage("uploader", overrides)]
    try:
        assert wait_for(lambda: layout.uploaded_path(cache).exists(), timeout=60)
    finally:
        for p in procs:
            p.stop(timeout=30, sig=signal.SIGTERM)
    db = sqlite3.connect(layout.database_path(tmp_path))
    stored = [
        t for (t,) in db.execute("SELECT added_at FROM items WHERE round = 0 ORDER BY added_at")
    ]
    db.close()
    assert len(stored) == 40
    # One second's worth may go at once (the bucket), then the rate holds: storing the rest took at
    # least (bytes - burst) / rate, less a tick's slack.
    assert stored[-1] - stored[0] >= (sum(sizes) - RATE - max(sizes)) / RATE - 0.3, (
        stored[-1] - stored[0]
    )


def acked(cache) -> set[str]:
    acks = layout.acks_path(cache)
    return set(acks.read_text().splitlines()) if acks.exists() else set()


def test_uploads_survive_a_cloud_outage_and_kill_9_of_both_ends_and_store_each_item_once(
    tmp_path, bus
):
    caches = [write_cache(tmp_path, 30, round_index=r)[0] for r in (0, 1)]
    item_ids = {content_hash(it.image) for c in caches for it in read_round_cache(c)}
    # ~3 KB items at 15 KB/s: the upload spans several seconds, so the kills land in the middle of it
    overrides = [
        f"storage.root={tmp_path}",
        *bus.overrides,
        "stages.uploader.params.max_bytes_per_s=15000",
        "stages.uploader.params.resend_s=0.5",
    ]
    procs = {"uploader": start_stage("uploader", overrides)}
    try:
        time.sleep(
            3
        )  # the cloud is down: items go out, nobody acknowledges them, nothing is marked
        assert not any(acked(c) for c in caches)
        assert not any(layout.uploaded_path(c).exists() for c in caches)
        procs["annotator"] = start_stage("annotator", overrides)
        assert wait_for(lambda: len(acked(caches[0])) >= 5, timeout=60)
        for p in procs.values():  # robot and cloud die mid-upload, without a chance to clean up
            p.kill()
        before = acked(caches[0]) | acked(caches[1])
        assert before and not layout.uploaded_path(caches[1]).exists()
        procs = {name: start_stage(name, overrides) for name in ("annotator", "uploader")}
        assert wait_for(lambda: all(layout.uploaded_path(c).exists() for c in caches), timeout=90)
    finally:
        for p in procs.values():
            p.stop(timeout=30, sig=signal.SIGTERM)
    log = procs["uploader"].out
    assert re.search(
        r"round 0: queued round-00000\.mcap \(30 items, [1-9]\d* already acknowledged\)", log
    ), log
    db = sqlite3.connect(layout.database_path(tmp_path))
    rows = db.execute("SELECT id, round FROM items WHERE round >= 0").fetchall()
    db.close()
    assert sorted(i for i, _ in rows) == sorted(item_ids)  # every item, each once
    assert {r for _, r in rows} == {0, 1}
    assert all(
        acked(c) == {"", *(content_hash(it.image) for it in read_round_cache(c))} for c in caches
    )


def test_a_cache_of_thousands_of_items_goes_up_in_one_pass_with_its_acks_taken_between_sends(
    tmp_path, bus
):
    """An upload-everything round: 2,000 items. Read back one at a time (a 1 MB chunk decompressed
    per item) a pass outlasted resend_s, and the stage loop took in one ack a tick, so every item
    went out again each pass and the cache never finished. One read of the file a pass: up once,
    and hardly anything resent. resend_s is 10 s, so an annotator slowed by a busy machine (storing
    2,000 items) is not what makes items go again; at 10 s this guards the read path (a pass was
    28 s), not the stage loop's fairness, which has no test of its own yet."""
    n = 2000
    cache, _ = write_cache(tmp_path, n)
    overrides = [f"storage.root={tmp_path}", *bus.overrides, "stages.uploader.params.resend_s=10"]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    beats = bus.listen(
        keys.heartbeat_key(topo.pipeline, "local", "uploader"), schemas.HEARTBEAT, "state"
    )
    procs = [start_stage("annotator", overrides), start_stage("uploader", overrides)]
    try:
        assert wait_for(lambda: layout.uploaded_path(cache).exists(), timeout=120), len(
            acked(cache)
        )
        assert wait_for(lambda: beats and beats[-1]["counters"].get("caches_uploaded"), timeout=10)
    finally:
        for p in procs:
            p.stop(timeout=30, sig=signal.SIGTERM)
    counters = beats[-1]["counters"]
    assert counters["acked"] == n + 1, counters
    assert counters.get("resent", 0) < n / 10, counters
    db = sqlite3.connect(layout.database_path(tmp_path))
    assert db.execute("SELECT COUNT(*) FROM items WHERE round = 0").fetchone() == (n,)
    db.close()


def test_each_uploader_hears_only_its_own_robot_s_acks(tmp_path, bus):
    """A second robot's items reach the same annotator: their acks go to that robot's key, and the
    real uploader of robot `local` receives its own acks and none of the other's."""
    cache, _ = write_cache(tmp_path, 10)
    overrides = [f"storage.root={tmp_path}", *bus.overrides]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    uploader = topo.stages["uploader"]
    acks_key = topo.stages["annotator"].outputs["acks"]
    assert uploader.inputs["acks"] == [keys.robot_key(acks_key, "local")]
    heard: dict[str, int] = {"local": 0, "robot-2": 0}

    def count(robot):
        def on_payload(_key, payload):
            heard[robot] += len(decode_all(payload, schemas.ACK)[0])

        return on_payload

    for robot in heard:
        bus.on(keys.robot_key(acks_key, robot), count(robot))
    beats = bus.listen(
        keys.heartbeat_key(topo.pipeline, "local", "uploader"), schemas.HEARTBEAT, "state"
    )
    procs = [start_stage("annotator", overrides), start_stage("uploader", overrides)]
    try:
        assert wait_for(lambda: layout.uploaded_path(cache).exists(), timeout=60)
        # robot-2's uploader, played by the test on the same keys: a manifest and 5 items
        images = [encode_image(np.full((32, 32, 3), i, np.uint8), "png") for i in range(5)]
        ids = [content_hash(png) for png in images]
        manifests = bus.publisher(uploader.outputs["manifests"])
        items = bus.publisher(uploader.outputs["items"])
        manifests.put(encode(schemas.MANIFEST, **make.manifest(robot="robot-2", item_ids=ids)))
        for item_id, png in zip(ids, images):
            item = make.item(robot="robot-2", item_id=item_id, image=png, shape=[32, 32, 3])
            items.put(encode(schemas.ITEM, **item))
        assert wait_for(lambda: heard["robot-2"] == 6, timeout=30), (
            heard
        )  # 5 items and the manifest
        # a heartbeat after the last ack: the uploader took its own acks and never robot-2's
        assert wait_for(
            lambda: beats and beats[-1]["counters"].get("in.acks") == heard["local"], timeout=10
        ), (beats[-1]["counters"] if beats else None, heard)
        assert heard["local"] >= 11  # its 10 items and the manifest, at least once each
    finally:
        for p in procs:
            p.stop(timeout=30, sig=signal.SIGTERM)


def test_a_cache_of_a_round_the_run_does_not_have_is_left_as_it_is(tmp_path):
    """An earlier, longer run's cache on the same root: the cloud would drop its messages
    (bad_round) and the uploader resend them for ever; it is named once and left."""
    from harvestnet.stages.testing import StageKit

    write_cache(tmp_path, 2, round_index=0)
    old, _ = write_cache(tmp_path, 2, round_index=9)
    kit = StageKit(
        (ROOT / "topology.yaml").read_text(),
        "uploader",
        tmp_path,
        overrides=[f"storage.root={tmp_path}", "rounds.count=2"],
    )
    kit.start()
    try:
        kit.tick()
        kit.stage._scan()  # a rescan names it no second time
        assert {m["round"] for m in kit.published("manifests")} == {0}
        assert len([m for m in kit.logs() if "this run has rounds 0-1" in m]) == 1
        assert old.exists() and not layout.uploaded_path(old).exists()
    finally:
        kit.close()
