"""The JSON and MCAP form of the bus's messages: what harvestnet-tap record writes, what
harvestnet-replay and an MCAP frame source read back.

A message's JSON form has its schema's bytes fields as base64 strings and any other bytes tagged
({"$base64": ...}), so from_json restores every byte. A recorded Frame is also a Foxglove
CompressedImage (its image under `data`, a `timestamp` from t_ns). A recording is MCAP: one
channel per key, JSON messages with JSON schemas (docs/tools.md).
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from typing import Any

from mcap.writer import Writer

from harvestnet.bus.codec import Wire, encode
from harvestnet.bus.schemas import ALL, FRAME, Schema

BYTES_TAG = "$base64"  # bytes outside a schema's bytes fields, in JSON: {"$base64": "..."}


# ---- the JSON form (echo --json, record, replay) ------------------------------------------------


def to_json(msg: dict[str, Any]) -> dict[str, Any]:
    """Schema bytes fields as base64 strings; any other bytes tagged, so from_json restores them exactly."""
    fields = ALL[msg["schema"]].fields
    return {
        k: base64.b64encode(v).decode("ascii") if fields.get(k) is bytes else _tag_bytes(v)
        for k, v in msg.items()
    }


def from_json(body: dict[str, Any]) -> dict[str, Any]:
    fields = ALL[body["schema"]].fields
    return {
        k: base64.b64decode(v, validate=True) if fields.get(k) is bytes else _untag_bytes(v)
        for k, v in body.items()
    }


def _tag_bytes(value: Any) -> Any:
    if isinstance(value, bytes):
        return {BYTES_TAG: base64.b64encode(value).decode("ascii")}
    if isinstance(value, dict):
        return {k: _tag_bytes(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_tag_bytes(v) for v in value]
    return value


def _untag_bytes(value: Any) -> Any:
    if isinstance(value, dict):
        if value.keys() == {BYTES_TAG}:
            return base64.b64decode(value[BYTES_TAG], validate=True)
        return {k: _untag_bytes(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_untag_bytes(v) for v in value]
    return value


def to_record(msg: dict[str, Any]) -> dict[str, Any]:
    """What record writes: the JSON form; a Frame also as a foxglove.CompressedImage (its frame_id
    and format already are), with the image under `data` and a timestamp from t_ns."""
    body = to_json(msg)
    if msg["schema"] == FRAME.name:
        body["data"] = body.pop("image")
        body["timestamp"] = {
            "sec": msg["t_ns"] // 1_000_000_000,
            "nsec": msg["t_ns"] % 1_000_000_000,
        }
    return body


def from_record(body: dict[str, Any]) -> dict[str, Any]:
    """The message a recorded JSON body was made from (inverse of to_record)."""
    if body.get("schema") == FRAME.name:
        body = {k: v for k, v in body.items() if k not in ("data", "timestamp")} | {
            "image": body["data"]
        }
    return from_json(body)


def message_of(body: dict[str, Any]) -> tuple[Schema, dict[str, Any]]:
    """(schema, fields) of one recorded JSON body; ValueError/KeyError if it is not a message this
    build reads."""
    msg = from_record(body)
    schema = ALL[msg.pop("schema")]
    version = msg.pop("v")
    if version != schema.version:
        raise ValueError(f"{schema.name} v{version}: this build reads v{schema.version}")
    return schema, msg


def payload_of(data: bytes) -> tuple[str, Wire]:
    """(schema name, what a put of it carries) of one recorded JSON message, in the wire form its
    stage sends (bus/codec.py); ValueError/KeyError if it is not one."""
    body = json.loads(data)
    if not isinstance(body, dict):
        raise ValueError("not a JSON object")
    schema, msg = message_of(body)
    return schema.name, encode(schema, **msg)


# ---- MCAP ---------------------------------------------------------------------------------------

# Foxglove recognises an image only by this schema name; our own name is the JSON schema's title
# and every message's "schema" field.
FOXGLOVE_IMAGE = "foxglove.CompressedImage"
_JSON_TYPES = {
    str: "string",
    int: "integer",
    float: "number",
    bool: "boolean",
    list: "array",
    dict: "object",
    type(None): "null",
}
_BASE64 = {"type": "string", "contentEncoding": "base64"}
_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}


def record_schema(schema: Schema) -> tuple[str, dict[str, Any]]:
    """(MCAP schema name, JSON schema) of a message type as record writes it."""
    props: dict[str, Any] = {"schema": {"const": schema.name}, "v": {"const": schema.version}}
    for field, types in (schema.fields | schema.optional).items():
        props[field] = dict(_BASE64) if types is bytes else _json_type(types)
    name = schema.name
    if schema is FRAME:
        props["data"] = props.pop("image")
        props["timestamp"] = _TIME
        name = FOXGLOVE_IMAGE
    required = sorted(props.keys() - schema.optional.keys())
    return name, {"title": schema.name, "type": "object", "properties": props, "required": required}


def _json_type(types: type | tuple[type, ...]) -> dict[str, Any]:
    names = list(
        dict.fromkeys(_JSON_TYPES[t] for t in (types if isinstance(types, tuple) else (types,)))
    )
    if "number" in names and "integer" in names:  # every JSON integer is a number
        names.remove("integer")
    return {"type": names[0] if len(names) == 1 else names}


class Recorder:
    """Writes decoded messages to MCAP: one channel per key, JSON messages with JSON schemas."""

    def __init__(self, file) -> None:
        self._writer = Writer(file)  # chunked and indexed (Foxglove seeks), zstd
        self._writer.start(profile="", library="harvestnet-tap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = defaultdict(int)
        self.counts: dict[str, int] = defaultdict(int)

    def add(self, key: str, msg: dict[str, Any], log_ns: int, publish_ns: int) -> None:
        data = json.dumps(to_record(msg), separators=(",", ":")).encode()
        self._sequence[key] += 1
        self._writer.add_message(
            self._channel(key, ALL[msg["schema"]]),
            log_time=log_ns,
            data=data,
            publish_time=publish_ns,
            sequence=self._sequence[key],
        )
        self.counts[key] += 1

    def _channel(self, key: str, schema: Schema) -> int:
        if key not in self._channels:
            if schema.name not in self._schemas:
                name, body = record_schema(schema)
                self._schemas[schema.name] = self._writer.register_schema(
                    name, "jsonschema", json.dumps(body).encode()
                )
            self._channels[key] = self._writer.register_channel(
                key, "json", self._schemas[schema.name]
            )
        return self._channels[key]

    def finish(self) -> None:
        self._writer.finish()
