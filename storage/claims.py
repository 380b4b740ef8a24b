"""Which annotator an item waiting for a person is offered to, in the cloud's database
(storage/database.py), so that several annotators (people at web pages on their own hosts) split one
harvest: each item is on one page at a time.

A claim is a lease, timed by the database's clock (the server's, so hosts need not agree): its
annotator renews it while the item waits on its page; one that stops renewing (killed, cut off)
loses it LEASE_S later, and the item goes to whichever annotator the uploader's next resend reaches.
A label is stored once whoever holds the claim: the dataset keys items by content.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from harvestnet.storage.database import Database

LEASE_S = 30.0  # a claim not renewed for this long is free for another annotator
_CHUNK = 256

_SCHEMA = """
CREATE TABLE IF NOT EXISTS claims (
    item_id TEXT PRIMARY KEY,
    annotator TEXT NOT NULL,
    until {real} NOT NULL  -- the database's unix time
);
"""


class Claims:
    def __init__(self, where: Path | str, annotator: str, *, any_thread: bool = False):
        """where: the cloud's database; annotator: the claiming stage's name."""
        self._db = Database(where, any_thread=any_thread)
        self._db.create(_SCHEMA)
        self.annotator = annotator

    def claim(self, item_id: str, lease_s: float = LEASE_S) -> bool:
        """Takes (or renews) the item for this annotator; False while another one holds it."""

        def claim() -> bool:
            with self._db.transaction():
                return bool(
                    self._db.execute(
                        "INSERT INTO claims (item_id, annotator, until) VALUES (?, ?, {now} + ?)"
                        " ON CONFLICT (item_id) DO UPDATE SET annotator = excluded.annotator,"
                        " until = excluded.until"
                        " WHERE claims.until < {now} OR claims.annotator = excluded.annotator",
                        (item_id, self.annotator, lease_s),
                    ).rowcount
                )

        return self._db.retrying(claim)

    def renew(self, item_ids: Iterable[str], lease_s: float = LEASE_S) -> None:
        """Extends this annotator's claims on the items (those it still holds)."""
        self._each_chunk(
            "UPDATE claims SET until = {now} + ? WHERE annotator = ? AND item_id IN ({ids})",
            (lease_s, self.annotator),
            item_ids,
        )

    def release(self, item_ids: Iterable[str]) -> None:
        """Gives up this annotator's claims on the items (labelled, or no longer on its page)."""
        self._each_chunk(
            "DELETE FROM claims WHERE annotator = ? AND item_id IN ({ids})",
            (self.annotator,),
            item_ids,
        )

    def release_all(self) -> None:
        """At a stop: what this annotator still holds goes to the others at once."""

        def release() -> None:
            with self._db.transaction():
                self._db.execute("DELETE FROM claims WHERE annotator = ?", (self.annotator,))

        self._db.retrying(release)

    def holder(self, item_id: str) -> str | None:
        """The annotator whose claim on the item is current, or None."""
        row = self._db.retrying(
            lambda: self._db.execute(
                "SELECT annotator FROM claims WHERE item_id = ? AND until >= {now}", (item_id,)
            ).fetchone()
        )
        return None if row is None else row[0]

    def close(self) -> None:
        self._db.close()

    def _each_chunk(self, sql: str, params: tuple, item_ids: Iterable[str]) -> None:
        ids = list(item_ids)

        def run() -> None:
            with self._db.transaction():
                for at in range(0, len(ids), _CHUNK):
                    chunk = ids[at : at + _CHUNK]
                    self._db.execute(
                        sql.replace("{ids}", ",".join("?" * len(chunk))), (*params, *chunk)
                    )

        if ids:
            self._db.retrying(run)
