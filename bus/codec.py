"""msgpack codec with schema name and version; anything malformed raises MalformedMessage.

A payload holds one message, {"schema", "v", **fields}, or a batch of messages of one schema,
{"schema", "v", "batch": [{**fields}, ...]}: one put for what a stage made of one batch of input
(the inference's predictions of one model call), so the per-put cost is paid once per batch.
`decode_all` reads either; `decode` reads one message only.
"""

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


def encode_batch(schema: Schema, messages: list[dict[str, Any]]) -> bytes:
    """Several messages' fields in one payload (see the module's docstring)."""
    for fields in messages:
        missing = schema.fields.keys() - fields.keys()
        if missing:
            raise ValueError(f"{schema.name} needs {', '.join(sorted(missing))}")
    return msgpack.packb(
        {"schema": schema.name, "v": schema.version, "batch": messages}, use_bin_type=True
    )


def decode(payload: bytes, expected: Schema) -> dict[str, Any]:
    msg = _envelope(payload, expected)
    if "batch" in msg:
        raise MalformedMessage(
            "batch", f"a batch of {expected.name} where one message was expected"
        )
    _check_fields(msg, expected)
    return msg


def decode_all(
    payload: bytes, expected: Schema
) -> tuple[list[dict[str, Any]], list[MalformedMessage]]:
    """(the messages, what was wrong with those that are not): a payload of one message or a batch.
    A bad envelope raises; within a batch each message is checked on its own, so one bad message
    costs only itself."""
    msg = _envelope(payload, expected)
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


def _envelope(payload: bytes, expected: Schema) -> dict[str, Any]:
    # checked first: parsing a huge payload is the cost to avoid
    if len(payload) > expected.max_bytes:
        raise MalformedMessage(
            "oversized", f"{len(payload)} bytes > {expected.max_bytes} for {expected.name}"
        )
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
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


def schema_of(payload: bytes) -> str | None:
    """The schema name of a payload, for tools that listen to any key; None if unreadable."""
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    return msg.get("schema") if isinstance(msg, dict) and msg.get("schema") in ALL else None


def _tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)
