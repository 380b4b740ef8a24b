"""Restart notes: what a stage writes down as it goes, so that a restart within the same run goes on
where it stopped (the frame source's round and frame, the sampler's decisions of its round, the
threshold tuner's last θ). The paths are in storage/layout.py.

A note is one file: a fixed-size head (the launcher's run id and a few words), rewritten in place,
then the records appended since the head was last reset (msgpack: each record delimits itself, and
bytes are kept as bytes). A note is read back only when its head names this run, so a new run
starts afresh. In-place writes are plain pwrites, not fsynced: a kill -9 keeps what the OS was
handed, and a power loss ends the whole run anyway. A record cut short by a kill is dropped when
the note is read, and the next record goes where it began. `replace` writes the whole note
atomically instead, for a note that must never be read half-written.
"""

from __future__ import annotations

import os
from pathlib import Path

import msgpack

from harvestnet.storage.files import write_atomic

HEAD = 128  # bytes: the run id and the head's words, padded with spaces


class RestartNote:
    """`head`: the types of the words after the run id (e.g. round, frames decided: int, int)."""

    HEAD = HEAD

    def __init__(self, path: Path, run_id: str, head: tuple[type, ...] = ()):
        self.path, self.run_id, self.head_types = path, run_id, head
        self._fd: int | None = None  # opened at the first in-place write (or read)
        self._end = HEAD  # where the next record goes
        # the sampler rewrites its head once a frame: a %-format made once
        self._form = " ".join([run_id.replace("%", "%%"), *["%s"] * len(head)]) + "\n"

    def read(self) -> tuple[tuple, list] | None:
        """(the head's words after the run id, of the head's types; the records in the order they
        were appended), as this run noted them; later records go on after these. None when this
        run noted nothing yet, or its head is not words of those types."""
        if not self.path.exists():
            return None
        fd = self._file()
        data = os.pread(fd, os.fstat(fd).st_size, 0)
        words = data[:HEAD].decode(errors="replace").split()
        if len(words) != len(self.head_types) + 1 or words[0] != self.run_id:
            return None
        try:
            values = tuple(kind(word) for kind, word in zip(self.head_types, words[1:]))
        except ValueError:
            return None
        records, end = [], HEAD
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(data[HEAD:])
        try:
            for record in unpacker:  # stops before a record cut short
                records.append(record)
                end = HEAD + unpacker.tell()
        except ValueError:  # not msgpack: nothing from here on was written whole
            pass
        os.ftruncate(fd, end)
        self._end = end
        return values, records

    def head(self, *words) -> None:
        """Rewrites the head in place: this run's id and `words`; the records stay."""
        line = (self._form % words).encode()
        if len(line) > HEAD:
            raise ValueError(f"a note's head holds {HEAD} bytes: {line!r}")
        try:
            os.pwrite(self._fd, line.ljust(HEAD), 0)
        except TypeError:  # not open yet
            os.pwrite(self._file(), line.ljust(HEAD), 0)

    def append(self, record) -> None:
        """Adds a record after the ones noted since the head was last reset."""
        data = msgpack.packb(record, use_bin_type=True)
        os.pwrite(self._file(), data, self._end)
        self._end += len(data)

    def reset(self, *words) -> None:
        """Drops the records and rewrites the head."""
        # records first: a kill before the new head leaves the old head with no records
        os.ftruncate(self._file(), HEAD)
        self._end = HEAD
        self.head(*words)

    def replace(self, *records) -> None:
        """Writes the whole note anew, atomically (a kill leaves the previous note or this one): the
        run id as its head, then `records`."""
        head = (self._form % ()).encode().ljust(HEAD)  # a note of no head words
        data = head + b"".join(msgpack.packb(r, use_bin_type=True) for r in records)
        write_atomic(self.path, data)
        self.close()  # the open file is the one just replaced
        self._end = len(data)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _file(self) -> int:
        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        return self._fd
