"""The wire format: msgpack with schema name and version; anything malformed raises MalformedMessage.

What one put carries is a `Wire`: the Zenoh payload and, for a message whose schema has a blob
field (BLOB: a Frame's or an Item's image), the Zenoh attachment. Such a message travels as its
blob's bytes, untouched, as the payload and its other fields, {"schema", "v", **fields}, msgpack,
as the attachment: the image is never copied into or out of msgpack (docs/benchmarks.md, bus hop).
Any other payload, with no attachment, holds one message, {"schema", "v", **fields}, or a batch
of messages of one schema, {"schema", "v", "batch": [{**fields}, ...]}: one put for what a stage
made of one batch of input (the inference's predictions of one model call), so the per-put cost is
paid once per batch. The stages never batch a blob schema (one image per put is the cheap way), but
a batch of them, or an older writer's message with its image inside the map, reads all the same.
`decode_all` reads either; `decode` reads one message only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack

from harvestnet.bus.schemas import ALL, FRAME, ITEM, Schema

MAX_PAYLOAD = max(s.max_bytes for s in ALL.values())  # the largest any schema accepts
# The bytes field of a schema that travels as the Zenoh payload, the rest in the attachment.
BLOB = {FRAME.name: "image", ITEM.name: "image"}


@dataclass(frozen=True, slots=True)
class Wire:
    """What one put carries (see the module's docstring). len() is every byte of it, for limits."""

    payload: bytes
    attachment: bytes | None = None

    def __len__(self) -> int:
        return len(self.payload) + (len(self.attachment) if self.attachment is not None else 0)

    @property
    def head(self) -> bytes:
        """The msgpack part: the attachment if there is one, else the payload."""
        return self.payload if self.attachment is None else self.attachment


class MalformedMessage(ValueError):
    """The payload is not the message the port expects. `kind` groups errors for counting."""

    def __init__(self, kind: str, detail: str):
        self.kind = kind
        super().__init__(f"{kind}: {detail}")


def encode(schema: Schema, **fields: Any) -> Wire:
    _require(schema, fields)
    head = {"schema": schema.name, "v": schema.version}
    blob = BLOB.get(schema.name)
    if blob is None:
        return Wire(msgpack.packb(head | fields, use_bin_type=True))
    image = fields[blob]
    if not isinstance(image, bytes | bytearray):
        raise ValueError(f"{schema.name}.{blob} is {type(image).__name__}, not bytes")
    rest = {k: v for k, v in fields.items() if k != blob}
    return Wire(image, msgpack.packb(head | rest, use_bin_type=True))


def encode_batch(schema: Schema, messages: list[dict[str, Any]]) -> Wire:
    """Several messages' fields in one payload (see the module's docstring)."""
    for fields in messages:
        _require(schema, fields)
    return Wire(
        msgpack.packb(
            {"schema": schema.name, "v": schema.version, "batch": messages}, use_bin_type=True
        )
    )


def _require(schema: Schema, fields: dict[str, Any]) -> None:
    missing = schema.fields.keys() - fields.keys()
    if missing:
        raise ValueError(f"{schema.name} needs {', '.join(sorted(missing))}")


def decode(wire: Wire | bytes, expected: Schema) -> dict[str, Any]:
    """One message; `wire` as a subscriber got it, or bare bytes: a payload without attachment."""
    msg = _envelope(wire, expected)
    if "batch" in msg:
        raise MalformedMessage(
            "batch", f"a batch of {expected.name} where one message was expected"
        )
    _check_fields(msg, expected)
    return msg


def decode_all(
    wire: Wire | bytes, expected: Schema
) -> tuple[list[dict[str, Any]], list[MalformedMessage]]:
    """(the messages, what was wrong with those that are not): one message or a batch.
    A bad envelope raises; within a batch each message is checked on its own, so one bad message
    costs only itself."""
    msg = _envelope(wire, expected)
    if "batch" not in msg:
        _check_fields(msg, expected)
        return [msg], []
    if not isinstance(msg["batch"], list):
        raise MalformedMessage(
            "wrong-type", f"{expected.name}.batch is {type(msg['batch']).__name__}"
        )
    good, bad = [], []
    for fields in msg["batch"]:
        try:
            if not isinstance(fields, dict):
                raise MalformedMessage(
                    "not-a-map", f"a {type(fields).__name__} in a batch of {expected.name}"
                )
            one = {"schema": msg["schema"], "v": msg["v"], **fields}
            _check_fields(one, expected)
            good.append(one)
        except MalformedMessage as exc:
            bad.append(exc)
    return good, bad


def _envelope(wire: Wire | bytes, expected: Schema) -> dict[str, Any]:
    if not isinstance(wire, Wire):
        wire = Wire(wire)
    # checked first: parsing a huge payload is the cost to avoid
    if len(wire) > expected.max_bytes:
        raise MalformedMessage(
            "oversized", f"{len(wire)} bytes > {expected.max_bytes} for {expected.name}"
        )
    try:
        msg = msgpack.unpackb(wire.head, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MalformedMessage("not-msgpack", str(exc)[:120]) from None
    if not isinstance(msg, dict):
        raise MalformedMessage("not-a-map", type(msg).__name__)
    name = msg.get("schema")
    if name not in expected.accepted:
        raise MalformedMessage(
            "wrong-schema", f"got {name!r}, expected {' or '.join(expected.accepted)}"
        )
    version = (
        expected.version if name == expected.name else ALL[name].version
    )  # a view reads each at its own
    if msg.get("v") != version:
        raise MalformedMessage(
            "wrong-version", f"{name} v{msg.get('v')!r}, this build reads v{version}"
        )
    if wire.attachment is not None:
        blob = BLOB.get(name)
        if blob is None or blob in msg or "batch" in msg:
            raise MalformedMessage(
                "wrong-form", f"{name} with an attachment (only {', '.join(BLOB)} carry one, alone)"
            )
        msg[blob] = wire.payload
    return msg


def _check_fields(msg: dict[str, Any], expected: Schema) -> None:
    for field, types in expected.fields.items():
        if field not in msg:
            raise MalformedMessage("missing-field", f"{expected.name}.{field}")
        _check_type(msg, expected, field, types)
    for field, types in expected.optional.items():
        if field in msg:
            _check_type(msg, expected, field, types)


def _check_type(
    msg: dict[str, Any], expected: Schema, field: str, types: type | tuple[type, ...]
) -> None:
    value = msg[field]
    # bool is an int in Python; a bool where a number is expected is still a wrong type
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in _tuple(types)):
        raise MalformedMessage("wrong-type", f"{expected.name}.{field} is {type(value).__name__}")


def schema_of(wire: Wire | bytes) -> str | None:
    """The schema name of a message, for tools that listen to any key; None if unreadable."""
    if not isinstance(wire, Wire):
        wire = Wire(wire)
    try:
        msg = msgpack.unpackb(wire.head, raw=False)
    except Exception:
        return None
    return msg.get("schema") if isinstance(msg, dict) and msg.get("schema") in ALL else None


def _tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)
