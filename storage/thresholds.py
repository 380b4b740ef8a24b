"""The θ each threshold tuner published for each model version, in the cloud's database beside the
models (storage/database.py).

θ v(k+1) answers model v k, and a sampler ignores a version it already holds. So a version is
fitted once: a tuner handed model v k again (restarted, or started on a host of its own with an
empty disk) publishes the θ recorded for it, never a second fit, which the dataset grown since
would make another θ under the same version.
"""

from __future__ import annotations

from pathlib import Path

import msgpack

from harvestnet.storage.database import Database

_SCHEMA = """
CREATE TABLE IF NOT EXISTS thresholds (
    tuner TEXT NOT NULL,
    model_version INTEGER NOT NULL,
    answer {blob} NOT NULL,  -- msgpack [the Params message's fields, the reference item ids]
    PRIMARY KEY (tuner, model_version)
);
"""


class ThresholdBook:
    def __init__(self, where: Path | str, tuner: str):
        """where: the cloud's database, a SQLite file or a PostgreSQL URL; tuner: the stage's name."""
        self._db = Database(where)
        self._db.create(_SCHEMA)
        self.tuner = tuner

    def record(self, params: dict, reference_ids: list[str]) -> bool:
        """Records the answer to model params["model_version"]; False when one was recorded
        already (by another process of this tuner's), which then stands."""
        answer = msgpack.packb([params, reference_ids], use_bin_type=True)

        def record() -> bool:
            with self._db.transaction():
                return bool(
                    self._db.execute(
                        "INSERT INTO thresholds (tuner, model_version, answer) VALUES (?, ?, ?)"
                        " ON CONFLICT (tuner, model_version) DO NOTHING",
                        (self.tuner, params["model_version"], answer),
                    ).rowcount
                )

        return self._db.retrying(record)

    def answer(self, model_version: int) -> tuple[dict, list[str]] | None:
        """(params, reference ids) recorded for the model version, or None."""
        return self._one(
            "SELECT answer FROM thresholds WHERE tuner = ? AND model_version = ?",
            (self.tuner, model_version),
        )

    def latest(self) -> tuple[dict, list[str]] | None:
        """The answer to the newest model this tuner answered, or None."""
        return self._one(
            "SELECT answer FROM thresholds WHERE tuner = ? ORDER BY model_version DESC LIMIT 1",
            (self.tuner,),
        )

    def close(self) -> None:
        self._db.close()

    def _one(self, sql: str, params: tuple) -> tuple[dict, list[str]] | None:
        row = self._db.retrying(lambda: self._db.execute(sql, params).fetchone())
        if row is None:
            return None
        params, reference_ids = msgpack.unpackb(bytes(row[0]), raw=False)
        return params, reference_ids
