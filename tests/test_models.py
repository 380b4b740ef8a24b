import json

import pytest

from harvestnet.storage.models import ModelRegistry


def test_save_load_latest(tmp_path):
    registry = ModelRegistry(tmp_path / "models")
    assert registry.latest() is None and registry.versions() == []
    path = registry.save(3, b"weights-3", {"dataset_version": 120, "accuracy": 0.81})
    assert path == tmp_path / "models" / "v000003.model"
    assert path.read_bytes() == b"weights-3"
    registry.save(1, b"weights-1", {"dataset_version": 40})
    registry.save(12, b"weights-12", {"dataset_version": 300})
    assert registry.versions() == [1, 3, 12]

    payload, meta = registry.load(3)
    assert payload == b"weights-3"
    assert meta["dataset_version"] == 120 and meta["accuracy"] == 0.81
    assert (
        meta["version"] == 3
        and meta["size"] == 9
        and len(meta["sha256"]) == 64
        and meta["saved_at"]
    )
    assert json.loads((tmp_path / "models" / "v000003.json").read_text()) == meta

    version, payload, meta = registry.latest()
    assert (version, payload, meta["dataset_version"]) == (12, b"weights-12", 300)
    # Another registry on the same folder (another process) sees the same versions.
    assert ModelRegistry(tmp_path / "models").versions() == [1, 3, 12]


def test_no_temporary_files_left(tmp_path):
    registry = ModelRegistry(tmp_path)
    for version in range(3):
        registry.save(version, bytes([version]) * 1000, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f"v{v:06d}.{ext}" for v in range(3) for ext in ("json", "model")
    ]


def test_unserialisable_meta_writes_nothing(tmp_path):
    registry = ModelRegistry(tmp_path)
    with pytest.raises(TypeError):
        registry.save(1, b"w", {"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_checksum_mismatch_detected(tmp_path):
    registry = ModelRegistry(tmp_path)
    path = registry.save(2, b"good weights", {})
    path.write_bytes(b"bad weights!")
    with pytest.raises(ValueError, match="sha256"):
        registry.load(2)
    with pytest.raises(ValueError):
        registry.latest()


def test_overwrite_with_other_bytes_refused(tmp_path):
    registry = ModelRegistry(tmp_path)
    registry.save(5, b"first", {"note": "a"})
    with pytest.raises(ValueError):
        registry.save(5, b"second", {})
    # The same bytes again is a harmless resend: nothing changes.
    assert registry.save(5, b"first", {"note": "b"}) == tmp_path / "v000005.model"
    payload, meta = registry.load(5)
    assert payload == b"first" and meta["note"] == "a"


def test_model_without_meta_is_an_unsaved_version(tmp_path):
    # A crash between writing the .model and its .json.
    registry = ModelRegistry(tmp_path)
    (tmp_path / "v000004.model").write_bytes(b"half saved")
    assert registry.versions() == []
    registry.save(4, b"saved properly", {})
    assert registry.load(4)[0] == b"saved properly"


def test_meta_may_repeat_but_not_contradict_registry_fields(tmp_path):
    registry = ModelRegistry(tmp_path)
    assert registry.root == tmp_path
    registry.save(1, b"w", {"version": 1, "through_round": 0})
    assert registry.load(1)[1]["through_round"] == 0
    with pytest.raises(ValueError):
        registry.save(2, b"w", {"version": 3})
    with pytest.raises(ValueError):
        registry.save(2, b"w", {"size": 7})
    assert registry.versions() == [1]
