"""The wire format (bus/codec.py): round trips, the image as the Zenoh payload and the rest as its
attachment (also over a real Zenoh session), and malformed payloads rejected with a kind to count
them by."""

import os

import msgpack
import pytest
from conftest import ROOT, free_endpoint, wait_for

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import (
    BLOB,
    MAX_PAYLOAD,
    MalformedMessage,
    Wire,
    decode,
    decode_all,
    encode,
    encode_batch,
    schema_of,
)
from harvestnet.bus.session import Publisher, open_router, open_session, subscribe
from harvestnet.stages.testing import make

FIELDS = dict(
    robot="r",
    round=2,
    seq=5,
    frame_id="r-2-5",
    label=3,
    conf=b"\x00" * 16,
    embedding=b"\x01" * 8,
    model_version=4,
    truth=None,
)


def test_round_trip_keeps_every_field():
    msg = decode(encode(schemas.PREDICTION, **FIELDS), schemas.PREDICTION)
    assert {k: msg[k] for k in FIELDS} == FIELDS
    assert msg["schema"] == "harvestnet.Prediction" and msg["v"] == 1
    assert schema_of(encode(schemas.PREDICTION, **FIELDS)) == "harvestnet.Prediction"


def test_a_view_reads_each_schema_it_names_by_their_shared_fields_and_no_other():
    decision = dict(
        FIELDS,
        sampler="s",
        cached=True,
        score=0.9,
        threshold=0.5,
        params_version=1,
        policy="threshold",
        evicts=None,
    )
    for schema, fields in ((schemas.PREDICTION, FIELDS), (schemas.DECISION, decision)):
        msg = decode(encode(schema, **fields), schemas.PROGRESS)
        assert (msg["schema"], msg["round"], msg["seq"]) == (schema.name, 2, 5)
    with pytest.raises(
        MalformedMessage, match="expected harvestnet.Prediction or harvestnet.Decision"
    ):
        decode(encode(schemas.READY, stage="s", through_round=0, version=1), schemas.PROGRESS)
    without_seq = msgpack.packb(
        {
            "schema": schemas.DECISION.name,
            "v": 1,
            **{k: v for k, v in decision.items() if k != "seq"},
        }
    )
    with pytest.raises(MalformedMessage, match="missing-field: harvestnet.Progress.seq"):
        decode(without_seq, schemas.PROGRESS)


def test_encode_refuses_missing_fields():
    with pytest.raises(ValueError, match="needs label"):
        encode(schemas.PREDICTION, **{k: v for k, v in FIELDS.items() if k != "label"})


def raw(**overrides):
    body = {"schema": "harvestnet.Prediction", "v": 1, **FIELDS, **overrides}
    return msgpack.packb({k: v for k, v in body.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize(
    "payload,kind",
    [
        (os.urandom(64) + b"\xc1", "not-msgpack"),
        (b"", "not-msgpack"),
        (msgpack.packb([1, 2, 3]), "not-a-map"),
        (raw(schema="harvestnet.Frame"), "wrong-schema"),
        (raw(v=2), "wrong-version"),
        (raw(label=...), "missing-field"),
        (raw(label="three"), "wrong-type"),
        (raw(label=True), "wrong-type"),
        (raw(conf=[0.1, 0.9]), "wrong-type"),
    ],
)
def test_malformed_payloads_are_rejected_by_kind(payload, kind):
    with pytest.raises(MalformedMessage) as err:
        decode(payload, schemas.PREDICTION)
    assert err.value.kind == kind


def test_oversized_payload_is_rejected_before_parsing():
    with pytest.raises(MalformedMessage) as err:
        decode(b"\x00" * (MAX_PAYLOAD + 1), schemas.PREDICTION)
    assert err.value.kind == "oversized"


def test_extra_fields_from_a_newer_writer_are_ignored():
    assert decode(raw(extra_field=1), schemas.PREDICTION)["label"] == 3


FRAME_FIELDS = dict(
    robot="r",
    round=0,
    seq=0,
    frame_id="f",
    t_ns=0,
    image=b"\0" * 12,
    format="raw",
    shape=[2, 2, 3],
    truth=None,
)


def test_an_optional_field_may_be_absent_but_is_typed_when_present():
    assert "track" not in decode(
        encode(schemas.FRAME, **FRAME_FIELDS), schemas.FRAME
    )  # an older writer's frame
    assert (
        decode(encode(schemas.FRAME, **FRAME_FIELDS, track="00025/00012"), schemas.FRAME)["track"]
        == "00025/00012"
    )
    assert decode(encode(schemas.FRAME, **FRAME_FIELDS, track=None), schemas.FRAME)["track"] is None
    with pytest.raises(MalformedMessage) as err:
        decode(encode(schemas.FRAME, **FRAME_FIELDS, track=12), schemas.FRAME)
    assert (err.value.kind, str(err.value)) == (
        "wrong-type",
        "wrong-type: harvestnet.Frame.track is int",
    )


def test_each_schema_has_its_own_size_limit():
    frame = encode(
        schemas.FRAME,
        robot="r",
        round=0,
        seq=0,
        frame_id="f",
        t_ns=0,
        image=b"\0" * (2 << 20),
        format="raw",
        shape=[1024, 683, 3],
        truth=None,
    )
    assert decode(frame, schemas.FRAME)["seq"] == 0  # 2 MiB: a big image is a frame's business
    with pytest.raises(MalformedMessage) as err:
        decode(frame, schemas.PREDICTION)  # ... but no prediction is that big
    assert err.value.kind == "oversized" and "for harvestnet.Prediction" in str(err.value)
    assert (
        schemas.PREDICTION.max_bytes
        < schemas.FRAME.max_bytes
        <= schemas.MODEL.max_bytes
        == MAX_PAYLOAD
    )


def test_a_batch_round_trips_and_one_bad_message_costs_only_itself():
    second = {**FIELDS, "seq": 6}
    good, bad = decode_all(encode_batch(schemas.PREDICTION, [FIELDS, second]), schemas.PREDICTION)
    assert [m["seq"] for m in good] == [5, 6] and not bad
    assert all(m["schema"] == "harvestnet.Prediction" and m["v"] == 1 for m in good)
    assert {k: good[0][k] for k in FIELDS} == FIELDS
    assert schema_of(encode_batch(schemas.PREDICTION, [FIELDS])) == "harvestnet.Prediction"
    mixed = msgpack.packb(
        {
            "schema": "harvestnet.Prediction",
            "v": 1,
            "batch": [FIELDS, {**FIELDS, "label": "three"}, 7, second],
        },
        use_bin_type=True,
    )
    good, bad = decode_all(mixed, schemas.PREDICTION)
    assert [m["seq"] for m in good] == [5, 6] and [e.kind for e in bad] == [
        "wrong-type",
        "not-a-map",
    ]


def test_one_message_is_also_read_by_decode_all_and_a_batch_is_refused_by_decode():
    assert [
        m["seq"] for m in decode_all(encode(schemas.PREDICTION, **FIELDS), schemas.PREDICTION)[0]
    ] == [5]
    with pytest.raises(MalformedMessage) as err:
        decode(encode_batch(schemas.PREDICTION, [FIELDS, FIELDS]), schemas.PREDICTION)
    assert err.value.kind == "batch"
    with pytest.raises(MalformedMessage) as err:
        decode_all(
            msgpack.packb({"schema": "harvestnet.Prediction", "v": 1, "batch": 3}),
            schemas.PREDICTION,
        )
    assert err.value.kind == "wrong-type"
    with pytest.raises(ValueError, match="needs label"):
        encode_batch(schemas.PREDICTION, [{k: v for k, v in FIELDS.items() if k != "label"}])


def test_an_image_is_the_payload_itself_and_the_other_fields_the_attachment():
    image = os.urandom(3000)
    wire = encode(schemas.FRAME, **{**FRAME_FIELDS, "image": image})
    assert wire.payload is image  # not copied on the way out
    rest = {k: v for k, v in FRAME_FIELDS.items() if k != "image"}
    assert msgpack.unpackb(wire.attachment) == {"schema": "harvestnet.Frame", "v": 1, **rest}
    assert decode(wire, schemas.FRAME) == {
        "schema": "harvestnet.Frame",
        "v": 1,
        **rest,
        "image": image,
    }
    assert len(wire) == len(image) + len(wire.attachment) and schema_of(wire) == schemas.FRAME.name
    item = encode(schemas.ITEM, **make.item(image=image))
    assert item.payload is image and decode(item, schemas.ITEM)["image"] == image
    # every other schema is one msgpack payload without attachment; only images ride apart
    assert encode(schemas.PREDICTION, **FIELDS).attachment is None
    assert BLOB == {schemas.FRAME.name: "image", schemas.ITEM.name: "image"}
    with pytest.raises(ValueError, match="Frame.image is memoryview"):
        encode(schemas.FRAME, **{**FRAME_FIELDS, "image": memoryview(image)})


def test_an_older_writers_frame_with_its_image_inside_still_reads():
    packed = msgpack.packb({"schema": "harvestnet.Frame", "v": 1, **FRAME_FIELDS})
    assert decode(packed, schemas.FRAME)["image"] == FRAME_FIELDS["image"]
    batch = encode_batch(schemas.FRAME, [FRAME_FIELDS, {**FRAME_FIELDS, "seq": 1}])
    assert [m["seq"] for m in decode_all(batch, schemas.FRAME)[0]] == [0, 1]


def test_an_attachment_where_the_wire_form_has_none_is_malformed():
    header = msgpack.packb({"schema": "harvestnet.Frame", "v": 1, **FRAME_FIELDS})
    cases = {
        "a prediction with an attachment": (
            Wire(b"x", encode(schemas.PREDICTION, **FIELDS).payload),
            schemas.PREDICTION,
        ),
        "an image in the header too": (Wire(b"x", header), schemas.FRAME),
        "a batch in the header": (
            Wire(b"x", encode_batch(schemas.FRAME, [FRAME_FIELDS]).payload),
            schemas.FRAME,
        ),
    }
    for what, (wire, schema) in cases.items():
        with pytest.raises(MalformedMessage) as err:
            decode_all(wire, schema)
        assert err.value.kind == "wrong-form", what
    garbage = Wire(b"image", b"\xc1 not msgpack")
    with pytest.raises(MalformedMessage) as err:
        decode(garbage, schemas.FRAME)
    assert err.value.kind == "not-msgpack"


def test_the_size_limit_counts_the_attachment_and_is_checked_before_parsing():
    limit = schemas.PREDICTION.max_bytes
    # neither part alone is over the limit; unparsable, so only the size check can refuse it
    wire = Wire(b"\0" * (limit // 2 + 1), b"\xc1" * (limit // 2 + 1))
    with pytest.raises(MalformedMessage) as err:
        decode(wire, schemas.PREDICTION)
    assert err.value.kind == "oversized"


@pytest.mark.parametrize("qos", ["frames", "stream"])
def test_a_frame_crosses_a_real_zenoh_session_as_payload_and_attachment(tmp_path, qos):
    topo = topology.load(
        ROOT / "topology.yaml",
        [f"zenoh.router.listen=[{free_endpoint()}]", f"storage.root={tmp_path}"],
    )
    router = open_router(topo)
    sender, receiver = open_session(topo, "local"), open_session(topo, "local")
    got: list = []
    try:
        sub = subscribe(receiver, "test/frames", qos, lambda _k, wire: got.append(wire))
        state = subscribe(receiver, "test/beat", "state", lambda _k, wire: got.append(wire))
        pub, beat = Publisher(sender, "test/frames", qos), Publisher(sender, "test/beat", "state")
        image = os.urandom(200_000)  # over Zenoh's shared-memory threshold, where it is on
        frame = {**FRAME_FIELDS, "image": image}
        heartbeat = make.heartbeat()
        frames, beats = [], []

        def both_arrived() -> bool:
            pub.put(encode(schemas.FRAME, **frame))
            beat.put(encode(schemas.HEARTBEAT, **heartbeat))
            frames[:] = [w for w in got if w.attachment is not None]
            beats[:] = [w for w in got if w.attachment is None]  # state QoS adds none of its own
            return bool(frames and beats)

        assert wait_for(both_arrived, timeout=20)
        assert frames[0].payload == image
        assert decode(frames[0], schemas.FRAME) == decode(
            encode(schemas.FRAME, **frame), schemas.FRAME
        )
        assert decode(beats[0], schemas.HEARTBEAT)["stage"] == heartbeat["stage"]
        for declared in (sub, state, pub, beat):
            declared.undeclare()
    finally:
        sender.close()
        receiver.close()
        router.close()
