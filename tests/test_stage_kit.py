"""The stage test kit (harvestnet.stages.testing) on the runtime paths it drives: a stage built from
a topology without a bus, its per-robot output keys, its batches, its heartbeat."""

import pytest
from conftest import ROOT

from harvestnet.bus import schemas
from harvestnet.bus.codec import decode, encode
from harvestnet.stages.testing import StageKit, image, make
from harvestnet.storage.dataset import content_hash

DEFAULT = (ROOT / "topology.yaml").read_text()


def items_of(robot: str, n: int, first_seed: int) -> list[dict]:
    pngs = [image(first_seed + i) for i in range(n)]
    return [make.item(robot=robot, item_id=content_hash(png), image=png) for png in pngs]


def test_a_batch_of_two_robots_items_is_acknowledged_on_each_robots_own_key_in_order(tmp_path):
    kit = StageKit(DEFAULT, "annotator", tmp_path)
    kit.start()
    mine, theirs = items_of("local", 3, 0), items_of("robot-2", 2, 100)
    # one batch, interleaved, before the manifests (whose completion publishes `labelled`)
    kit.feed("items", mine[0], theirs[0], mine[1], theirs[1], mine[2])
    for robot, items in (("local", mine), ("robot-2", theirs)):
        kit.feed("manifests", make.manifest(robot=robot, item_ids=[i["item_id"] for i in items]))

    acks_key = kit.spec.outputs["acks"]
    stored = [
        (put.key, [a["item_id"] for a in put.messages])
        for put in kit.sent
        if put.port == "acks" and put.messages[0]["status"] == "stored"
    ]
    # one payload per robot, its own robot's key, its items in the order they came
    assert stored == [
        (f"{acks_key}/local", [i["item_id"] for i in mine]),
        (f"{acks_key}/robot-2", [i["item_id"] for i in theirs]),
    ]
    beat = kit.beat()
    assert (beat["stage"], beat["kind"], beat["state"]) == ("annotator", "annotator", "running")
    assert beat["counters"]["in.items"] == 5 and beat["counters"]["out.acks"] >= 5
    kit.stop()
    assert kit.published("heartbeat")[-1]["state"] == "stopping"


def test_every_factory_makes_a_message_its_schema_accepts():
    factories = [
        (schemas.FRAME, make.frame),
        (schemas.ROUND, make.marker),
        (schemas.PREDICTION, make.prediction),
        (schemas.DECISION, make.decision),
        (schemas.CACHE_CLOSED, make.cache_closed),
        (schemas.MANIFEST, make.manifest),
        (schemas.ITEM, make.item),
        (schemas.ACK, make.ack),
        (schemas.LABELLED, make.labelled),
        (schemas.MODEL, make.model),
        (schemas.METRICS, make.metrics),
        (schemas.PARAMS, make.params),
        (schemas.READY, make.ready),
        (schemas.HEARTBEAT, make.heartbeat),
    ]
    # a new schema needs its factory (in harvestnet.stages.testing) and its line here
    assert sorted(s.name for s, _ in factories) == sorted(schemas.ALL)
    for schema, factory in factories:
        assert decode(encode(schema, **factory()), schema)


def test_a_publisher_on_a_key_that_is_not_an_output_is_refused(tmp_path):
    kit = StageKit(DEFAULT, "sampler", tmp_path)
    kit.start()
    with pytest.raises(AssertionError, match="not one of its outputs"):
        kit.stage.open_publisher("somewhere/else", "stream")


def test_images_published_inside_a_batch_go_out_one_per_put_and_the_rest_batched(tmp_path):
    kit = StageKit(DEFAULT, "uploader", tmp_path)
    stage = kit.start()
    items = items_of("local", 3, 0)
    with stage.batched():
        for item in items:
            stage.publish("items", **item)
        stage.publish("manifests", **make.manifest(item_ids=["a"]))
        stage.publish("manifests", **make.manifest(item_ids=["b"]))
    # an image is a put's payload by itself (bus/codec.py); other stream messages share one put
    assert [[m["item_id"] for m in put] for put in kit.payloads("items")] == [
        [i["item_id"]] for i in items
    ]
    assert [[m["item_ids"] for m in put] for put in kit.payloads("manifests")] == [[["a"], ["b"]]]
    kit.stop()
