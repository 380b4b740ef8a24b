"""The QoS table (bus/qos.py): every schema has its row, and harvestnet-replay takes its from it."""

from harvestnet.bus import qos, schemas
from harvestnet.tools import replay


def test_every_schema_has_a_delivery_and_a_view_travels_as_what_it_reads():
    assert qos.BY_SCHEMA.keys() == schemas.ALL.keys()
    assert all(
        d.qos in ("frames", "stream", "state") and d.history >= 1 for d in qos.BY_SCHEMA.values()
    )
    assert all(d.history == 1 for d in qos.BY_SCHEMA.values() if d.qos != "state")
    # Progress reads predictions and decisions, which must travel alike for one port to take both
    assert {qos.BY_SCHEMA[name] for name in schemas.PROGRESS.reads} == {
        qos.delivery_of(schemas.PROGRESS)
    }


def test_the_state_that_late_joiners_need_is_state():
    assert qos.delivery_of(schemas.ROUND) == qos.Delivery("state", qos.MARKER_HISTORY)
    assert qos.delivery_of(schemas.LABELLED) == qos.Delivery("state", qos.ROUNDS_HISTORY)
    assert qos.delivery_of(schemas.METRICS) == qos.Delivery("state", qos.ROUNDS_HISTORY)
    for schema in (schemas.MODEL, schemas.PARAMS, schemas.READY, schemas.HEARTBEAT):
        assert qos.delivery_of(schema) == qos.Delivery("state")
    assert qos.delivery_of(schemas.FRAME).qos == "frames"
    assert qos.DEEPEST_HISTORY == qos.ROUNDS_HISTORY


def test_replay_publishes_as_the_stages_do():
    for name, delivery in qos.BY_SCHEMA.items():
        assert replay.delivery_of(name, rate=1.0) == delivery
        if name != schemas.FRAME.name:
            assert replay.delivery_of(name, rate=0) == delivery
    # as fast as possible: frames reliable, like a paced frame source
    assert replay.delivery_of(schemas.FRAME.name, rate=0) == qos.Delivery("stream")
