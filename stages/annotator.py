"""annotator: {(x, y)} = Annotate(C^i); D^{i+1} = D^i ∪ {(x, y)} (Algorithm 1, lines 11-12).

Ground-truth mode labels each uploaded item with the truth that rode along with a replayed frame;
teacher mode with the prediction of a larger model from a local checkpoint; web mode lets a person
label it on a page served on localhost (stages/web_annotation.py), each label stored as it is given.
Every item is acknowledged once it is in the dataset (a resent item is stored once: items are
keyed by content); when all items of a cache's manifest are in, the round's cache is `labelled`.

Several annotators (two people, each at the page of an annotator stage on their own host) split one
harvest through the cloud's database: an item waits on one page at a time (storage/claims.py), a
label is stored once, and each annotator watches the dataset for the items of its manifests that
another one labelled, so a cache is `labelled` when all its items are in, whoever labelled them.
"""

from __future__ import annotations

import os
import secrets
import sqlite3
import time
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from harvestnet import initial_data, scenario, sources
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.images import checked_shape, decode_image
from harvestnet.model_spec import LocalModel
from harvestnet.stages.base import Buffer, NoParams, Stage
from harvestnet.stages.web_annotation import (
    QUEUE_BYTES,
    LabelDesk,
    Offered,
    RoundProgress,
    WebServer,
)
from harvestnet.storage.claims import LEASE_S, Claims
from harvestnet.storage.dataset import Dataset, content_hash, harvest_fields
from harvestnet.storage.files import write_atomic

WEB_FIELDS = ("host", "port", "token")
# URL-safe as they are
TOKEN_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._~-")


class Params(NoParams):
    mode: Literal["ground_truth", "teacher", "web"] = "ground_truth"
    """Who labels: the truth that rides along, a teacher model, or a person on a web page."""
    teacher: LocalModel | None = None
    """Teacher mode: the checkpoint whose predictions are the labels, `{weights: path, num_classes:
    N, arch: small_cnn | resnet20, format: state_dict | torchscript}`."""
    threads: int = Field(1, ge=1)
    """torch intra-op threads (teacher mode)."""
    host: str = "127.0.0.1"
    """Web mode: the address the page is served on (this machine only, unless told otherwise)."""
    port: int = Field(0, ge=0, le=65535)
    """Web mode: the port; 0: a free one. The page's URL, token included, is written to
    `<storage>/cloud/<stage>.url`, readable by its owner only."""
    token: str | None = None
    """Web mode: the secret every request carries (at least 16 letters, digits or `._~-`); null: a
    new random one at each start."""

    @field_validator("token")
    @classmethod
    def _usable_token(cls, token: str | None) -> str | None:
        if token is not None and (len(token) < 16 or not set(token) <= TOKEN_CHARS):
            raise ValueError(
                "a token is at least 16 characters, each a letter, a digit or one of . _ ~ -"
            )
        return token

    @model_validator(mode="after")
    def _params_of_the_mode(self):
        if (self.mode == "teacher") != (self.teacher is not None):
            raise ValueError("mode: teacher needs a `teacher` model, and only that mode takes one")
        if self.mode != "web" and (given := [f for f in WEB_FIELDS if f in self.model_fields_set]):
            raise ValueError(f"{', '.join(given)}: only mode: web serves a page")
        return self


def class_names(topo) -> tuple[str, ...] | None:
    """The names of the class indices, found the way the trainer finds its classes
    (harvestnet/initial_data.py): the built-in scenario's, else the class folders of the trainer's
    bootstrap_dir or test_dir or of the folder source. None when nothing in the topology names them."""
    trainer = next((st.params for st in topo.stages.values() if st.kind == "trainer"), None)
    trees = [] if trainer is None else [trainer.bootstrap_dir, trainer.test_dir]
    src = initial_data.source_params(topo)
    spec = src.source if src is not None else sources.BuiltinSpec()
    if isinstance(spec, sources.BuiltinSpec) and not any(trees):
        return scenario.CLASSES
    if isinstance(spec, sources.FolderSpec):
        trees.append(spec.root)
    for tree in filter(None, trees):
        root = topo.path_of(tree)
        try:  # ImageTree's rule, without indexing every image: the sorted visible sub-folders
            return tuple(
                sorted(
                    e.name for e in os.scandir(root) if e.is_dir() and not e.name.startswith(".")
                )
            )
        except OSError:
            return None  # the trainer reports the missing tree; the page falls back to numbers
    return None


class Annotator(Stage):
    kind = "annotator"
    Params = Params
    INPUTS = {
        "manifests": Port(
            schemas.MANIFEST, required=True, many=True
        ),  # many: every robot's uploader
        "items": Port(schemas.ITEM, required=True, many=True),
    }
    OUTPUTS = {"acks": Port(schemas.ACK, per_robot=True), "labelled": Port(schemas.LABELLED)}
    BUFFERS = {
        "queue": Buffer(
            QUEUE_BYTES,
            "web mode: the images waiting for a person and the undo history's; the oldest undo "
            "entries go first, then a new item is refused unacknowledged (`queue_full`): it stays "
            "in the robot's cache and is sent again",
        )
    }
    WEB_TICK_S = 0.1  # web mode: how soon a label given on the page is acknowledged on the bus
    REMIND_S = 120.0  # web mode: how often the log says again that a round's items await labels
    WATCH_S = 1.0  # how often the dataset is asked for the items another annotator labelled

    @classmethod
    def check(cls, topo, spec) -> None:
        # Ground truth rides along only with replayed labelled frames; a camera's or a bag's items
        # would wait for a label that never comes.
        if spec.params.mode != "ground_truth":
            return
        for st in topo.stages.values():
            source = st.params.source if st.kind == "frame_source" else None
            if source is not None and not source.gives_truth:
                raise topo.error(
                    ("stages", spec.name, "params", "mode"),
                    f"ground_truth, but the {source.kind} source of {st.name} gives no truth: "
                    "label with mode: web (a person) or teacher (a model)",
                )

    def setup(self) -> None:
        self.dataset = Dataset(self.topo.cloud_database)
        self.manifests: dict[
            tuple, list[str]
        ] = {}  # (robot, sampler, round) -> the cache's item ids
        self.missing: dict[tuple, set[str]] = {}  # ... and those not yet in the dataset
        self.new_items: dict[tuple, int] = {}
        self.done: set[tuple] = set()
        # round -> when its first manifest came here (monotonic): the page's deadline counts from it
        self.round_arrived: dict[int, float] = {}
        self.reminded_at = 0.0
        self.targets = self._targets()
        # the model's classes: a label beyond them is refused (unknown: any label from 0 is taken)
        self.classes = class_names(self.topo) or ()
        self.teacher, self.annotator = None, "ground_truth"
        if self.params.teacher is not None:
            # torch only for a teacher: the other modes start without it (harvestnet/model_spec.py)
            import torch

            from harvestnet import perception

            torch.set_num_threads(self.params.threads)
            t = self.params.teacher
            path = self.topo.path_of(t.weights)
            self.teacher = perception.load_model(
                t.arch, t.num_classes, path, t.format, head="load", input_size=t.input_size
            )
            self.annotator = f"teacher:{path.name}"
        self.watched_at = 0.0
        self.desk = self.web = self.claims = None
        if self.params.mode == "web":
            self._serve_page()

    def _serve_page(self) -> None:
        """Starts the page's server; its URL, token included, goes to a file only this user can read."""
        self.annotator = f"web:{self.name}"  # which page (which person) gave each label
        self.claims = Claims(self.topo.cloud_database, self.name)
        self.renewed_at = time.monotonic()
        # a connection of its own, used only under the desk's lock from the server's threads
        self.desk = LabelDesk(
            Dataset(self.topo.cloud_database, any_thread=True),
            self.classes or None,
            annotator=self.annotator,
            max_bytes=self.buffer_bytes("queue"),
        )
        token = self.params.token or secrets.token_urlsafe(24)
        try:
            self.web = WebServer(
                self.desk, host=self.params.host, port=self.params.port, token=token, log=self.log
            )
        except OSError as exc:  # a taken port, an address this machine does not have
            raise ValueError(
                f"web annotator: cannot serve on {self.params.host}:{self.params.port}: {exc}"
            ) from exc
        self.web.start()
        self.url_file = self.storage / "cloud" / f"{self.name}.url"
        write_atomic(
            self.url_file, (self.web.url + "\n").encode(), mode=0o600
        )  # its token: the owner's only
        self.TICK_S = self.WEB_TICK_S  # the tick acknowledges what the page stored
        if self.params.host not in ("127.0.0.1", "localhost", "::1"):
            self.log.warning(
                "web annotator: serving on %s, beyond this machine, over plain HTTP",
                self.params.host,
            )
        # the token stays out of the log (log files are not private); the URL file has it
        self.log.info(
            "web annotator: open the URL in %s (%s, with its token)",
            self.url_file,
            self.web.url.split("?")[0],
        )

    def _targets(self) -> set[int]:
        return {
            t for st in self.topo.stages.values() if st.kind == "sampler" for t in st.params.targets
        }

    def teardown(self) -> None:
        if self.web is not None:
            self.web.close()
            self.url_file.unlink(missing_ok=True)  # the URL is dead now; a stale file would mislead
            self.tick()  # acknowledge the labels given up to the end
            self.claims.release_all()  # what waits here goes to another annotator's page at once
            self.claims.close()
            self.desk.close()
        self.dataset.close()

    def tick(self) -> None:
        now = time.monotonic()
        if self.desk is not None:
            self._take_labels(now)
        if now - self.watched_at >= self.WATCH_S:  # after its own, which it acknowledges
            self.watched_at = now
            self._watch_others()

    def _take_labels(self, now: float) -> None:
        """Web mode: acknowledge the labels the page stored, and keep the page's claims."""
        taken = []
        for stored in self.desk.take_stored():
            # acknowledged already; the dataset's version grew for the trainer
            taken.append(stored.item_id)
            if stored.relabelled:
                self.counters["relabelled"] += 1
                self.log.info("item %s relabelled %d", stored.item_id, stored.label)
            else:
                self._stored(stored.msg, stored.item_id, stored.inserted)
        self.claims.release(taken)
        if now - self.renewed_at >= LEASE_S / 3:  # the page's items stay this page's
            self.renewed_at = now
            self.claims.renew(self.desk.waiting_ids())
        self.counters["waiting"] = self.desk.progress()["waiting"]
        self.counters["bytes.queue"], self.counters["peak_bytes.queue"] = self.desk.held_bytes()
        rounds = self._open_rounds()
        self.desk.set_rounds(rounds)
        if rounds and now - self.reminded_at >= self.REMIND_S:
            self.reminded_at = now
            for r in rounds:
                self._say_awaiting(r, now)

    def _open_rounds(self) -> list[RoundProgress]:
        """The rounds with caches that still miss labels (here or on another page), and when the
        robot stops waiting for each (lockstep: rounds.deadline_s, counted from the round's first
        manifest here, so a little after the source began to wait)."""
        items: dict[int, int] = {}
        to_go: dict[int, int] = {}
        for cache, missing in self.missing.items():
            if cache in self.done:
                continue
            r = cache[2]
            items[r] = items.get(r, 0) + len(self.manifests[cache])
            to_go[r] = to_go.get(r, 0) + len(missing)
        lockstep = self.rounds.mode == "lockstep"
        return [
            RoundProgress(
                r,
                items[r],
                to_go[r],
                self.round_arrived[r] + self.rounds.deadline_s if lockstep else None,
            )
            for r in sorted(items)
        ]

    def _say_awaiting(self, r: RoundProgress, now: float) -> None:
        """Where the person is needed; the token stays out of the log (log files are not private)."""
        left = "" if r.deadline is None else f", {max(0.0, r.deadline - now):.0f} s to the deadline"
        self.log.info(
            "round %d: %d of %d items await labels at %s (with the token in %s%s)",
            r.round,
            r.to_go,
            r.items,
            self.web.url.split("?")[0],
            self.url_file,
            left,
        )

    def _watch_others(self) -> None:
        """The items of open caches that are in the dataset now: labelled by another annotator
        (or by this one before a restart). They count as new, as they were not in at the manifest."""
        for cache, missing in self.missing.items():
            if cache in self.done or not missing:
                continue
            for item_id in self.dataset.labels(missing):
                missing.discard(item_id)
                self.new_items[cache] += 1
                self.counters["labelled_elsewhere"] += 1
            self._maybe_done(cache)

    def on_manifests(self, msg: dict) -> None:
        cache = (msg["robot"], msg["sampler"], msg["round"])
        if cache not in self.manifests:
            self.manifests[cache] = list(msg["item_ids"])
            self.missing[cache] = {i for i in msg["item_ids"] if not self.dataset.contains(i)}
            self.new_items[cache] = 0
            self.round_arrived.setdefault(cache[2], time.monotonic())
            if self.desk is not None and self.missing[cache]:
                self.reminded_at = 0.0  # say so at the next tick, with the round's count
        # The manifest is acknowledged only once its cache is complete (in _maybe_done): until then the
        # uploader resends it, so an annotator restarted mid-cache learns the cache again.
        if cache in self.done:
            self._ack(msg, "", "manifest")
        else:
            self._maybe_done(cache)

    def _label(self, msg: dict) -> int | None:
        """The item's label (its image decodes: _storable)."""
        if self.teacher is None:
            return msg["truth"]
        shape = tuple(msg["shape"]) or None
        image = decode_image(msg["image"], msg["format"], shape, self.teacher.input_size)
        from harvestnet import perception

        labels, _, _ = perception.predict(self.teacher, image[np.newaxis])
        return int(labels[0])

    def on_items(self, msg: dict) -> None:
        if self.desk is not None:
            self._offer(msg)
            return
        if not self._storable(msg):
            return
        label = self._label(msg)
        if label is None:
            # no ground truth: not acknowledged, so it is kept robot-side
            self.counters["unlabellable"] += 1
            return
        if isinstance(label, bool) or not 0 <= label < (len(self.classes) or label + 1):
            self._refuse(msg, "unknown_label", f"label {label!r} is no class of the model's")
            return
        if self.disk_low:  # not acknowledged: the uploader sends it again, once there is room
            self.counters["held_for_disk_space"] += 1
            return
        try:
            item_id, inserted = self.dataset.add(
                **harvest_fields(msg), label=label, annotator=self.annotator
            )
        except (OSError, sqlite3.OperationalError) as exc:  # a full disk between two heartbeats
            self.count_dropped("store_failed", "item %s not stored: %s", msg["item_id"], exc)
            return
        self._stored(msg, item_id, inserted)

    def _storable(self, msg: dict) -> bool:
        """What goes into the dataset is checked first: one bad row would fail every training
        after it. The content must hash to its id and the image decode whole, at the shape the item
        says and a camera's size (else it is refused, counted and not acknowledged: the robot keeps
        it)."""
        item_id = content_hash(msg["image"])
        if item_id != msg["item_id"]:
            self._hash_mismatch(msg, item_id)
            return False
        try:
            checked_shape(msg["image"], msg["format"], msg["shape"])
        except (ValueError, TypeError) as exc:
            self._refuse(msg, "bad_image", str(exc))
            return False
        return True

    def _refuse(self, msg: dict, kind: str, why: str) -> None:
        self.count_dropped(kind, "item %s not stored: %s", msg["item_id"], why)

    def _offer(self, msg: dict) -> None:
        """Web mode: the item waits for a person, unless the dataset has it already."""
        if self.desk.is_waiting(
            msg["item_id"]
        ):  # the uploader resends until the person has labelled it
            return
        if not self._storable(msg):  # and the person must see the image
            return
        item_id = msg["item_id"]
        if self.dataset.contains(item_id):
            self._stored(msg, item_id, inserted=False)
            return
        if not self.claims.claim(item_id):  # on another annotator's page: it acknowledges it
            self.counters["offered_elsewhere"] += 1
            return
        offered = self.desk.offer(msg)
        if offered in (Offered.ALREADY_STORED, Offered.FULL):
            self.claims.release([item_id])
        if offered is Offered.ALREADY_STORED:
            self._stored(msg, item_id, inserted=False)
        elif offered is Offered.QUEUED:
            self.counters["queued"] += 1
        elif offered is Offered.FULL:
            self.counters["queue_full"] += 1
            if self.counters["queue_full"] == 1:
                self.log.warning(
                    "web annotator: the queue holds its bound of images (buffers.queue = %d "
                    "bytes); items beyond it are not acknowledged and come again",
                    self.desk.max_bytes,
                )

    def _hash_mismatch(self, msg: dict, item_id: str) -> None:
        self.counters["hash_mismatch"] += 1
        self.log.warning(
            "item %s arrived as %s (corrupted in transit?); not acknowledged",
            msg["item_id"],
            item_id,
        )

    def _stored(self, msg: dict, item_id: str, inserted: bool) -> None:
        self.counters["stored" if inserted else "duplicates"] += 1
        self._ack(msg, item_id, "stored" if inserted else "duplicate")
        cache = (msg["robot"], msg["sampler"], msg["round"])
        if item_id in self.missing.get(cache, ()):
            self.missing[cache].discard(item_id)
            self.new_items[cache] += inserted
        if cache in self.missing:
            self._maybe_done(cache)

    def _ack(self, msg: dict, item_id: str, status: str) -> None:
        self.publish(
            "acks",
            robot=msg["robot"],
            sampler=msg["sampler"],
            round=msg["round"],
            item_id=item_id,
            status=status,
        )

    def _maybe_done(self, cache: tuple) -> None:
        if cache in self.done or self.missing[cache]:
            return
        self.done.add(cache)
        robot, sampler, r = cache
        labels = self.dataset.labels(self.manifests[cache])
        targets = sum(label in self.targets for label in labels.values())
        size = self.dataset.count()
        self.publish(
            "labelled",
            robot=robot,
            sampler=sampler,
            round=r,
            items=len(labels),
            new_items=self.new_items[cache],
            targets=targets,
            dataset_version=self.dataset.version(),
            dataset_size=size,
        )
        self.log.info(
            "round %d from %s/%s labelled: %d items (%d targets); dataset now %d items",
            r,
            robot,
            sampler,
            len(labels),
            targets,
            size,
        )
        # after `labelled`: a kill in between gets the manifest resent, and the cache announced again
        self._ack({"robot": robot, "sampler": sampler, "round": r}, "", "manifest")
