"""Versioned models on disk: <root>/v000003.model (opaque bytes) beside v000003.json (its meta).

The .json is written last and marks the version as saved: a crash between the two files leaves
a .model without meta, which is not listed and may be overwritten by the next save.
"""

from __future__ import annotations

import hashlib
import json
import re
from datetime import UTC, datetime
from pathlib import Path

from harvestnet.storage.files import write_atomic

_META_NAME = re.compile(r"v(\d{6,})\.json")


class ModelRegistry:
    def __init__(self, root: Path):
        self._root = Path(root)
        self._root.mkdir(parents=True, exist_ok=True)

    @property
    def root(self) -> Path:
        return self._root

    def save(self, version: int, payload: bytes, meta: dict) -> Path:
        """Stores a version; returns the .model path. Saving the same bytes again is a no-op,
        other bytes for a saved version raise ValueError."""
        if version < 0:
            raise ValueError(f"a version is a non-negative integer, got {version}")
        model_path, meta_path = self._paths(version)
        digest = hashlib.sha256(payload).hexdigest()
        # The registry records these; meta may carry them too, but only with the same values.
        own = {"version": version, "sha256": digest, "size": len(payload)}
        if clash := {key: meta[key] for key in own if key in meta and meta[key] != own[key]}:
            raise ValueError(f"meta {clash} disagrees with the saved model's {own}")
        if meta_path.exists():
            if json.loads(meta_path.read_text())["sha256"] != digest:
                raise ValueError(f"model version {version} is already saved with other bytes")
            return model_path
        record = {**meta, **own, "saved_at": datetime.now(UTC).isoformat()}
        meta_bytes = json.dumps(record, indent=2).encode()  # fails before anything is written
        write_atomic(model_path, bytes(payload), durable=True)
        write_atomic(meta_path, meta_bytes, durable=True)
        return model_path

    def load(self, version: int) -> tuple[bytes, dict]:
        """The payload and meta of a saved version; ValueError if the payload fails its checksum."""
        model_path, meta_path = self._paths(version)
        meta = json.loads(meta_path.read_text())
        payload = model_path.read_bytes()
        if hashlib.sha256(payload).hexdigest() != meta["sha256"]:
            raise ValueError(f"{model_path} does not match the sha256 in {meta_path.name}")
        return payload, meta

    def latest(self) -> tuple[int, bytes, dict] | None:
        versions = self.versions()
        if not versions:
            return None
        return versions[-1], *self.load(versions[-1])

    def versions(self) -> list[int]:
        """Saved versions, ascending."""
        return sorted(
            int(m.group(1)) for p in self._root.iterdir() if (m := _META_NAME.fullmatch(p.name))
        )

    def _paths(self, version: int) -> tuple[Path, Path]:
        stem = self._root / f"v{version:06d}"
        return stem.with_suffix(".model"), stem.with_suffix(".json")
