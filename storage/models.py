"""Versioned models in the cloud's database (storage/database.py), beside the dataset: each
version's bytes, their sha256 and its meta (the data it saw, its test metrics).

A version is written once. Saving it again with the same bytes is a no-op; with other bytes, an
error. So a trainer that starts on a host of its own (its disk empty) resumes from the latest
version in the database and goes on with the next number, never reusing one.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from datetime import UTC, datetime
from pathlib import Path

from harvestnet.storage.database import Database

_SCHEMA = """
CREATE TABLE IF NOT EXISTS models (
    version INTEGER PRIMARY KEY,
    payload {blob} NOT NULL,  -- opaque bytes (harvestnet.perception.model_to_bytes)
    sha256 TEXT NOT NULL,
    meta TEXT NOT NULL        -- JSON, with version, sha256, size and saved_at
);
"""


def trained_versions(sqlite_file: Path) -> list[int]:
    """The versions past f^0 in an embedded cloud database, read without changing it ([] when
    there is none): models trained on a harvest, so on some run's rounds."""
    if not sqlite_file.is_file():
        return []
    try:
        conn = sqlite3.connect(f"file:{sqlite_file}?mode=ro", uri=True)
        try:
            rows = conn.execute("SELECT version FROM models WHERE version > 0 ORDER BY version")
            return [v for (v,) in rows]
        finally:
            conn.close()
    except sqlite3.Error:  # no models table yet (or no database): nothing trained
        return []


class ModelRegistry:
    def __init__(self, where: Path | str):
        """where: the cloud's database, a SQLite file or a PostgreSQL URL."""
        self._db = Database(where)
        self._db.create(_SCHEMA)
        self.where = where

    def save(self, version: int, payload: bytes, meta: dict) -> None:
        """Stores a version. Saving the same bytes again is a no-op, other bytes for a saved
        version raise ValueError."""
        if version < 0:
            raise ValueError(f"a version is a non-negative integer, got {version}")
        digest = hashlib.sha256(payload).hexdigest()
        # The registry records these; meta may carry them too, but only with the same values.
        own = {"version": version, "sha256": digest, "size": len(payload)}
        if clash := {key: meta[key] for key in own if key in meta and meta[key] != own[key]}:
            raise ValueError(f"meta {clash} disagrees with the saved model's {own}")
        record = json.dumps({**meta, **own, "saved_at": datetime.now(UTC).isoformat()})

        def save() -> None:
            with self._db.transaction():
                inserted = self._db.execute(
                    "INSERT INTO models (version, payload, sha256, meta) VALUES (?, ?, ?, ?)"
                    " ON CONFLICT (version) DO NOTHING",
                    (version, bytes(payload), digest, record),
                ).rowcount
                if not inserted:
                    saved = self._db.execute(
                        "SELECT sha256 FROM models WHERE version = ?", (version,)
                    ).fetchone()[0]
                    if saved != digest:
                        raise ValueError(
                            f"model version {version} is already saved with other bytes"
                        )

        self._db.retrying(save)

    def load(self, version: int) -> tuple[bytes, dict]:
        """The payload and meta of a saved version; KeyError if there is none, ValueError if the
        payload fails its checksum."""
        row = self._db.retrying(
            lambda: self._db.execute(
                "SELECT payload, sha256, meta FROM models WHERE version = ?", (version,)
            ).fetchone()
        )
        if row is None:
            raise KeyError(f"no model version {version} in {self.where}")
        payload, digest, meta = bytes(row[0]), row[1], json.loads(row[2])
        if hashlib.sha256(payload).hexdigest() != digest:
            raise ValueError(f"model version {version} does not match its sha256")
        return payload, meta

    def latest(self) -> tuple[int, bytes, dict] | None:
        versions = self.versions()
        if not versions:
            return None
        return versions[-1], *self.load(versions[-1])

    def versions(self) -> list[int]:
        """Saved versions, ascending."""
        rows = self._db.retrying(
            lambda: self._db.execute("SELECT version FROM models ORDER BY version").fetchall()
        )
        return [row[0] for row in rows]

    def close(self) -> None:
        self._db.close()
