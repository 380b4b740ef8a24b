"""uploader: store-and-forward of closed round caches to the cloud (DESIGN §5 step 3).

The cache folder is the queue: every closed ``round-*.mcap`` without an ``.uploaded`` marker is
pending, so nothing is lost across restarts. Each item is resent until the cloud acknowledges it
(acknowledged ids are appended to ``<cache>.acks`` so a restart resumes where it stopped); the
cache is marked uploaded only when the manifest and every item are acknowledged.

The queue holds references, not images: each item's frame id and time, by which its image is read
back from the cache file (through its chunk index) when it is sent, the items due at a tick in one
pass that decompresses each chunk once. So a backlog of rounds (a long partition) costs a few
hundred bytes an item, and the images in memory are one chunk's and one item's at a time.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import Field

from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.stages.base import NoParams, Stage
from harvestnet.storage import layout
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.round_cache import iter_round_cache, read_round_cache_items

MANIFEST = ""  # the item id an ack of the manifest carries


class Params(NoParams):
    resend_s: float = Field(2.0, gt=0)
    """Resend what the cloud has not acknowledged after this long. The uploader also rescans its
    cache folder every second."""
    max_bytes_per_s: float | None = Field(None, gt=0)
    """The uplink's share for uploads (a token bucket of one second's bytes); null: no limit."""


@dataclass(frozen=True)
class ItemRef:
    """Where an item's image is: the cache file's item of this frame id and log time."""

    frame_id: str
    t_ns: int
    size: int  # its image's bytes


@dataclass
class Upload:
    path: Path
    sampler: str
    round: int
    items: dict[str, ItemRef]
    acked: set[str]
    sent_at: dict[str, float] = field(default_factory=dict)

    @property
    def pending(self) -> set[str]:
        return (set(self.items) | {MANIFEST}) - self.acked

    def is_pending(self, item_id: str) -> bool:  # without building `pending`: one call an ack
        return item_id not in self.acked and (item_id == MANIFEST or item_id in self.items)

    @property
    def complete(self) -> bool:  # acked holds only the items and the manifest
        return len(self.acked) == len(self.items) + 1


class Uploader(Stage):
    kind = "uploader"
    Params = Params
    # caches: any cache writers' announcements make it look at once; it also rescans the folder every
    # SCAN_S, so caches of writers it is not wired to (an attached sampler's) go up as well.
    INPUTS = {
        "caches": Port(schemas.CACHE_CLOSED, many=True),
        # many: every annotator's (several people label one harvest)
        "acks": Port(schemas.ACK, required=True, per_robot=True, many=True),
    }
    OUTPUTS = {"manifests": Port(schemas.MANIFEST), "items": Port(schemas.ITEM)}
    TICK_S = 0.25
    SCAN_S = 1.0

    def setup(self) -> None:
        self.root = layout.cache_dir(self.storage, self.host)
        self.uploads: dict[Path, Upload] = {}
        self.out_of_run: set[Path] = set()  # caches of rounds this run does not have
        self.scanned_at = 0.0
        # token bucket: up to one second's worth of bytes may go at once, then the rate holds
        self.allowance = self.params.max_bytes_per_s or 0.0
        self.refilled_at = time.monotonic()
        self._scan()

    def _scan(self) -> None:
        """Enqueue every closed cache not yet uploaded, oldest round first."""
        self.scanned_at = time.monotonic()
        for path in sorted(self.root.glob("*/" + layout.ROUND_CACHE_GLOB)):
            if path in self.uploads or layout.uploaded_path(path).exists():
                continue
            if not 0 <= layout.round_of(path) < self.rounds.count:  # an earlier, longer run's
                if path not in self.out_of_run:  # the cloud drops its messages (bad_round)
                    self.out_of_run.add(path)
                    self.log.warning(
                        "%s: this run has rounds 0-%d; not uploaded", path, self.rounds.count - 1
                    )
                continue
            items = {
                content_hash(it.image): ItemRef(it.frame_id, it.t_ns, len(it.image))
                for it in iter_round_cache(path)
            }
            acks = layout.acks_path(path)
            # one id per line; the manifest's ack is the empty line
            acked = (
                set(acks.read_text().splitlines()) & (set(items) | {MANIFEST})
                if acks.exists()
                else set()
            )
            self.uploads[path] = Upload(path, path.parent.name, layout.round_of(path), items, acked)
            self.log.info(
                "round %d: queued %s (%d items, %d already acknowledged)",
                self.uploads[path].round,
                path.name,
                len(items),
                len(acked),
            )

    def on_caches(self, msg: dict) -> None:
        self._scan()
        self._send()

    def on_acks(self, msg: dict) -> None:
        for up in self.uploads.values():
            if (
                up.sampler == msg["sampler"]
                and up.round == msg["round"]
                and msg["robot"] == self.host
            ):
                if up.is_pending(msg["item_id"]):
                    up.acked.add(msg["item_id"])
                    self._journal_ack(up, msg["item_id"])
                    self.counters["acked"] += 1
                if up.complete:
                    self._finish(up)
                return

    def _journal_ack(self, up: Upload, item_id: str) -> None:
        try:
            with open(layout.acks_path(up.path), "a") as f:
                f.write(item_id + "\n")
        except OSError as exc:  # a full disk: a restart sends the item again, answered `duplicate`
            self.count_dropped("ack_not_journaled", "ack of %s not journaled: %s", item_id, exc)

    def _finish(self, up: Upload) -> None:
        marker = layout.uploaded_path(up.path)
        with open(marker, "w") as f:
            f.write(f"{len(up.items)} items acknowledged at {time.time():.3f}\n")
            f.flush()
            os.fsync(f.fileno())
        del self.uploads[up.path]
        self.counters["caches_uploaded"] += 1
        self.log.info(
            "round %d: %s uploaded, %d items acknowledged", up.round, up.path.name, len(up.items)
        )

    def tick(self) -> None:
        if time.monotonic() - self.scanned_at > self.SCAN_S:
            self._scan()
        self._send()
        self.counters["items_pending"] = sum(len(u.pending) for u in self.uploads.values())
        self.counters["bytes_pending"] = sum(
            u.items[i].size for u in self.uploads.values() for i in u.pending if i != MANIFEST
        )

    def _send(self) -> None:
        now = time.monotonic()
        rate = self.params.max_bytes_per_s
        if rate:
            self.allowance = min(rate, self.allowance + rate * (now - self.refilled_at))
            self.refilled_at = now
        for up in list(self.uploads.values()):
            due = [i for i in up.pending if now - up.sent_at.get(i, -1e9) >= self.params.resend_s]
            if MANIFEST in due:
                self._mark_sent(up, MANIFEST, now)
                self.publish(
                    "manifests",
                    robot=self.host,
                    sampler=up.sampler,
                    round=up.round,
                    item_ids=sorted(up.items),
                )
            batch, cut_short = self._afforded(
                up, sorted((i for i in due if i != MANIFEST), key=lambda i: up.items[i].t_ns)
            )
            for item_id in batch:
                self._mark_sent(up, item_id, now)
            self._send_items(up, batch)
            if cut_short:
                self.counters["rate_limited"] += 1
                return  # the next tick goes on where this one stopped

    def _afforded(self, up: Upload, item_ids: list[str]) -> tuple[list[str], bool]:
        """The items the token bucket lets go now (the last may overdraw it), and whether others
        must wait for it."""
        if not self.params.max_bytes_per_s:
            return item_ids, False
        left = self.allowance
        for n, item_id in enumerate(item_ids):
            if left <= 0:
                return item_ids[:n], True
            left -= up.items[item_id].size
        return item_ids, False

    def _mark_sent(self, up: Upload, item_id: str, now: float) -> None:
        if item_id in up.sent_at:
            self.counters["resent"] += 1
        up.sent_at[item_id] = now

    def _send_items(self, up: Upload, item_ids: list[str]) -> None:
        """Read back from the cache file in one pass (read_round_cache_items), and published."""
        by_ref = {(up.items[i].frame_id, up.items[i].t_ns): i for i in item_ids}
        try:
            for it in read_round_cache_items(up.path, by_ref):
                item_id = by_ref.pop((it.frame_id, it.t_ns))
                self.publish(
                    "items",
                    robot=self.host,
                    sampler=up.sampler,
                    round=up.round,
                    item_id=item_id,
                    image=it.image,
                    format=it.image_format,
                    shape=list(it.shape or ()),
                    truth=it.truth,
                    track=it.track,
                    prediction=it.prediction,
                )
                self.counters["bytes_sent"] += len(it.image)
                self.allowance -= len(it.image)
            why = "not in the file"
        except (OSError, ValueError) as exc:  # the file changed under us
            why = str(exc)
        if by_ref:  # they stay pending, tried again after resend_s
            self.counters["unreadable"] += len(by_ref)
            self.log.error("round %d: cannot read %d items back (%s)", up.round, len(by_ref), why)
