"""msgpack codec with schema name and version; anything malformed raises MalformedMessage."""
from __future__ import annotations

from typing import Any

import msgpack

from harvestnet.bus.schemas import ALL, Schema

MAX_PAYLOAD = max(s.max_bytes for s in ALL.values())  # the largest any schema accepts


class MalformedMessage(ValueError):
    """The payload is not the message the port expects. `kind` groups errors for counting."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


def encode(schema: Schema, **fields: Any) -> bytes:
    missing = schema.fields.keys() - fields.keys()
    if missing:
        raise ValueError(f"{schema.name} needs {', '.join(sorted(missing))}")
    return msgpack.packb({"schema": schema.name, "v": schema.version, **fields}, use_bin_type=True)


def decode(payload: bytes, expected: Schema) -> dict[str, Any]:
    if len(payload) > expected.max_bytes:  # checked first: parsing a huge payload is the cost to avoid
        raise MalformedMessage("oversized", f"{len(payload)} bytes > {expected.max_bytes} for {expected.name}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MalformedMessage("not-msgpack", str(exc)[:120]) from None
    if not isinstance(msg, dict):
        raise MalformedMessage("not-a-map", type(msg).__name__)
    name = msg.get("schema")
    if name != expected.name:
        raise MalformedMessage("wrong-schema", f"got {name!r}, expected {expected.name}")
    if msg.get("v") != expected.version:
        raise MalformedMessage("wrong-version", f"{name} v{msg.get('v')!r}, this build reads v{expected.version}")
    for field, types in expected.fields.items():
        if field not in msg:
            raise MalformedMessage("missing-field", f"{name}.{field}")
        value = msg[field]
        # bool is an int in Python; a bool where a number is expected is still a wrong type
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in _tuple(types)):
            raise MalformedMessage("wrong-type", f"{name}.{field} is {type(value).__name__}")
    return msg


def schema_of(payload: bytes) -> str | None:
    """The schema name of a payload, for tools that listen to any key; None if unreadable."""
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    return msg.get("schema") if isinstance(msg, dict) and msg.get("schema") in ALL else None


def _tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)
