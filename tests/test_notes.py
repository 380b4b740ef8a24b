"""The restart note the frame source, the sampler and the threshold tuner keep (stages/notes.py)."""

from __future__ import annotations

import os

import pytest

from harvestnet.stages import notes
from harvestnet.stages.notes import RestartNote


def test_head_and_records_read_back_in_the_same_run_only(tmp_path):
    path = tmp_path / "robots" / "local" / "sampler.round"
    note = RestartNote(path, "run-a", head=(int, int))
    assert note.read() is None  # nothing noted yet, and no file made for it
    assert not path.exists()
    note.reset(3, 0)
    note.append(("f1", 0.75, None))
    note.head(3, 1)
    note.append(("f2", 0.5, "f1"))
    note.head(3, 2)
    note.close()
    assert os.path.getsize(path) > notes.HEAD
    again = RestartNote(path, "run-a", head=(int, int))
    assert again.read() == ((3, 2), [["f1", 0.75, None], ["f2", 0.5, "f1"]])
    assert RestartNote(path, "run-a", head=(str, int, int)).read() is None  # other words
    assert RestartNote(path, "run-b", head=(int, int)).read() is None  # another run's note
    # a new round drops the records
    again.reset(4, 0)
    again.close()
    assert RestartNote(path, "run-a", head=(int, int)).read() == ((4, 0), [])


def test_a_record_cut_short_is_dropped_and_written_over(tmp_path):
    path = tmp_path / "progress"
    note = RestartNote(path, "run-a", head=(int, int))
    note.reset(0, 1)
    note.append(("f1", 1.0, None))
    note.close()
    whole = os.path.getsize(path)
    with open(path, "ab") as f:  # a kill in the middle of the next record
        f.write(b"\x93\xa2f")
    again = RestartNote(path, "run-a", head=(int, int))
    assert again.read() == ((0, 1), [["f1", 1.0, None]])
    assert os.path.getsize(path) == whole
    again.append(("f2", 2.0, None))
    again.close()
    assert RestartNote(path, "run-a", head=(int, int)).read()[1] == [
        ["f1", 1.0, None],
        ["f2", 2.0, None],
    ]


def test_a_head_of_words_that_do_not_convert_reads_as_nothing(tmp_path):
    path = tmp_path / "source.progress"
    note = RestartNote(path, "run-a", head=(str, int, int))
    note.head("sending", 2, 17)
    assert note.read() == (("sending", 2, 17), [])
    assert RestartNote(path, "run-a", head=(str, int, str)).read() == (("sending", 2, "17"), [])
    assert RestartNote(path, "run-a", head=(int, int, int)).read() is None
    with pytest.raises(TypeError):  # as many words as the head has
        note.head("sending", 2)
    with pytest.raises(ValueError, match="holds 128 bytes"):
        note.head("x" * 200, 2, 17)


def test_replace_writes_the_whole_note_and_bytes_stay_bytes(tmp_path):
    path = tmp_path / "cloud" / "tuner.params"
    note = RestartNote(path, "run-a")
    assert note.read() is None
    note.replace(({"version": 1, "references": [b"\x00\x01"]}, ["id-1"]))
    note.replace(({"version": 2, "references": [b"\x02\n\x03"]}, ["id-1", "id-2"]))
    assert sorted(p.name for p in path.parent.iterdir()) == ["tuner.params"]  # no temporary left
    assert RestartNote(path, "run-a").read() == (
        (),
        [[{"version": 2, "references": [b"\x02\n\x03"]}, ["id-1", "id-2"]]],
    )
    assert RestartNote(path, "run-b").read() is None
    with pytest.raises(TypeError):  # a note replaced whole has no head words
        RestartNote(path, "run-a", head=(int,)).replace({"version": 3})
