import csv
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from harvestnet.images import decode_image, encode_image
from harvestnet.stages.testing import make
from harvestnet.storage.database import Database
from harvestnet.storage.dataset import Dataset, content_hash, harvest_fields


def images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 6, 5, 3), dtype=np.uint8)


def harvested(rgb: np.ndarray, label: int, round_index: int = 0, **extra) -> dict:
    return dict(
        image=encode_image(rgb, "png"),
        image_format="png",
        label=label,
        round_index=round_index,
        robot="robot-1",
        annotator="oracle",
        **extra,
    )


@pytest.fixture
def dataset(new_database):
    """A dataset in each engine: a SQLite file, and a database on a real PostgreSQL server."""
    ds = Dataset(new_database())
    yield ds
    ds.close()


def test_wal_mode_and_busy_timeout(tmp_path):
    dataset = Dataset(tmp_path / "data.sqlite")
    conn = sqlite3.connect(tmp_path / "data.sqlite")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
    conn.close()
    assert dataset._db.execute("PRAGMA busy_timeout").fetchone()[0] > 0
    assert dataset._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    dataset.close()


def test_add_is_idempotent_by_content(dataset):
    item = harvested(images(1)[0], label=2)
    item_id, inserted = dataset.add(**item)
    assert (item_id, inserted) == (content_hash(item["image"]), True)
    version = dataset.version()
    # The resent item (even with another label) is stored once, untouched.
    assert dataset.add(**{**item, "label": 0}) == (item_id, False)
    assert dataset.count() == 1
    assert dataset.version() == version
    _, labels, ids = dataset.arrays(["train", "val"])
    assert ids == [item_id] and labels.tolist() == [2]


def test_add_many_counts_new_items_and_versions_grow(dataset):
    batch = [harvested(rgb, label=i % 3) for i, rgb in enumerate(images(5))]
    assert dataset.add_many(batch) == 5
    v1 = dataset.version()
    assert dataset.add_many(batch[3:] + [harvested(images(1, seed=9)[0], label=1)]) == 1
    assert dataset.version() > v1
    assert dataset.count(round_index=0) == 6 and dataset.count(source="harvest") == 6
    assert dataset.count(["train", "val"], round_index=0, source="harvest") == 6
    assert dataset.count("train", round_index=0) + dataset.count("val", source="harvest") == 6
    assert dataset.count(round_index=1) == 0


def test_contains_and_labels(dataset):
    batch = [harvested(rgb, label=i) for i, rgb in enumerate(images(3))]
    ids = [dataset.add(**item)[0] for item in batch[:2]]
    missing = content_hash(batch[2]["image"])
    assert dataset.contains(ids[0]) and not dataset.contains(missing)
    assert dataset.labels(ids + [missing]) == {ids[0]: 0, ids[1]: 1}


def test_failed_batch_leaves_nothing_behind(dataset):
    batch = [harvested(rgb, label=0) for rgb in images(4)]
    batch[2] = {**batch[2], "image_format": "gif"}
    with pytest.raises(ValueError):
        dataset.add_many(batch)
    assert dataset.count() == 0 and dataset.version() == 0


def test_split_is_deterministic_and_near_val_fraction(new_database):
    rgbs = images(400, seed=1)
    first, second = Dataset(new_database()), Dataset(new_database(), val_fraction=0.2)
    first.add_many(harvested(rgb, 0) for rgb in rgbs)
    second.add_many(harvested(rgb, 0) for rgb in rgbs[::-1])
    val_ids = first.arrays("val")[2]
    assert sorted(val_ids) == sorted(second.arrays("val")[2])
    assert all(int(i[:8], 16) % 1000 < 200 for i in val_ids)
    assert 0.14 < first.count("val") / 400 < 0.26
    assert first.count("train") + first.count("val") == 400
    first.close()
    second.close()


def test_harvested_frames_of_one_track_land_on_one_side(dataset):
    # 40 tracks of 5 near-copies each: a track's frames share a split, and the tracks spread over both.
    rgbs = images(200, seed=2)
    dataset.add_many(harvested(rgb, 0, track=f"00025/{i // 5:05d}") for i, rgb in enumerate(rgbs))
    split_of = {
        item_id: split for split in ("train", "val") for item_id in dataset.arrays(split)[2]
    }
    tracks: dict[int, set[str]] = {}
    for i, rgb in enumerate(rgbs):
        tracks.setdefault(i // 5, set()).add(split_of[content_hash(encode_image(rgb, "png"))])
    assert all(len(splits) == 1 for splits in tracks.values())
    assert 2 <= sum(splits == {"val"} for splits in tracks.values()) <= 16


def test_explicit_split_and_test_split_only_via_add_test_set(dataset):
    rgbs = images(3)
    dataset.add(**harvested(rgbs[0], 1, split="val"))
    assert dataset.count("val") == 1
    with pytest.raises(ValueError):
        dataset.add(**harvested(rgbs[1], 1, split="test"))
    with pytest.raises(ValueError):
        dataset.add_many([harvested(rgbs[1], 1, split="test")])
    with pytest.raises(ValueError):
        dataset.add(**harvested(rgbs[1], 1, split="holdout"))
    assert dataset.count() == 1


def test_test_set_never_in_train_or_val(dataset):
    test_images, test_labels = images(20, seed=2), np.arange(20) % 4
    assert dataset.add_test_set(test_images, test_labels) == 20
    assert dataset.add_test_set(test_images, test_labels) == 0
    dataset.bootstrap(images(10, seed=3), np.zeros(10, dtype=np.int64))
    # A harvested copy of a test image is ignored: it stays a test item only.
    assert dataset.add(**harvested(test_images[0], 3))[1] is False

    _, _, train_val_ids = dataset.arrays(("train", "val"))
    x, y, test_ids = dataset.arrays("test")
    assert len(train_val_ids) == 10 and not set(train_val_ids) & set(test_ids)
    assert (
        np.array_equal(x, test_images)
        and y.dtype == np.int64
        and y.tolist() == test_labels.tolist()
    )
    assert dataset.count("test") == 20
    assert [r["round"] for r in dataset.rounds_summary()] == [-1]
    assert dataset.rounds_summary()[0]["items"] == 10


def test_bootstrap_is_idempotent_and_round_minus_one(dataset):
    x, y = images(12, seed=4), np.arange(12) % 3
    assert dataset.bootstrap(x, y) == 12
    assert dataset.bootstrap(x, y) == 0
    assert dataset.count(round_index=-1, source="bootstrap") == 12
    xs, ys, ids = dataset.arrays(["train", "val"])
    assert (
        np.array_equal(xs, x) and ys.tolist() == y.tolist() and len(set(ids)) == 12
    )  # insertion order


def test_bootstrap_groups_land_whole_in_train_or_val(dataset):
    # class 0: 10 tracks of 6 frames, 2 go to val; class 1: 2 tracks, round(0.4) = 0 go to val;
    # class 2: one track, which must stay trainable even where the fraction would round up
    labels = np.array([0] * 60 + [1] * 12 + [2] * 6)
    groups = [f"a{i // 6}" for i in range(60)] + [f"b{i // 6}" for i in range(12)] + ["c"] * 6
    assert dataset.bootstrap(images(len(labels), seed=9), labels, groups=groups) == len(labels)
    split_of = {i: s for s in ("train", "val") for i in dataset.arrays(s)[2]}
    _, _, ids = dataset.arrays(["train", "val"])
    by_group: dict[str, set[str]] = {}
    for item_id, group in zip(ids, groups):  # insertion order is the arrays' order
        by_group.setdefault(group, set()).add(split_of[item_id])
    assert all(len(s) == 1 for s in by_group.values())
    assert sum(s == {"val"} for g, s in by_group.items() if g.startswith("a")) == 2
    assert by_group["b0"] == by_group["b1"] == by_group["c"] == {"train"}
    with pytest.raises(ValueError, match="groups"):
        dataset.bootstrap(images(3, seed=10), np.zeros(3), groups=["x"])


def test_raw_and_jpeg_images_decode(dataset):
    rgb = images(2, seed=5)
    dataset.add(
        image=encode_image(rgb[0], "raw"),
        image_format="raw",
        shape=rgb[0].shape,
        label=1,
        round_index=2,
        robot="r",
        annotator="a",
        split="train",
    )
    dataset.add(
        image=encode_image(rgb[1], "jpeg"),
        image_format="jpeg",
        label=0,
        round_index=2,
        robot="r",
        annotator="a",
        split="train",
    )
    x, y, _ = dataset.arrays("train")
    assert np.array_equal(x[0], rgb[0]) and x.shape == (2, 6, 5, 3) and y.tolist() == [1, 0]
    with pytest.raises(ValueError):
        dataset.add(
            image=b"123", image_format="raw", label=0, round_index=2, robot="r", annotator="a"
        )


def test_empty_split_arrays(dataset):
    x, y, ids = dataset.arrays("val")
    assert x.shape == (0, 0, 0, 3) and y.shape == (0,) and ids == []


def test_two_connections_see_each_others_commits(new_database):
    where = new_database()
    writer, reader = Dataset(where), Dataset(where)
    rgbs = images(3, seed=6)
    writer.add(**harvested(rgbs[0], 0))
    assert reader.count() == 1
    reader.add(**harvested(rgbs[1], 1))
    assert writer.count() == 2 and writer.version() == reader.version()

    # A write transaction held open elsewhere neither blocks the reader nor shows it uncommitted rows.
    other = Database(where)
    with pytest.raises(RuntimeError), other.transaction():
        other.execute("DELETE FROM items")
        assert reader.count() == 2
        raise RuntimeError("roll back")
    assert reader.count() == 2
    other.close()
    writer.close()
    reader.close()


def test_rounds_summary(dataset):
    rgbs = images(6, seed=7)
    dataset.bootstrap(rgbs[:2], np.array([0, 1]))
    dataset.add_many(
        [
            harvested(rgbs[2], 1, round_index=0),
            harvested(rgbs[3], 1, round_index=0),
            harvested(rgbs[4], 2, round_index=1),
        ]
    )
    assert dataset.rounds_summary() == [
        {"round": -1, "items": 2, "labels": {0: 1, 1: 1}},
        {"round": 0, "items": 2, "labels": {1: 2}},
        {"round": 1, "items": 1, "labels": {2: 1}},
    ]


def test_export_tree(dataset, tmp_path):
    rgbs = images(4, seed=8)
    dataset.add(**harvested(rgbs[0], 0, split="train"))
    dataset.add(**harvested(rgbs[1], 1, split="val"))
    dataset.add(
        image=encode_image(rgbs[2], "raw"),
        image_format="raw",
        shape=(6, 5, 3),
        label=1,
        round_index=0,
        robot="r",
        annotator="a",
        split="train",
    )
    dataset.add_test_set(rgbs[3:], np.array([2]), image_format="jpeg")
    out = tmp_path / "export"
    assert dataset.export(out, class_names=["cat", "dog", "cow"]) == 4
    exported = sorted(p.relative_to(out) for p in out.rglob("*.*g"))
    files = sorted(p.parent.as_posix() + "/" + p.suffix for p in exported)
    assert files == ["test/2-cow/.jpg", "train/0-cat/.png", "train/1-dog/.png", "val/1-dog/.png"]
    raw_file = next((out / "train" / "1-dog").iterdir())
    assert np.array_equal(decode_image(raw_file.read_bytes(), "png"), rgbs[2])
    assert raw_file.stem == content_hash(encode_image(rgbs[2], "raw"))
    assert (out / "classes.txt").read_text() == "cat\ndog\ncow\n"
    with open(out / "manifest.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(Path(r["path"]) for r in rows) == exported
    raw = next(r for r in rows if r["path"] == raw_file.relative_to(out).as_posix())
    assert (raw["label"], raw["class"], raw["split"], raw["round"], raw["robot"]) == (
        "1",
        "dog",
        "train",
        "0",
        "r",
    )
    assert dataset.export(tmp_path / "numbered") == 4
    assert (tmp_path / "numbered" / "train" / "0").is_dir()
    assert (tmp_path / "numbered" / "classes.txt").read_text() == "0\n1\n2\n"


def test_the_first_stage_to_open_it_creates_its_folder(tmp_path):
    ds = Dataset(tmp_path / "cloud" / "new" / "dataset.sqlite")
    assert ds.count() == 0
    ds.close()


def test_arrays_of_some_robots_hold_their_harvest_and_d0(dataset):
    # a θ per robot (threshold_tuner `robots:`) is fitted on that robot's harvest plus D0
    dataset.bootstrap(images(4, seed=7), np.zeros(4))
    pics = images(6, seed=8)
    for i, rgb in enumerate(pics):
        dataset.add(**{**harvested(rgb, label=1), "robot": f"robot-{i % 3 + 1}"})
    _, labels, ids = dataset.arrays(["train", "val"], robots=["robot-2"])
    assert labels.tolist() == [0, 0, 0, 0, 1, 1]
    assert set(ids) - {content_hash(encode_image(pics[i], "png")) for i in (1, 4)} == set(
        dataset.arrays(["train", "val"], robots=[])[2]
    )  # robots=[]: D0 alone
    assert len(dataset.arrays(["train", "val"])[2]) == 10  # None: everyone's


def test_a_harvested_item_keeps_what_the_robot_said_of_it(dataset):
    msg = make.item(
        sampler="sampler-2",
        track="clip-3",
        prediction={"label": 2, "confidences": [0.1, 0.2, 0.7]},
    )
    item_id, _ = dataset.add(**harvest_fields(msg), label=1, annotator="web:annotator")
    row = next(dataset.items())
    assert row["id"] == item_id and row["sampler"] == "sampler-2" and row["track"] == "clip-3"
    assert row["prediction"] == 2 and row["confidence"] == pytest.approx(0.7)
    bare = harvest_fields(make.item(item_id="other", round=1, prediction={}))
    assert (bare["prediction"], bare["confidence"], bare["track"]) == (None, None, None)


def test_a_dataset_of_an_earlier_version_gains_the_new_columns_and_keeps_its_rows(tmp_path):
    path = tmp_path / "dataset.sqlite"
    old = sqlite3.connect(path)
    old.executescript(
        "CREATE TABLE items (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE,"
        " image BLOB NOT NULL, image_format TEXT NOT NULL, shape TEXT, label INTEGER NOT NULL,"
        " split TEXT NOT NULL, round INTEGER NOT NULL, robot TEXT NOT NULL,"
        " annotator TEXT NOT NULL, source TEXT NOT NULL, added_at REAL NOT NULL);"
        " INSERT INTO items VALUES (1, 'a', x'00', 'png', NULL, 0, 'train', 0, 'r', 'gt', 'harvest', 0);"
    )
    old.commit()
    old.close()
    ds = Dataset(path)
    assert ds.count() == 1
    ds.add(**harvested(images(1)[0], 1, sampler="s"))
    rows = list(ds.items())
    assert [(r["id"], r["sampler"]) for r in rows] == [("a", None), (rows[1]["id"], "s")]
    ds.close()


def test_a_row_no_model_can_learn_from_is_quarantined_once_and_training_goes_on(dataset, caplog):
    """Issue 24: one poisoned row (stored before the annotator checked items) failed every
    training after it. Now it is set aside with its reason, logged once, and kept."""
    good = [dataset.add(**harvested(rgb, label=1), split="train")[0] for rgb in images(3)]
    undecodable = dataset.add(
        **{**harvested(images(1, 1)[0], label=1), "image": b"\x89PNG not an image"},
        split="train",
    )[0]
    no_class = dataset.add(**harvested(images(1, 2)[0], label=99), split="train")[0]
    for _ in range(2):  # the second reading finds them set aside, and says nothing
        with caplog.at_level("WARNING", logger="harvestnet.storage.dataset"):
            got, labels, ids = dataset.arrays("train", classes=4)
        assert ids == good and got.shape == (3, 6, 5, 3) and labels.tolist() == [1, 1, 1]
    assert [r.getMessage().split(" quarantined")[0] for r in caplog.records] == [
        f"item {undecodable}",
        f"item {no_class}",
    ]
    reasons = dataset.quarantined()
    assert reasons[no_class] == "label 99 is none of the 4 classes"
    assert "not a decodable png image" in reasons[undecodable]
    assert dataset.count("train") == 5 and dataset.contains(undecodable)  # kept, not retried
