"""annotator: {(x, y)} = Annotate(C^i); D^{i+1} = D^i ∪ {(x, y)} (Algorithm 1, lines 11-12).

Ground-truth mode labels each uploaded item with the truth that rode along with a replayed frame;
teacher mode with the prediction of a larger model from a local checkpoint.
Every item is acknowledged once it is in the dataset (a resent item is stored once: items are
keyed by content); when all items of a cache's manifest are in, the round's cache is `labelled`.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from harvestnet import perception
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.images import decode_image
from harvestnet.stages.base import NoParams, Stage
from harvestnet.stages.inference import LocalModel
from harvestnet.storage.dataset import Dataset
from harvestnet.storage.layout import dataset_path


class Params(NoParams):
    mode: Literal["ground_truth", "teacher"] = "ground_truth"  # the web mode: see the cloud-side issue
    teacher: LocalModel | None = None  # teacher mode: the checkpoint whose predictions are the labels
    threads: int = Field(1, ge=1)

    @model_validator(mode="after")
    def _teacher_for_teacher_mode(self):
        if (self.mode == "teacher") != (self.teacher is not None):
            raise ValueError("mode: teacher needs a `teacher` model, and only that mode takes one")
        return self


class Annotator(Stage):
    kind = "annotator"
    Params = Params
    INPUTS = {"manifests": Port(schemas.MANIFEST, required=True), "items": Port(schemas.ITEM, required=True)}
    OUTPUTS = {"acks": Port(schemas.ACK), "labelled": Port(schemas.LABELLED)}

    def setup(self) -> None:
        self.dataset = Dataset(dataset_path(self.storage))
        self.manifests: dict[tuple, list[str]] = {}  # (robot, sampler, round) -> the cache's item ids
        self.missing: dict[tuple, set[str]] = {}  # ... and those not yet in the dataset
        self.new_items: dict[tuple, int] = {}
        self.done: set[tuple] = set()
        self.targets = self._targets()
        self.teacher, self.annotator = None, "ground_truth"
        if self.params.teacher is not None:
            torch.set_num_threads(self.params.threads)
            t = self.params.teacher
            path = t.weights if t.weights.is_absolute() else self.topo.path.parent / t.weights
            self.teacher = perception.load_model(t.arch, t.num_classes, path, t.format, head="load")
            self.annotator = f"teacher:{path.name}"

    def _targets(self) -> set[int]:
        return {t for st in self.topo.stages.values() if st.kind == "sampler" for t in st.params.targets}

    def teardown(self) -> None:
        self.dataset.close()

    def on_manifests(self, msg: dict) -> None:
        cache = (msg["robot"], msg["sampler"], msg["round"])
        if cache not in self.manifests:
            self.manifests[cache] = list(msg["item_ids"])
            self.missing[cache] = {i for i in msg["item_ids"] if not self.dataset.contains(i)}
            self.new_items[cache] = 0
        self._ack(msg, "", "manifest")
        self._maybe_done(cache)

    def _label(self, msg: dict) -> int | None:
        if self.teacher is None:
            return msg["truth"]
        image = decode_image(msg["image"], msg["format"], tuple(msg["shape"]) or None)
        labels, _, _ = perception.predict(self.teacher, image[np.newaxis])
        return int(labels[0])

    def on_items(self, msg: dict) -> None:
        try:
            label = self._label(msg)
        except ValueError as exc:  # an image the teacher cannot decode: not acknowledged, kept robot-side
            self.counters["undecodable"] += 1
            self.log.warning("item %s: %s", msg["item_id"], exc)
            return
        if label is None:
            self.counters["unlabellable"] += 1  # no ground truth: not acknowledged, so it is kept robot-side
            return
        item_id, inserted = self.dataset.add(
            image=msg["image"], image_format=msg["format"], label=label, round_index=msg["round"],
            robot=msg["robot"], annotator=self.annotator, shape=tuple(msg["shape"]) or None)
        if item_id != msg["item_id"]:
            self.counters["hash_mismatch"] += 1
            self.log.warning("item %s arrived as %s (corrupted in transit?); not acknowledged", msg["item_id"], item_id)
            return
        self.counters["stored" if inserted else "duplicates"] += 1
        self._ack(msg, item_id, "stored" if inserted else "duplicate")
        cache = (msg["robot"], msg["sampler"], msg["round"])
        if cache in self.missing:
            self.missing[cache].discard(item_id)
            self.new_items[cache] += inserted
            self._maybe_done(cache)

    def _ack(self, msg: dict, item_id: str, status: str) -> None:
        self.publish("acks", robot=msg["robot"], sampler=msg["sampler"], round=msg["round"], item_id=item_id,
                     status=status)

    def _maybe_done(self, cache: tuple) -> None:
        if cache in self.done or self.missing[cache]:
            return
        self.done.add(cache)
        robot, sampler, r = cache
        labels = self.dataset.labels(self.manifests[cache])
        targets = sum(label in self.targets for label in labels.values())
        size = self.dataset.count()
        self.publish("labelled", robot=robot, sampler=sampler, round=r, items=len(labels),
                     new_items=self.new_items[cache], targets=targets, dataset_version=self.dataset.version(),
                     dataset_size=size)
        self.log.info("round %d from %s/%s labelled: %d items (%d targets); dataset now %d items", r, robot,
                      sampler, len(labels), targets, size)
