"""The whole loop, end to end: the default topology through real processes and a real Zenoh router."""

import json
import threading
from collections import Counter

import pytest
import yaml
from conftest import ROOT, launch, listen, logged, sets
from mcap.reader import make_reader
from source_files import clip_tree, gtsrb_like

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.images import decode_image
from harvestnet.sources import FolderSpec
from harvestnet.storage import layout
from harvestnet.storage.dataset import Dataset, content_hash
from harvestnet.storage.models import ModelRegistry
from harvestnet.storage.round_cache import read_round_cache
from harvestnet.tools import console

ROUNDS, FRAMES, N_CACHE = 4, 600, 40


@pytest.mark.integration
def test_default_topology_closes_the_loop(tmp_path, router_endpoint):
    overrides = [
        f"rounds.count={ROUNDS}",
        f"rounds.frames_per_round={FRAMES}",
        f"storage.root={tmp_path}",
        f"zenoh.router.listen=[{router_endpoint}]",
        f"stages.sampler.params.cache_size={N_CACHE}",
    ]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    decisions, stop = [], threading.Event()
    listener = threading.Thread(
        target=listen,
        args=(
            router_endpoint,
            topo.stages["sampler"].outputs["decisions"],
            schemas.DECISION,
            decisions,
            stop,
        ),
    )
    listener.start()
    try:
        run = launch(
            "topology.yaml", "--quiet", *sum((["--set", o] for o in overrides), []), timeout=600
        )
    finally:
        stop.set()
        listener.join()
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    assert "[launch] all 8 stages up" in out
    # --quiet: no stage's INFO line on the console, all of them in its log
    assert not [line for line in run.stdout.splitlines() if console.level_of(line) == "INFO"]
    assert "INFO" in (tmp_path / "logs" / "trainer.log").read_text()
    # the round table again, whole, just before the summary
    lines = run.stdout.splitlines()
    summary = next(i for i, line in enumerate(lines) if line.startswith("Summary:"))
    table = lines[summary - ROUNDS - 3 : summary - 1]  # a blank line before the summary
    assert table[0].startswith("[round] round model") and len(table) == ROUNDS + 2, lines[-20:]
    assert [row.split()[1] for row in table[1:]] == ["D0", *map(str, range(ROUNDS))]

    report = json.loads((tmp_path / "report.json").read_text())
    assert sorted(int(r) for r in report["rows"]) == list(range(-1, ROUNDS)), (
        "every round completed"
    )

    # every cache file is valid MCAP with at most N_cache frames, and its round's frames were seen
    caches = layout.round_caches(layout.cache_dir(tmp_path, "local") / "sampler")
    assert [c.name for c in caches] == [f"round-{r:05d}.mcap" for r in range(ROUNDS)]
    cached_ids = {}
    for r, path in enumerate(caches):
        with open(path, "rb") as f:
            images = [
                m for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/camera/image"
            ]
        items = read_round_cache(path)
        assert len(images) == len(items) <= N_CACHE
        assert report["rows"][str(r)]["caches"]["sampler"]["items"] == len(items)
        cached_ids[r] = {content_hash(it.image) for it in items}
        assert layout.uploaded_path(path).exists()
    assert sum(map(len, cached_ids.values())) > 0, "the sampler cached nothing at all"

    # the dataset grew by exactly what was cached (items are keyed by content)
    ds = Dataset(layout.database_path(tmp_path))
    for r in range(ROUNDS):
        assert ds.count(round_index=r) == len(
            cached_ids[r] - set().union(*(cached_ids[q] for q in range(r)))
        )
    assert all(ds.contains(i) for ids in cached_ids.values() for i in ids)
    ds.close()

    # one model per round after the bootstrap
    assert ModelRegistry(layout.database_path(tmp_path)).versions() == list(range(ROUNDS + 1))

    # each decision records the θ version it used; round r ran θ fitted after round r-1
    by_round = {}
    for d in decisions:
        by_round.setdefault(d["round"], set()).add((d["params_version"], d["model_version"]))
    assert sorted(by_round) == list(range(ROUNDS))
    assert [by_round[r] for r in range(ROUNDS)] == [{(r + 1, r)} for r in range(ROUNDS)]
    assert len(decisions) == ROUNDS * FRAMES

    # the loop learns: the model after the last round finds the target better than f^0 and than
    # the model after round 0
    f1 = [report["rows"][str(r)]["metrics"]["target_f1"] for r in range(-1, ROUNDS)]
    assert f1[-1] > max(f1[0], f1[1]), out[-3000:]


@pytest.mark.integration
def test_a_folder_source_s_tracks_ride_to_the_dataset_and_keep_each_track_on_one_side(
    tmp_path, router_endpoint
):
    gtsrb_like(
        tmp_path / "tree", [12, 12, 12], frames=10
    )  # every frame its own colour, so its own bytes
    source = (
        f"{{kind: folder, root: {tmp_path / 'tree'}, targets: ['00002'], prevalence: [0.3], split: stream, "
        "fractions: {bootstrap: 0.25, test: 0.25, stream: 0.5}, size: 16}"
    )
    overrides = [
        "rounds.count=2",
        "rounds.frames_per_round=100",
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{router_endpoint}]",
        f"stages.source.params.source={source}",
        # random: a cache of most of the round, so each track brings several frames
        "stages.sampler.params={policy: random, targets: [2], cache_size: 60, seed: 1}",
        "stages.trainer.params={arch: small_cnn, targets: [2], bootstrap_per_class: 20, "
        "bootstrap_target_tracks: 1, test_per_class: 20, epochs_bootstrap: 2, epochs: 1}",
        "stages.tuner.params.targets=[2]",
    ]
    run = launch("topology.yaml", *sum((["--set", o] for o in overrides), []), timeout=600)
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]

    track_of = {}
    for path in layout.round_caches(layout.cache_dir(tmp_path / "run", "local") / "sampler"):
        for it in read_round_cache(path):
            assert it.track is not None and it.track.startswith(f"{it.truth:05d}/"), (
                it.track
            )  # the frame's own track
            track_of[content_hash(it.image)] = it.track
    ds = Dataset(layout.database_path(tmp_path / "run"))
    split_of = {
        i: split
        for split in ("train", "val")
        for i in ds.arrays(split, size=16)[2]  # D^0 at the model's 32x32, the harvest at 16x16
        if i in track_of
    }
    ds.close()
    assert split_of.keys() == track_of.keys()  # every cached frame was stored
    splits_of_track = {}
    for item_id, split in split_of.items():
        splits_of_track.setdefault(track_of[item_id], set()).add(split)
    assert (
        sum(n > 1 for n in Counter(track_of.values()).values()) >= 5
    )  # tracks cached several times
    assert all(len(s) == 1 for s in splits_of_track.values()), splits_of_track
    assert {"train", "val"} <= set().union(*splits_of_track.values())


@pytest.mark.integration
def test_720p_clips_go_through_all_eight_stages_at_full_size(tmp_path, router_endpoint):
    levels = clip_tree(tmp_path / "clips", clips=4, n=20)  # 1280x720 at 25 fps, 0.8 s each
    clip_tree(tmp_path / "held_out", clips=1, n=20, first=8)
    spec = (
        f"{{kind: folder, root: {tmp_path / 'clips'}, split: stream, "
        "fractions: {bootstrap: 0.5, stream: 0.5}, size: null}"
    )
    overrides = [
        "rounds.count=2",
        "rounds.frames_per_round=40",
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{router_endpoint}]",
        f"stages.source.params={{source: {spec}, encoding: jpeg}}",
        "stages.sampler.params={policy: random, targets: [1], cache_size: 10, seed: 1}",
        f"stages.trainer.params={{targets: [1], test_dir: {tmp_path / 'held_out'}, "
        "bootstrap_per_class: 40, bootstrap_target_tracks: 2, test_per_class: 20, "
        "epochs_bootstrap: 2, epochs: 1}",
        "stages.tuner.params.targets=[1]",
    ]
    run = launch("topology.yaml", *sets(overrides), timeout=600)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]

    cached = [
        it
        for path in layout.round_caches(layout.cache_dir(tmp_path / "run", "local") / "sampler")
        for it in read_round_cache(path)
    ]
    assert len(cached) == 2 * 10
    assert {decode_image(it.image, it.image_format).shape for it in cached} == {(720, 1280, 3)}
    ds = Dataset(layout.database_path(tmp_path / "run"))
    try:
        rows = ds._db.execute("SELECT source, image, image_format FROM items").fetchall()
    finally:
        ds.close()
    harvest = [decode_image(image, fmt) for source, image, fmt in rows if source == "harvest"]
    assert len(harvest) == len(cached) and {im.shape for im in harvest} == {(720, 1280, 3)}

    # D^0: every frame of the bootstrap split's clips, and only theirs (each clip its own grey)
    tree = FolderSpec.model_validate(yaml.safe_load(spec)).tree(tmp_path)
    bootstrap_clips = {e.track for e in tree.split({"bootstrap": 0.5, "stream": 0.5})["bootstrap"]}
    d0 = [decode_image(image, fmt) for source, image, fmt in rows if source == "bootstrap"]
    assert len(d0) == 2 * 2 * 20 and logged(out, "trainer", "INFO", "pre-training f^0 on D^0: 80")
    bootstrap_levels = {levels[t] for t in bootstrap_clips}
    assert {
        min(bootstrap_levels, key=lambda v: abs(v - im.mean())) for im in d0
    } == bootstrap_levels
    assert all(min(abs(v - im.mean()) for v in bootstrap_levels) < 6 for im in d0)
