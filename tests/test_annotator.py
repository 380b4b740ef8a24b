"""The annotator's teacher mode: a larger model's predictions become the labels, through the pipeline."""

import sqlite3

import numpy as np
import pytest
import torch
from conftest import ROOT, launch

from harvestnet import perception, scenario
from harvestnet.images import decode_image
from harvestnet.storage import layout
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.round_cache import read_round_cache


@pytest.mark.integration
def test_teacher_mode_labels_the_harvest_with_the_teachers_predictions(tmp_path, router_endpoint):
    torch.manual_seed(0)
    teacher = perception.build("small_cnn", len(scenario.CLASSES))
    images, labels = scenario.bootstrap_set(
        scenario.ScenarioConfig(seed=99), per_class=80, target_count=80
    )
    perception.train(
        teacher, images, labels, epochs=2, seed=0
    )  # a weak teacher: its labels differ from truth
    torch.save(teacher.state_dict(), tmp_path / "teacher.pt")

    overrides = [
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{router_endpoint}]",
        "rounds.count=2",
        "rounds.frames_per_round=300",
        "stages.trainer.params.epochs_bootstrap=5",
        "stages.trainer.params.epochs=2",
        "stages.annotator.params.mode=teacher",
        f"stages.annotator.params.teacher={{weights: {tmp_path / 'teacher.pt'}, num_classes: 4}}",
    ]
    run = launch("topology.yaml", *sum((["--set", o] for o in overrides), []), timeout=600)
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]

    db = sqlite3.connect(layout.database_path(tmp_path / "run"))
    rows = db.execute(
        "SELECT image, image_format, shape, label, annotator, id FROM items WHERE round >= 0"
    ).fetchall()
    db.close()
    assert rows, "nothing was harvested"
    assert {r[4] for r in rows} == {"teacher:teacher.pt"}
    harvested = np.stack([decode_image(r[0], r[1]) for r in rows])
    expected, _, _ = perception.predict(teacher.eval(), harvested)
    assert [r[3] for r in rows] == expected.tolist()
    # ... and not the truth that rode along (kept in the robot's caches), which ground-truth mode would store
    truth = {
        content_hash(it.image): it.truth
        for path in layout.cache_dir(tmp_path / "run", "local").glob("*/*.mcap")
        for it in read_round_cache(path)
    }
    assert any(truth[r[5]] != r[3] for r in rows)


def test_teacher_mode_needs_a_teacher():
    from pydantic import ValidationError

    from harvestnet.stages.annotator import Params

    with pytest.raises(ValidationError, match="needs a `teacher` model"):
        Params(mode="teacher")


def test_an_item_that_would_poison_the_dataset_is_refused_and_the_rest_stored(tmp_path):
    """Issue 24: one stored item with a bad image or label failed every training after it. Each
    kind is refused at the port, counted, logged once and not acknowledged; good items go on."""
    from harvestnet.images import MAX_PIXELS, encode_image
    from harvestnet.stages.testing import StageKit, make
    from harvestnet.storage.dataset import Dataset

    kit = StageKit((ROOT / "topology.yaml").read_text(), "annotator", tmp_path)
    kit.start()

    good = [encode_image(np.full((8, 8, 3), i, np.uint8), "png") for i in range(3)]
    big = encode_image(np.zeros((64, 64, 3), np.uint8), "png")
    # a PNG header that claims more pixels than any camera has (its body is not even there)
    side = int(MAX_PIXELS**0.5) + 1
    bomb = good[0][:16] + side.to_bytes(4, "big") * 2 + good[0][24:]
    hostile = [
        make.item(item_id=content_hash(b"\x89PNG not really"), image=b"\x89PNG not really"),
        make.item(item_id=content_hash(big), image=big, shape=[8, 8, 3]),  # says 8x8, is 64x64
        make.item(item_id=content_hash(bomb), image=bomb, shape=[]),
        make.item(item_id=content_hash(good[1]), image=good[1], truth=99),  # no such class
        make.item(item_id=content_hash(good[2]), image=good[2], truth=-1),
        make.item(item_id="0" * 64, image=good[0]),  # corrupted in transit
    ]
    kit.feed("items", *hostile, *(make.item(item_id=content_hash(g), image=g) for g in good))
    kit.drain()
    acked = [a["item_id"] for a in kit.published("acks")]
    assert acked == [content_hash(g) for g in good], "only the good ones, once each"
    counters = kit.counters()
    assert (counters["bad_image"], counters["unknown_label"], counters["hash_mismatch"]) == (
        3,
        2,
        1,
    )
    warnings = [m for m in kit.logs() if "not stored" in m]
    assert len(warnings) == 2, warnings  # once per kind, the first one's reason
    assert "bytes are not a png image" in warnings[0] and "label 99" in warnings[1]
    kit.stop()
    db = Dataset(kit.topo.cloud_database)
    try:
        assert db.count(round_index=0) == 3
        images, labels, _ = db.arrays(["train", "val"], size=(32, 32))  # what training reads
        assert len(images) and set(labels) <= set(range(len(scenario.CLASSES)))
    finally:
        db.close()
