"""The JSON and MCAP form of the bus's messages: what harvestnet-tap record writes, what
harvestnet-replay and an MCAP frame source read back.

A message's JSON form has its schema's float32 arrays (a Prediction's confidences and embedding)
as lists of numbers, its other bytes fields as base64 strings and any other bytes tagged
({"$base64": ...}), so from_json restores every byte. A recorded Frame is also a Foxglove image
(frame_image: a CompressedImage, or a RawImage when raw, its image under `data`, a `timestamp`
from t_ns). A recording is MCAP: one channel per key, JSON messages with JSON schemas
(docs/tools.md).
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from typing import Any

import numpy as np
from mcap.writer import Writer

from harvestnet.bus.codec import Wire, encode
from harvestnet.bus.schemas import ALL, FRAME, Schema

BYTES_TAG = "$base64"  # bytes outside a schema's bytes fields, in JSON: {"$base64": "..."}


# ---- the JSON form (echo --json, record, replay) ------------------------------------------------


def to_json(msg: dict[str, Any]) -> dict[str, Any]:
    """Float32 arrays as numbers, other schema bytes fields as base64 strings; any other bytes
    tagged, so from_json restores them exactly."""
    schema = ALL[msg["schema"]]
    return {k: _field_to_json(schema, k, v) for k, v in msg.items()}


def from_json(body: dict[str, Any]) -> dict[str, Any]:
    schema = ALL[body["schema"]]
    return {k: _field_from_json(schema, k, v) for k, v in body.items()}


def _field_to_json(schema: Schema, name: str, value: Any) -> Any:
    if schema.fields.get(name) is not bytes:
        return _tag_bytes(value)
    if name in schema.float32:
        # float32 -> float64 -> JSON's shortest repr -> float32 is exact
        return np.frombuffer(value, "<f4").tolist()
    return base64.b64encode(value).decode("ascii")


def _field_from_json(schema: Schema, name: str, value: Any) -> Any:
    if schema.fields.get(name) is not bytes:
        return _untag_bytes(value)
    if name in schema.float32 and isinstance(value, list):  # an older recording's are base64
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            raise ValueError(f"{name}: not a list of numbers")
        return np.asarray(value, "<f4").tobytes()
    return base64.b64decode(value, validate=True)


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
    """What record writes: the JSON form; a Frame also as its Foxglove image (frame_image), the
    image under `data`. ValueError for a raw Frame whose bytes do not fill its shape."""
    if msg["schema"] != FRAME.name:
        return to_json(msg)
    _, image = frame_image(msg)
    body = to_json({k: v for k, v in msg.items() if k != "image"})
    return body | image | {"data": base64.b64encode(image["data"]).decode("ascii")}


def from_record(body: dict[str, Any]) -> dict[str, Any]:
    """The message a recorded JSON body was made from (inverse of to_record)."""
    if body.get("schema") == FRAME.name:
        body = {k: v for k, v in body.items() if k not in _IMAGE_ONLY} | {"image": body["data"]}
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
_UINT32 = {"type": "integer", "minimum": 0}
# a float32 array (Schema.float32), in both MCAP writers
FLOAT_ARRAY = {"type": "array", "items": {"type": "number"}}

# Foxglove's image schemas in their JSON form (times {sec, nsec}, bytes base64), field for field as
# the foxglove-sdk package ships them (tests/test_foxglove_schemas.py). Foxglove recognises an
# image only by the schema name; our own name is the JSON schema's title and every message's
# "schema" field.
COMPRESSED_IMAGE, RAW_IMAGE = "foxglove.CompressedImage", "foxglove.RawImage"
COMPRESSED_FORMATS = ("png", "jpeg")  # what a CompressedImage holds as it is
FOXGLOVE_IMAGES: dict[str, dict[str, Any]] = {
    COMPRESSED_IMAGE: {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": _BASE64,
        "format": {"type": "string"},
    },
    RAW_IMAGE: {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "width": _UINT32,
        "height": _UINT32,
        "encoding": {"type": "string"},
        "step": _UINT32,
        "data": _BASE64,
    },
}
# what a recorded Frame has only as a Foxglove image
_IMAGE_ONLY = {f for props in FOXGLOVE_IMAGES.values() for f in props} - FRAME.fields.keys()


def image_schema(frame: dict[str, Any]) -> str:
    """The Foxglove image schema a Frame is shown as: png and jpeg as they are, raw RGB as rgb8."""
    return RAW_IMAGE if frame["format"] == "raw" else COMPRESSED_IMAGE


def frame_image(frame: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """(schema name, fields) of the Foxglove image a Frame is, `data` its image bytes unchanged and
    `timestamp` its t_ns; ValueError for a raw Frame whose bytes do not fill its (H, W, 3) shape."""
    return foxglove_image(
        frame["frame_id"], frame["t_ns"], frame["image"], frame["format"], frame["shape"]
    )


def foxglove_image(
    frame_id: str, t_ns: int, image: bytes, fmt: str, shape: Any
) -> tuple[str, dict[str, Any]]:
    """(schema name, fields) of an image as both MCAP writers (recordings and round caches) write
    it: png and jpeg as a CompressedImage, raw RGB as an rgb8 RawImage; ValueError for raw bytes
    that do not fill an (H, W, 3) shape, or a format neither takes."""
    stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
    if fmt in COMPRESSED_FORMATS:
        return COMPRESSED_IMAGE, {
            "timestamp": stamp,
            "frame_id": frame_id,
            "data": image,
            "format": fmt,
        }
    if fmt != "raw":
        raise ValueError(f"unknown image format {fmt!r}")
    shape = list(shape or ())
    if len(shape) != 3 or shape[2] != 3 or len(image) != shape[0] * shape[1] * 3:
        raise ValueError(f"a raw frame of {len(image)} bytes is no RGB image of shape {shape}")
    height, width, _ = shape
    return RAW_IMAGE, {
        "timestamp": stamp,
        "frame_id": frame_id,
        "width": width,
        "height": height,
        "encoding": "rgb8",
        "step": width * 3,
        "data": image,
    }


def record_schema(schema: Schema, image: str | None = None) -> tuple[str, dict[str, Any]]:
    """(MCAP schema name, JSON schema) of a message type as record writes it; a Frame as the
    Foxglove `image` schema (image_schema; default a CompressedImage)."""
    props: dict[str, Any] = {"schema": {"const": schema.name}, "v": {"const": schema.version}}
    for field, types in (schema.fields | schema.optional).items():
        if field in schema.float32:
            props[field] = dict(FLOAT_ARRAY)
        else:
            props[field] = dict(_BASE64) if types is bytes else _json_type(types)
    name = schema.name
    if schema is FRAME:
        name = image or COMPRESSED_IMAGE
        del props["image"]
        props |= FOXGLOVE_IMAGES[name]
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
        # by our schema name or key, and a Frame's Foxglove schema (it depends on its format)
        self._schemas: dict[tuple[str, str | None], int] = {}
        self._channels: dict[tuple[str, str | None], int] = {}
        self._sequence: dict[str, int] = defaultdict(int)
        self.counts: dict[str, int] = defaultdict(int)

    def add(self, key: str, msg: dict[str, Any], log_ns: int, publish_ns: int) -> None:
        """Writes one message; ValueError (nothing written) for a Frame that is no image."""
        data = json.dumps(to_record(msg), separators=(",", ":")).encode()
        schema = ALL[msg["schema"]]
        channel = self._channel(key, schema, image_schema(msg) if schema is FRAME else None)
        self._sequence[key] += 1
        self._writer.add_message(
            channel,
            log_time=log_ns,
            data=data,
            publish_time=publish_ns,
            sequence=self._sequence[key],
        )
        self.counts[key] += 1

    def _channel(self, key: str, schema: Schema, image: str | None) -> int:
        if (key, image) not in self._channels:
            if (schema.name, image) not in self._schemas:
                name, body = record_schema(schema, image)
                self._schemas[schema.name, image] = self._writer.register_schema(
                    name, "jsonschema", json.dumps(body).encode()
                )
            self._channels[key, image] = self._writer.register_channel(
                key, "json", self._schemas[schema.name, image]
            )
        return self._channels[key, image]

    def finish(self) -> None:
        self._writer.finish()
