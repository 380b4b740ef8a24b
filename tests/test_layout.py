"""The file names under the storage root (storage/layout.py): one place builds and parses them."""

from __future__ import annotations

from pathlib import Path

import pytest

from harvestnet.storage import layout


def test_a_round_cache_and_the_files_beside_it():
    cache = layout.round_cache_path(layout.cache_dir(Path("/run"), "robot-1"), "entropy", 3)
    assert cache == Path("/run/robots/robot-1/caches/entropy/round-00003.mcap")
    assert layout.round_of(cache) == 3
    assert layout.journal_path(cache).name == "round-00003.mcap.part"
    assert layout.cache_of_journal(layout.journal_path(cache)) == cache
    assert layout.compacting_path(cache).name == "round-00003.mcap.compacting"
    assert layout.acks_path(cache).name == "round-00003.mcap.acks"
    assert layout.uploaded_path(cache).name == "round-00003.mcap.uploaded"
    assert layout.round_of(layout.round_cache_path(Path("c"), "s", 123456)) == 123456


@pytest.mark.parametrize("name", ["round-00003.mcap.part", "round-x.mcap", "xround-00003.mcap"])
def test_other_names_are_no_round_cache(name):
    with pytest.raises(ValueError, match="is not a round cache"):
        layout.round_of(Path(name))


def test_only_a_journal_becomes_a_cache():
    with pytest.raises(ValueError, match="is not a round cache journal"):
        layout.cache_of_journal(Path("round-00003.mcap"))


def test_the_globs_find_closed_caches_and_journals_apart(tmp_path):
    for robot in ("a", "b"):
        folder = layout.cache_dir(tmp_path, robot) / "sampler"
        folder.mkdir(parents=True)
        for r in (1, 0):
            cache = layout.round_cache_path(layout.cache_dir(tmp_path, robot), "sampler", r)
            cache.touch()
            layout.acks_path(cache).touch()
        layout.journal_path(layout.round_cache_path(folder.parent, "sampler", 2)).touch()
    (layout.cache_dir(tmp_path, "a") / "other").mkdir()
    folders = layout.sampler_cache_dirs(tmp_path, "sampler")
    assert folders == [layout.cache_dir(tmp_path, r) / "sampler" for r in ("a", "b")]
    assert [c.name for c in layout.round_caches(folders[0])] == [
        "round-00000.mcap",
        "round-00001.mcap",
    ]
    assert [j.name for j in layout.journals(folders[1])] == ["round-00002.mcap.part"]
