"""The images in round caches (storage/round_cache.py) and in `harvestnet-tap record` files
(bus/records.py) are Foxglove's well-known image schemas as the foxglove-sdk package ships them.

The SDK ships each schema as its message class's `get_schema()`: a protobuf FileDescriptorSet
(no JSON schema). We write Foxglove's JSON encoding of the same messages: a field for each of the
descriptor's, a time as {sec, nsec} (the SDK's Timestamp), bytes as base64. Both kinds of file are
written here, and every image channel's JSON schema and every image message are checked against
the descriptor, and given back to the SDK's class to encode.
"""

import base64
import json
import time

import numpy as np
import pytest
from foxglove.messages import CompressedImage, RawImage, Timestamp
from mcap.reader import make_reader

from harvestnet.bus import records, schemas
from harvestnet.images import encode_image
from harvestnet.storage.round_cache import CachedItem, RoundCacheWriter

SDK_IMAGES = {"foxglove.CompressedImage": CompressedImage, "foxglove.RawImage": RawImage}
TIMESTAMP = ".google.protobuf.Timestamp"
# protobuf's scalar type numbers (descriptor.proto FieldDescriptorProto.Type) the image schemas use
PROTO_TYPES = {9: "string", 12: "bytes", 7: "fixed32", 13: "uint32", 3: "int64", 5: "int32"}
# Foxglove's JSON encoding of each
JSON_OF = {
    "string": {"type": "string"},
    "bytes": {"type": "string", "contentEncoding": "base64"},
    "fixed32": {"type": "integer", "minimum": 0},
    "uint32": {"type": "integer", "minimum": 0},
}

RGB = np.random.default_rng(0).integers(0, 256, (16, 24, 3), dtype=np.uint8)  # not square
T_NS = 1_797_000_000_123_456_789


# ---- reading a protobuf descriptor: just enough of the wire format -------------------------------


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[i]
        value |= (byte & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if byte < 0x80:
            return value, i


def proto_fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """(field number, value) of a protobuf message: varints as ints, the rest as bytes."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = buf[i : i + n], i + n
        else:
            raise ValueError(f"wire type {wire}")
        out.append((number, value))
    return out


def _one(fields, number):
    return next((v for n, v in fields if n == number), None)


def descriptor(cls) -> list[tuple[str, int, int | str]]:
    """The message's fields as the SDK ships them: (name, number, protobuf type: a scalar's
    number, a message's full name)."""
    schema = cls.get_schema()
    assert (schema.name, schema.encoding) == (f"foxglove.{cls.__name__}", "protobuf")
    for _, file in proto_fields(schema.data):  # FileDescriptorSet.file
        file = proto_fields(file)
        if _one(file, 2) != b"foxglove":  # FileDescriptorProto.package
            continue
        for message in (proto_fields(v) for n, v in file if n == 4):  # .message_type
            if _one(message, 1) == cls.__name__.encode():
                fields = [proto_fields(v) for n, v in message if n == 2]  # DescriptorProto.field
                return [  # FieldDescriptorProto: name 1, number 3, type 5; 11 (a message): type_name 6
                    (
                        _one(f, 1).decode(),
                        _one(f, 3),
                        _one(f, 6).decode() if _one(f, 5) == 11 else _one(f, 5),
                    )
                    for f in fields
                ]
    raise AssertionError(f"{schema.name} is not in its own descriptor")


def sdk_schema(cls) -> dict[str, str]:
    """Field name -> protobuf type name ("string", ..., or a message's full name)."""
    return {name: PROTO_TYPES.get(kind, kind) for name, _, kind in descriptor(cls)}


def proto_values(data: bytes, cls) -> dict:
    """A message the SDK encoded, read back by field name (strings decoded, a Timestamp as
    (seconds, nanos)); proto3 leaves out fields at their default."""
    names = {number: (name, PROTO_TYPES.get(kind, kind)) for name, number, kind in descriptor(cls)}
    values = {}
    for number, value in proto_fields(data):
        name, kind = names[number]
        if kind == TIMESTAMP:
            stamp = dict(proto_fields(value))
            value = (stamp.get(1, 0), stamp.get(2, 0))
        elif kind == "string":
            value = value.decode()
        elif kind == "fixed32":
            value = int.from_bytes(value, "little")
        values[name] = value
    return values


def test_the_descriptor_reader_reads_the_sdks_own_encoding():
    """The reader above against the SDK: what the SDK encodes is read back field for field."""
    assert sdk_schema(CompressedImage) == {
        "timestamp": TIMESTAMP,
        "frame_id": "string",
        "data": "bytes",
        "format": "string",
    }
    image = RawImage(
        timestamp=Timestamp(5, 6), frame_id="f", width=3, height=2, encoding="rgb8", step=9
    )
    assert proto_values(image.encode(), RawImage) == {
        "timestamp": (5, 6),
        "frame_id": "f",
        "width": 3,
        "height": 2,
        "encoding": "rgb8",
        "step": 9,
    }  # proto3 leaves out empty fields: data is b""
    stamp = Timestamp(7, 8)
    assert (stamp.sec, stamp.nsec) == (7, 8)  # the SDK's names of a time's parts: {sec, nsec}


# ---- the files we write ----------------------------------------------------------------------


def round_cache(tmp_path):
    writer = RoundCacheWriter(tmp_path, robot="r", sampler="sampler", round_index=0)
    for i, (fmt, image) in enumerate(
        (
            ("png", encode_image(RGB, "png")),
            ("jpeg", encode_image(RGB, "jpeg")),
            ("raw", RGB.tobytes()),
        )
    ):
        writer.add(
            CachedItem(
                frame_id=f"r-r0-{i:06d}",
                seq=i,
                t_ns=T_NS + i,
                image=image,
                image_format=fmt,
                shape=RGB.shape if fmt == "raw" else None,
                truth=3,
                prediction={"label": 3, "confidences": [0.1, 0.9], "model_version": 0},
                decision={"score": 0.9, "threshold": 0.5, "params_version": 1, "policy": "t"},
            )
        )
    return writer.close()


def recording(tmp_path):
    path = tmp_path / "run.mcap"
    with open(path, "wb") as f:
        recorder = records.Recorder(f)
        for i, (fmt, image) in enumerate(
            (
                ("png", encode_image(RGB, "png")),
                ("jpeg", encode_image(RGB, "jpeg")),
                ("raw", RGB.tobytes()),
            )
        ):
            frame = {"schema": schemas.FRAME.name, "v": 1, "robot": "r", "round": 0, "seq": i}
            frame |= dict(frame_id=f"r-r0-{i:06d}", t_ns=T_NS + i, image=image, format=fmt)
            frame |= dict(shape=list(RGB.shape), truth=None)
            recorder.add(f"harvestnet/demo/r/source-{fmt}/frames", frame, time.time_ns(), T_NS + i)
        recorder.finish()
    return path


@pytest.mark.parametrize("write", [round_cache, recording], ids=["round cache", "record"])
def test_written_images_are_foxglove_image_schemas_as_the_sdk_ships_them(tmp_path, write):
    path = write(tmp_path)
    images = {}  # schema name -> the formats written as it
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name not in SDK_IMAGES:
                continue
            cls, body = SDK_IMAGES[schema.name], json.loads(message.data)
            sdk = sdk_schema(cls)
            assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
            properties = json.loads(schema.data)["properties"]
            for field, kind in sdk.items():
                if kind == TIMESTAMP:
                    assert properties[field]["type"] == "object"
                    assert properties[field]["properties"].keys() == {"sec", "nsec"}
                else:
                    assert properties[field] == JSON_OF[kind], (schema.name, field)
            # the message: each of the SDK's fields, and the SDK encodes exactly those values
            fields = {k: body[k] for k in sdk}
            fields["data"] = base64.b64decode(fields["data"], validate=True)
            stamp = fields["timestamp"]
            fields["timestamp"] = Timestamp(stamp["sec"], stamp["nsec"])
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.publish_time
            decoded = proto_values(cls(**fields).encode(), cls)
            assert decoded == {
                **{k: v for k, v in fields.items() if v not in ("", 0, b"")},
                "timestamp": (stamp["sec"], stamp["nsec"]),
            }
            if cls is RawImage:
                assert (fields["width"], fields["height"], fields["encoding"]) == (24, 16, "rgb8")
                assert fields["step"] * fields["height"] == len(fields["data"]) == RGB.size
                images.setdefault(schema.name, set()).add("raw")
            else:
                images.setdefault(schema.name, set()).add(fields["format"])
    # png and jpeg pass through as CompressedImage; raw pixels (no CompressedImage format) as RawImage
    assert images == {"foxglove.CompressedImage": {"png", "jpeg"}, "foxglove.RawImage": {"raw"}}


def test_a_recorded_raw_frame_reads_back_as_it_was():
    frame = {"schema": schemas.FRAME.name, "v": 1, "robot": "r", "round": 0, "seq": 1}
    frame |= dict(frame_id="r-r0-000001", t_ns=T_NS, image=RGB.tobytes(), format="raw")
    frame |= dict(shape=list(RGB.shape), truth=2, track="clip@0s")
    body = json.loads(json.dumps(records.to_record(frame)))
    assert records.from_record(body) == frame
    with pytest.raises(ValueError, match="no RGB image of shape"):
        records.to_record(frame | {"image": RGB.tobytes()[:-1]})
