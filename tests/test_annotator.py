"""The annotator's teacher mode: a larger model's predictions become the labels, through the pipeline."""

import sqlite3

import numpy as np
import pytest
import torch
from conftest import launch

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
