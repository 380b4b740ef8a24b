"""The uploader's bandwidth limit, with the real uploader and annotator processes on a real router."""
import sqlite3

import numpy as np

from conftest import wait_for
from harvestnet import topology
from harvestnet.bus.session import open_router
from harvestnet.images import encode_image
from harvestnet.storage import layout
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter
from test_runtime import ROOT, start_stage

RATE = 20_000  # bytes/s


def write_cache(storage, n: int) -> tuple:
    writer = RoundCacheWriter(layout.cache_dir(storage, "local"), robot="local", sampler="sampler", round_index=0)
    sizes = []
    for i in range(n):
        png = encode_image(np.random.default_rng(i).integers(0, 256, (32, 32, 3), dtype=np.uint8), "png")
        sizes.append(len(png))
        writer.add(CachedItem(frame_id=f"f{i}", seq=i, t_ns=i, image=png, image_format="png", shape=None, truth=i % 4,
                              prediction={"label": 0, "confidences": [1.0, 0, 0, 0], "model_version": 0},
                              decision={"score": 0.9, "threshold": 0.5, "params_version": 1, "policy": "threshold"}))
    return writer.close(), sizes


def test_a_bandwidth_limit_holds_the_upload_to_its_rate_and_loses_nothing(tmp_path, router_endpoint):
    cache, sizes = write_cache(tmp_path, 40)
    assert sum(sizes) > 5 * RATE  # long enough that the limit, not start-up, sets the pace
    overrides = [f"storage.root={tmp_path}", f"zenoh.router.listen=[{router_endpoint}]",
                 f"stages.uploader.params.max_bytes_per_s={RATE}"]
    router = open_router(topology.load(ROOT / "topology.yaml", overrides))
    procs = [start_stage(overrides, "annotator"), start_stage(overrides, "uploader")]
    try:
        assert wait_for(lambda: cache.with_name(cache.name + ".uploaded").exists(), timeout=60)
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=30)
        router.close()
    db = sqlite3.connect(layout.dataset_path(tmp_path))
    stored = [t for (t,) in db.execute("SELECT added_at FROM items WHERE round = 0 ORDER BY added_at")]
    db.close()
    assert len(stored) == 40
    # One second's worth may go at once (the bucket), then the rate holds: storing the rest took at
    # least (bytes - burst) / rate, less a tick's slack.
    assert stored[-1] - stored[0] >= (sum(sizes) - RATE - max(sizes)) / RATE - 0.3, stored[-1] - stored[0]
