"""The model registry, in each engine: a SQLite file and a database on a real PostgreSQL server."""

import pytest

from harvestnet.storage.database import Database
from harvestnet.storage.models import ModelRegistry


def test_save_load_latest(new_database):
    where = new_database()
    registry = ModelRegistry(where)
    assert registry.latest() is None and registry.versions() == []
    registry.save(3, b"weights-3", {"dataset_version": 120, "accuracy": 0.81})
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
    version, payload, meta = registry.latest()
    assert (version, payload, meta["dataset_version"]) == (12, b"weights-12", 300)
    # Another registry on the same database (a trainer on another host) sees the same versions.
    assert ModelRegistry(where).versions() == [1, 3, 12]
    with pytest.raises(KeyError):
        registry.load(2)


def test_unserialisable_meta_saves_nothing(new_database):
    registry = ModelRegistry(new_database())
    with pytest.raises(TypeError):
        registry.save(1, b"w", {"bad": object()})
    assert registry.versions() == []


def test_checksum_mismatch_detected(new_database):
    where = new_database()
    registry = ModelRegistry(where)
    registry.save(2, b"good weights", {})
    db = Database(where)
    db.execute("UPDATE models SET payload = ? WHERE version = 2", (b"bad weights!",))
    db.close()
    with pytest.raises(ValueError, match="sha256"):
        registry.load(2)
    with pytest.raises(ValueError):
        registry.latest()


def test_a_version_is_never_saved_twice_with_other_bytes(new_database):
    where = new_database()
    registry = ModelRegistry(where)
    registry.save(5, b"first", {"note": "a"})
    with pytest.raises(ValueError, match="already saved"):
        registry.save(5, b"second", {})
    # ... not from another trainer's connection either
    with pytest.raises(ValueError, match="already saved"):
        ModelRegistry(where).save(5, b"second", {})
    # The same bytes again is a harmless resend: nothing changes.
    registry.save(5, b"first", {"note": "b"})
    payload, meta = registry.load(5)
    assert payload == b"first" and meta["note"] == "a"


def test_meta_may_repeat_but_not_contradict_registry_fields(new_database):
    registry = ModelRegistry(new_database())
    registry.save(1, b"w", {"version": 1, "through_round": 0})
    assert registry.load(1)[1]["through_round"] == 0
    with pytest.raises(ValueError):
        registry.save(2, b"w", {"version": 3})
    with pytest.raises(ValueError):
        registry.save(2, b"w", {"size": 7})
    assert registry.versions() == [1]
