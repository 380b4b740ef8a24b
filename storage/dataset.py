"""The cloud dataset: annotated images, keyed by the hash of their encoded bytes, in the cloud's
database (storage/database.py: a SQLite file, or a PostgreSQL server)."""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from harvestnet.images import Size, decode_image, encode_image
from harvestnet.storage.database import Database

log = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")
BOOTSTRAP_ROUND = -1
_EXTENSIONS = {"png": "png", "jpeg": "jpg", "raw": "png"}  # raw images are exported as PNG
_CHUNK = 256  # ids in one IN (...), items in one page
# An export's files beside its images: a row per image, and the class names in label order.
MANIFEST, CLASSES = "manifest.csv", "classes.txt"
MANIFEST_COLUMNS = (
    "path",
    "id",
    "split",
    "round",
    "robot",
    "label",
    "class",
    "prediction",
    "confidence",
    "track",
    "sampler",
    "annotator",
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    seq {seq},  -- insertion order, and max(seq) is the dataset version
    id TEXT NOT NULL UNIQUE,  -- sha256 of the encoded image
    image {blob} NOT NULL,
    image_format TEXT NOT NULL,
    shape TEXT,               -- JSON [H, W, 3]; required to decode raw images
    label INTEGER NOT NULL,
    split TEXT NOT NULL CHECK (split IN ('train', 'val', 'test')),
    round INTEGER NOT NULL,
    robot TEXT NOT NULL,
    annotator TEXT NOT NULL,
    source TEXT NOT NULL,
    added_at {real} NOT NULL,  -- unix time
    sampler TEXT,             -- the harvest's: which sampler cached it (NULL for D0 and test)
    track TEXT,               -- the track the frame came with, if any
    prediction INTEGER,       -- the robot's predicted class
    confidence {real}         -- the robot's softmax confidence in it
);
CREATE INDEX IF NOT EXISTS items_split ON items (split, seq);
CREATE INDEX IF NOT EXISTS items_round ON items (round);
-- rows no model can be trained on (an image that does not decode, a label of no class): kept, and
-- left out of every training from then on
CREATE TABLE IF NOT EXISTS quarantined (
    id TEXT PRIMARY KEY,
    reason TEXT NOT NULL,
    at {real} NOT NULL
);
"""

# ON CONFLICT(id) rather than INSERT OR IGNORE: OR IGNORE would also silently drop rows that break
# the NOT NULL and CHECK constraints.
_INSERT = """
INSERT INTO items (id, image, image_format, shape, label, split, round, robot, annotator, source,
                   added_at, sampler, track, prediction, confidence)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
ON CONFLICT (id) DO NOTHING
"""
# Columns a dataset made by an earlier version lacks; added when it is opened.
_LATER_COLUMNS = {
    "sampler": "TEXT",
    "track": "TEXT",
    "prediction": "INTEGER",
    "confidence": "{real}",
}


def harvest_fields(item: dict) -> dict:
    """add()'s keyword arguments that come with a harvested Item message (bus/schemas.py), all
    but the label and the annotator, which are the annotator's."""
    prediction = item.get("prediction") or {}
    label, confidences = prediction.get("label"), prediction.get("confidences")
    known = isinstance(label, int) and not isinstance(label, bool) and label >= 0
    confidence = (
        confidences[label]
        if known and isinstance(confidences, list) and label < len(confidences)
        else None
    )
    return dict(
        image=item["image"],
        image_format=item["format"],
        round_index=item["round"],
        robot=item["robot"],
        sampler=item["sampler"],
        shape=tuple(item["shape"]) or None,
        track=item.get("track"),
        prediction=label if known else None,
        confidence=float(confidence) if isinstance(confidence, (int, float)) else None,
    )


def content_hash(image: bytes) -> str:
    return hashlib.sha256(image).hexdigest()


def _retried(method):
    """A method that is one transaction (or reads) runs again whole if the server's link broke."""

    @functools.wraps(method)
    def run(self, *args, **kwargs):
        return self._db.retrying(lambda: method(self, *args, **kwargs))

    return run


class Dataset:
    def __init__(self, where: Path | str, *, val_fraction: float = 0.2, any_thread: bool = False):
        """where: a SQLite file, or a PostgreSQL URL (storage/database.py). any_thread: the
        connection may be used from threads other than the one that opened it; the caller then
        makes sure only one thread uses it at a time (the web annotator's lock)."""
        if not 0.0 <= val_fraction <= 1.0:
            raise ValueError(f"val_fraction must lie in [0, 1], got {val_fraction}")
        self._val_fraction = val_fraction
        self._db = Database(where, any_thread=any_thread)
        self._db.create(_SCHEMA)
        self._db.add_columns("items", _LATER_COLUMNS)

    @_retried
    def add(
        self,
        *,
        image: bytes,
        image_format: str,
        label: int,
        round_index: int,
        robot: str,
        annotator: str,
        shape: Sequence[int] | None = None,
        source: str = "harvest",
        split: str | None = None,
        track: str | None = None,
        sampler: str | None = None,
        prediction: int | None = None,
        confidence: float | None = None,
    ) -> tuple[str, bool]:
        """Stores one annotated image; returns (item id, whether it was new).

        An image already stored (same bytes) is left as it is, label and split included.
        split None assigns train/val deterministically from the hash of the image's track (the
        physical object or stretch of clip it shows, so a track's near-copies land on one side),
        or of the image when its track is not known; "test" only via add_test_set.
        """
        _refuse_test(split)
        with self._db.transaction():
            return self._insert(
                image=image,
                image_format=image_format,
                label=label,
                round_index=round_index,
                robot=robot,
                annotator=annotator,
                shape=shape,
                source=source,
                split=split,
                track=track,
                sampler=sampler,
                prediction=prediction,
                confidence=confidence,
            )

    @_retried
    def add_many(self, items: Iterable[dict]) -> int:
        """Adds items (dicts of add's keyword arguments) in one transaction; returns how many were new."""
        with self._db.transaction():
            new = 0
            for item in items:
                _refuse_test(item.get("split"))
                new += self._insert(**item)[1]
            return new

    @_retried
    def bootstrap(
        self,
        images: np.ndarray,
        labels: np.ndarray,
        *,
        groups: Sequence[str] | None = None,
        image_format: str = "png",
    ) -> int:
        """Adds D0, the initial training data, as round -1; idempotent. Returns how many were new.

        groups names what each image shows (e.g. its track: 30 frames of one sign). A group lands
        whole in train or in val, so validation never scores near-copies of training images.
        Without groups, each image's split comes from its hash."""
        splits = self._group_splits(labels, groups) if groups is not None else [None] * len(images)
        return self.add_many(
            _encoded(images, labels, image_format, source="bootstrap", splits=splits)
        )

    @_retried
    def add_test_set(
        self, images: np.ndarray, labels: np.ndarray, *, image_format: str = "png"
    ) -> int:
        """Adds the independent test set (split "test"); idempotent. Returns how many were new."""
        with self._db.transaction():
            return sum(
                self._insert(**item)[1]
                for item in _encoded(
                    images, labels, image_format, source="test", splits=["test"] * len(images)
                )
            )

    @_retried
    def arrays(
        self,
        split: str | Sequence[str],
        *,
        robots: Sequence[str] | None = None,
        size: Size | None = None,
        classes: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Decoded images (N, H, W, 3) uint8, labels int64 and item ids of the splits, in insertion
        order; with `robots`, only what those robots harvested (and D0). Items keep the size they
        came at (a 720p harvest beside a 32x32 D^0): `size` (a model's input) decodes each to it,
        and is needed when the sizes differ. No items gives images of shape (0, 0, 0, 3).

        A row whose image does not decode, or whose label is none of `classes` classes, is
        quarantined (logged once, left out from then on): one poisoned row must not fail every
        training after it."""
        where, params = _split_filter(split)
        where += " AND id NOT IN (SELECT id FROM quarantined)"
        if robots is not None:
            within = f"robot IN ({','.join('?' * len(robots))})" if robots else "FALSE"
            where += f" AND (source != 'harvest' OR {within})"
            params += list(robots)
        rows = self._db.execute(
            f"SELECT id, image, image_format, shape, label FROM items WHERE {where} ORDER BY seq",
            params,
        ).fetchall()
        decoded, kept = [], []
        for row in rows:
            item_id, image, fmt, shape, label = row
            try:
                if classes is not None and not 0 <= label < classes:
                    raise ValueError(f"label {label} is none of the {classes} classes")
                decoded.append(decode_image(image, fmt, _shape(shape), size))
            except ValueError as exc:
                self._quarantine(item_id, str(exc))
            else:
                kept.append(row)
        rows = kept
        if not rows:
            return np.zeros((0, 0, 0, 3), np.uint8), np.zeros(0, np.int64), []
        sizes = {image.shape for image in decoded}
        if len(sizes) > 1:
            raise ValueError(
                f"the {split} images come in {len(sizes)} sizes ({', '.join(map(str, sorted(sizes)[:3]))}"
                "...): ask for a size"
            )
        images = np.stack(decoded)
        labels = np.array([row[4] for row in rows], dtype=np.int64)
        return images, labels, [row[0] for row in rows]

    def _quarantine(self, item_id: str, reason: str) -> None:
        self._db.execute(
            "INSERT INTO quarantined (id, reason, at) VALUES (?, ?, ?) ON CONFLICT (id) DO NOTHING",
            (item_id, reason, time.time()),
        )
        log.warning("item %s quarantined: %s; left out of training from now on", item_id, reason)

    @_retried
    def quarantined(self) -> dict[str, str]:
        """Item id -> why it is left out of training."""
        return dict(self._db.execute("SELECT id, reason FROM quarantined").fetchall())

    @_retried
    def count(
        self,
        split: str | Sequence[str] | None = None,
        *,
        round_index: int | None = None,
        source: str | None = None,
    ) -> int:
        where, params = ["TRUE"], []
        if split is not None:
            clause, splits = _split_filter(split)
            where.append(clause)
            params += splits
        for column, value in (("round", round_index), ("source", source)):
            if value is not None:
                where.append(f"{column} = ?")
                params.append(value)
        return self._db.execute(
            f"SELECT COUNT(*) FROM items WHERE {' AND '.join(where)}", params
        ).fetchone()[0]

    @_retried
    def contains(self, item_id: str) -> bool:
        return (
            self._db.execute("SELECT 1 FROM items WHERE id = ?", (item_id,)).fetchone() is not None
        )

    @_retried
    def labels(self, item_ids: Iterable[str]) -> dict[str, int]:
        """Label of each of the given items that is stored; absent ones are left out."""
        ids, labels = list(item_ids), {}
        for at in range(0, len(ids), _CHUNK):
            chunk = ids[at : at + _CHUNK]
            labels.update(
                self._db.execute(
                    f"SELECT id, label FROM items WHERE id IN ({','.join('?' * len(chunk))})", chunk
                ).fetchall()
            )
        return labels

    @_retried
    def relabel(self, item_id: str, label: int, *, annotator: str) -> bool:
        """Gives a stored item another label (a person undid and corrected theirs); returns whether
        the label changed. The test set is never relabelled.

        A changed item moves to a new seq above every other, in the same statement, so version() grows
        and a model tagged with the old version is known to predate the change. Deleting and
        re-inserting would not do that for the newest item: SQLite would hand its seq out again.
        The item then counts as added last (insertion order, added_at).
        """
        with self._db.transaction():
            row = self._db.execute(
                "SELECT label, split FROM items WHERE id = ?", (item_id,)
            ).fetchone()
            if row is None:
                raise KeyError(f"no item {item_id} in the dataset")
            if row[1] == "test":
                raise ValueError(f"item {item_id} is in the test set, which is never relabelled")
            if row[0] == int(label):
                return False
            self._db.execute(
                "UPDATE items SET seq = {next_seq}, label = ?, annotator = ?, added_at = ?"
                " WHERE id = ?",
                (int(label), annotator, time.time(), item_id),
            )
            return True

    @_retried
    def version(self) -> int:
        """Grows with every new item and every relabel (items are never deleted): tags a model with
        the data it saw."""
        return self._db.execute("SELECT COALESCE(MAX(seq), 0) FROM items").fetchone()[0]

    @_retried
    def rounds_summary(self) -> list[dict]:
        """Per round, in round order: {"round", "items", "labels": {label: count}}; the test set is left out."""
        rows = self._db.execute(
            "SELECT round, label, COUNT(*) FROM items WHERE split != 'test'"
            " GROUP BY round, label ORDER BY round, label"
        ).fetchall()
        summary: dict[int, dict] = {}
        for round_index, label, n in rows:
            entry = summary.setdefault(
                round_index, {"round": round_index, "items": 0, "labels": {}}
            )
            entry["items"] += n
            entry["labels"][label] = n
        return list(summary.values())

    def export(
        self,
        directory: Path,
        class_names: Sequence[str] | None = None,
        splits: Sequence[str] = SPLITS,
        *,
        folder_names: bool = True,
    ) -> int:
        """Writes <directory>/<split>/<NN-class>/<item id>.png|jpg for the items of `splits`, with
        MANIFEST (a row per file: what the dataset knows of it) and CLASSES (the names in label
        order); returns how many images were written. A folder is the label, zero-padded so that
        the folders sort in label order (what torchvision's ImageFolder numbers them by), then the
        class's name (folder_names=False: the number alone)."""
        directory = Path(directory)
        names = list(class_names) if class_names is not None else None
        top = max(len(names or ()) - 1, self._max_label())
        width = len(str(top))
        written = 0
        directory.mkdir(parents=True, exist_ok=True)
        with open(directory / MANIFEST, "w", newline="") as f:
            manifest = csv.DictWriter(f, MANIFEST_COLUMNS, extrasaction="ignore")
            manifest.writeheader()
            for item in self.items(splits):
                label = item["label"]
                folder = f"{label:0{width}d}"
                if names is not None and folder_names:
                    folder += f"-{names[label]}"
                path = (
                    Path(item["split"])
                    / folder
                    / f"{item['id']}.{_EXTENSIONS[item['image_format']]}"
                )
                (directory / path.parent).mkdir(parents=True, exist_ok=True)
                image = item["image"]
                if item["image_format"] == "raw":
                    image = encode_image(decode_image(image, "raw", item["shape"]), "png")
                (directory / path).write_bytes(image)
                manifest.writerow(
                    {
                        **item,
                        "path": path.as_posix(),
                        "class": names[label] if names is not None else label,
                    }
                )
                written += 1
        (directory / CLASSES).write_text(
            "".join(f"{n}\n" for n in (names if names is not None else range(top + 1)))
        )
        return written

    def _max_label(self) -> int:
        return self._db.retrying(
            lambda: self._db.execute("SELECT COALESCE(MAX(label), 0) FROM items").fetchone()[0]
        )

    def items(self, splits: Sequence[str] = SPLITS) -> Iterator[dict]:
        """The items of `splits` in the order they were added, each a dict of its columns (shape
        as a tuple or None). Read a page at a time: a server's client would hold every image."""
        where, params = _split_filter(splits)
        after = None
        while True:
            page = self._db.retrying(
                lambda: self._db.execute(
                    f"SELECT * FROM items WHERE {where} AND seq > ? ORDER BY seq LIMIT {_CHUNK}",
                    [*params, -1 if after is None else after],
                )
            )
            columns = [c[0] for c in page.description]
            rows = page.fetchall()
            for row in rows:
                item = dict(zip(columns, row))
                item["shape"] = _shape(item["shape"])
                yield item
            if len(rows) < _CHUNK:
                return
            after = item["seq"]

    def close(self) -> None:
        self._db.close()

    def _insert(
        self,
        *,
        image: bytes,
        image_format: str,
        label: int,
        round_index: int,
        robot: str,
        annotator: str,
        shape: Sequence[int] | None = None,
        source: str = "harvest",
        split: str | None = None,
        track: str | None = None,
        sampler: str | None = None,
        prediction: int | None = None,
        confidence: float | None = None,
    ) -> tuple[str, bool]:
        item_id = content_hash(image)
        if split is None:
            split = self._split_of(item_id if track is None else content_hash(track.encode()))
        _check_split(split)
        if image_format not in _EXTENSIONS:
            raise ValueError(f"unknown image format {image_format!r}")
        if image_format == "raw" and shape is None:
            raise ValueError("a raw image needs its shape")
        cursor = self._db.execute(
            _INSERT,
            (
                item_id,
                bytes(image),
                image_format,
                None if shape is None else json.dumps([int(s) for s in shape]),
                int(label),
                split,
                int(round_index),
                robot,
                annotator,
                source,
                time.time(),
                sampler,
                track,
                prediction,
                confidence,
            ),
        )
        return item_id, cursor.rowcount == 1

    def _split_of(self, item_id: str) -> str:
        return "val" if int(item_id[:8], 16) % 1000 < self._val_fraction * 1000 else "train"

    def _group_splits(self, labels: np.ndarray, groups: Sequence[str]) -> list[str]:
        """Per class, its groups in a hash order; the first val_fraction of them (rounded, and at
        least one group left to train on) go to val. Per class, so a class with few groups, like
        D0's 2 target tracks, is not left without training images by chance."""
        if len(groups) != len(labels):
            raise ValueError(f"{len(labels)} labels but {len(groups)} groups")
        by_class: dict[int, set[str]] = {}
        for label, group in zip(labels, groups):
            by_class.setdefault(int(label), set()).add(str(group))
        val = set()
        for label, members in by_class.items():
            order = sorted(members, key=lambda g: content_hash(g.encode()))
            count = min(math.floor(self._val_fraction * len(order) + 0.5), len(order) - 1)
            val.update((label, g) for g in order[:count])
        return [
            "val" if (int(label), str(group)) in val else "train"
            for label, group in zip(labels, groups)
        ]


def _refuse_test(split: str | None) -> None:
    # Only add_test_set fills "test", so harvested or bootstrap data cannot leak into it.
    if split == "test":
        raise ValueError('the "test" split is only filled by add_test_set')


def _split_filter(split: str | Sequence[str]) -> tuple[str, list[str]]:
    """SQL condition and parameters selecting one split or several."""
    splits = [split] if isinstance(split, str) else list(split)
    for name in splits:
        _check_split(name)
    return f"split IN ({','.join('?' * len(splits))})", splits


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")


def _shape(shape_json: str | None) -> tuple[int, int, int] | None:
    return None if shape_json is None else tuple(json.loads(shape_json))


def _encoded(
    images: np.ndarray,
    labels: np.ndarray,
    image_format: str,
    *,
    source: str,
    splits: Sequence[str | None],
) -> list[dict]:
    """add() keyword arguments for a labelled array set that did not come from a robot."""
    if len(images) != len(labels):
        raise ValueError(f"{len(images)} images but {len(labels)} labels")
    return [
        dict(
            image=encode_image(np.asarray(image), image_format),
            image_format=image_format,
            label=int(label),
            round_index=BOOTSTRAP_ROUND,
            robot=source,
            annotator=source,
            shape=image.shape,
            source=source,
            split=split,
        )
        for image, label, split in zip(images, labels, splits)
    ]
