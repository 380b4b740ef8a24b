"""harvestnet-dataset as a user runs it: a real process on a real SQLite dataset and model registry."""

import json
import subprocess
import sys

import numpy as np
from conftest import ROOT
from rosbags.rosbag2 import Reader

from harvestnet import ros2
from harvestnet.images import decode_image, encode_image
from harvestnet.sources.rosbag import RosbagSource
from harvestnet.storage import layout
from harvestnet.storage.dataset import Dataset
from harvestnet.storage.models import ModelRegistry


def tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "harvestnet.tools.dataset", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def make_run(root, classes=("road", "vehicle", "road_work"), where=None):
    """A run's cloud database: in the storage root's file, or `where` (a server's URL)."""
    where = where or layout.database_path(root)
    rng = np.random.default_rng(0)
    rgbs = rng.integers(0, 256, size=(5, 8, 8, 3), dtype=np.uint8)
    ds = Dataset(where)
    ds.bootstrap(rgbs[:2], np.array([0, 1]))
    ds.add(
        image=encode_image(rgbs[2], "png"),
        image_format="png",
        label=2,
        round_index=0,
        robot="r1",
        annotator="ground_truth",
    )
    ds.add(
        image=encode_image(rgbs[3], "jpeg"),
        image_format="jpeg",
        label=2,
        round_index=1,
        robot="r1",
        annotator="ground_truth",
    )
    ds.add_test_set(rgbs[4:], np.array([1]))
    ds.close()
    if classes:
        registry = ModelRegistry(where)
        registry.save(1, b"model", {"classes": list(classes)})
        registry.save(2, b"model v2", {"classes": list(classes), "through_round": 1})
        registry.close()
    return rgbs


def test_export_names_classes_as_the_trainer_did_in_folders_that_sort_by_label(tmp_path):
    rgbs = make_run(tmp_path / "run")
    out = tmp_path / "tree"
    done = tool("export", str(out), "--storage", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    assert "wrote 5 images" in done.stdout and "manifest.csv and classes.txt" in done.stdout
    files = {p.relative_to(out).parent.as_posix() for p in out.rglob("*.*g")}
    assert files <= {
        f"{split}/{folder}"
        for split in ("train", "val")
        for folder in ("0-road", "1-vehicle", "2-road_work")
    } | {"test/1-vehicle"}
    assert "test/1-vehicle" in files
    test_file = next((out / "test" / "1-vehicle").iterdir())
    assert np.array_equal(decode_image(test_file.read_bytes(), "png"), rgbs[4])
    assert (out / "classes.txt").read_text().split() == ["road", "vehicle", "road_work"]


def test_the_manifest_is_what_a_torch_dataset_reads(tmp_path):
    import csv

    import torch

    rgbs = make_run(tmp_path / "run")
    out = tmp_path / "tree"
    assert tool("export", str(out), "--storage", str(tmp_path / "run")).returncode == 0

    class Exported(torch.utils.data.Dataset):  # what the docs show a user
        def __init__(self, root, split):
            with open(root / "manifest.csv") as f:
                self.rows = [r for r in csv.DictReader(f) if r["split"] == split]
            self.root = root

        def __len__(self):
            return len(self.rows)

        def __getitem__(self, i):
            row = self.rows[i]
            image = decode_image((self.root / row["path"]).read_bytes(), "png")
            return torch.from_numpy(image).permute(2, 0, 1), int(row["label"])

    test = Exported(out, "test")
    image, label = test[0]
    assert (
        len(test) == 1
        and label == 1
        and torch.equal(image.permute(1, 2, 0), torch.from_numpy(rgbs[4]))
    )
    with open(out / "manifest.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 and {r["round"] for r in rows} == {"-1", "0", "1"}
    assert {r["class"] for r in rows if r["round"] == "1"} == {"road_work"}


def test_export_takes_the_topologys_overrides(tmp_path):
    make_run(tmp_path / "run")
    done = tool(
        "summary", "--topology", "topology.yaml", "--set", f"storage.root={tmp_path / 'run'}"
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("5 items")
    done = tool("summary", "--storage", str(tmp_path / "run"), "--set", "rounds.count=2")
    assert done.returncode == 1 and "--set changes the topology" in done.stderr


def test_export_one_split_by_number_and_refuses_a_full_folder(tmp_path):
    make_run(tmp_path / "run")
    out = tmp_path / "tree"
    done = tool(
        "export", str(out), "--storage", str(tmp_path / "run"), "--split", "test", "--numbers"
    )
    assert done.returncode == 0, done.stderr
    assert [p.relative_to(out).parent.as_posix() for p in out.rglob("*.png")] == ["test/1"]
    again = tool("export", str(out), "--storage", str(tmp_path / "run"))
    assert again.returncode == 1
    assert f"error: {out} is not empty" in again.stderr
    assert len(list(out.rglob("*.png"))) == 1  # nothing added to the first export


def test_summary_per_round(tmp_path):
    make_run(tmp_path / "run")
    done = tool("summary", "--storage", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("5 items") and "test 1" in lines[0]
    assert "D0:" in lines[1] and "road 1" in lines[1] and "vehicle 1" in lines[1]
    assert "round 1:" in lines[3] and "road_work 1" in lines[3]


def test_summary_and_a_model_from_a_postgresql_server(tmp_path, postgres):
    url = postgres.new_database()
    make_run(None, where=url)
    done = tool("summary", "--database", url)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("5 items") and "road_work 1" in done.stdout
    out = tmp_path / "v1.model"
    done = tool("model", str(out), "--database", url, "--version", "1")
    assert done.returncode == 0, done.stderr
    assert out.read_bytes() == b"model" and "wrote model v1" in done.stdout
    done = tool("model", str(out), "--database", url)  # the latest
    assert out.read_bytes() == b"model v2" and "wrote model v2 (through round 1" in done.stdout
    done = tool("model", str(out), "--database", url, "--version", "7")
    assert (done.returncode, done.stderr) == (1, "error: no model v7; the registry holds v1..v2\n")
    done = tool("summary", "--database", "postgresql://me:secret@localhost/x")
    assert done.returncode == 1 and "holds a password" in done.stderr


def test_no_dataset_is_a_clear_error(tmp_path):
    done = tool("summary", "--storage", str(tmp_path / "nothing"))
    assert done.returncode == 1
    assert "no dataset at" in done.stderr and "dataset.sqlite" in done.stderr
    assert not (tmp_path / "nothing").exists()  # looked, created nothing


def test_labels_beyond_the_named_classes_are_refused(tmp_path):
    make_run(tmp_path / "run", classes=("road", "vehicle"))
    done = tool("export", str(tmp_path / "tree"), "--storage", str(tmp_path / "run"))
    assert done.returncode == 1
    assert "label 2 has no name" in done.stderr and "--numbers" in done.stderr


def test_export_as_a_ros2_bag_that_the_rosbag_source_and_rosbags_read_back(tmp_path):
    rgbs = make_run(tmp_path / "run")
    out = tmp_path / "harvest"
    done = tool("export", str(out), "--storage", str(tmp_path / "run"), "--format", "rosbag2")
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"wrote 5 images to {out} (train, val, test)\n"

    source = RosbagSource(out, "/harvestnet/image")
    images = [f.image for f in source.round_frames(0)]
    assert len(images) == 5
    # the stored bytes pass through: the PNGs give the very pixels, the JPEG what it decodes to
    jpeg = decode_image(encode_image(rgbs[3], "jpeg"), "jpeg")
    for got, want in zip(images, [*rgbs[:3], jpeg, rgbs[4]]):
        assert np.array_equal(got, want)
    with Reader(out) as bag:
        labels = [
            json.loads(ros2.deserialize(raw, c.msgtype).data)
            for c, _, raw in bag.messages([c for c in bag.connections if c.topic.endswith("label")])
        ]
    assert [(lab["class"], lab["split"], lab["round"]) for lab in labels] == [
        ("road", "train", -1),
        ("vehicle", "train", -1),
        ("road_work", "train", 0),
        ("road_work", "train", 1),
        ("vehicle", "test", -1),
    ], labels
    again = tool("export", str(out), "--storage", str(tmp_path / "run"), "--format", "rosbag2")
    assert (again.returncode, again.stderr) == (
        1,
        f"error: {out} exists; export into a new folder\n",
    )
