"""Bad input on every input of every stage kind, as real stage processes on a real router: random
bytes, another schema, another version, a missing or mistyped field, a payload over the schema's
size limit, an attachment the wire form has no place for, a robot name that is no plain name, a
round the run does not have, and a flood. Each is counted as
malformed.<port>.<kind>, dropped, logged once per kind, and the stage goes on handling good
messages."""

import os
import signal
import time

import msgpack
import pytest
from conftest import ROOT, Bus, start_stage, wait_for

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import Wire, decode_all, encode
from harvestnet.stages import registry
from harvestnet.stages.testing import make

# Cheap cloud stages: the trainer pre-trains f^0 before it reads its inbox.
CHEAP = [
    "stages.trainer.params.epochs_bootstrap=1",
    "stages.trainer.params.bootstrap_per_class=10",
    "stages.trainer.params.test_per_class=5",
]

# A valid message of each schema an input takes: what a stage must still handle after the bad ones.
# Nothing in it may change a run: the cloud's messages name another sampler, a decision caches
# nothing, a model is no model, and every feedback is of before round 0.
GOOD = {
    schemas.FRAME.name: make.frame(side=32, truth=1),
    schemas.ROUND.name: make.marker(event="start"),
    schemas.PREDICTION.name: make.prediction(truth=None),
    schemas.DECISION.name: make.decision(cached=False, score=0.1, policy="threshold", label=0),
    schemas.CACHE_CLOSED.name: make.cache_closed(path="/nowhere", targets=None),
    schemas.MANIFEST.name: make.manifest(sampler="elsewhere"),
    schemas.ITEM.name: make.item(sampler="elsewhere", item_id="x", side=32),
    schemas.ACK.name: make.ack(item_id="x"),
    schemas.LABELLED.name: make.labelled(sampler="elsewhere", dataset_version=0),
    # a payload no architecture loads: the handler rejects it on its own terms (counted as such)
    schemas.MODEL.name: make.model(version=0, payload=b"not a model", dataset_version=0),
    schemas.PARAMS.name: make.params(through_round=-1, method="logistic"),
    schemas.READY.name: make.ready(stage="nobody", through_round=-1, version=0),
}


def packed(schema, **changes) -> bytes:
    body = {"schema": schema.name, "v": schema.version, **GOOD[schema.name], **changes}
    return msgpack.packb({k: v for k, v in body.items() if v is not ...}, use_bin_type=True)


def bad_payloads(schema) -> dict[str, bytes | Wire]:
    """One payload per kind of malformed message, keyed by the kind the stage counts it as."""
    first_field = next(iter(schema.fields))
    other = schemas.READY if schema is not schemas.READY else schemas.ACK
    return (
        {
            "not-msgpack": os.urandom(200)
            + b"\xc1",  # 0xc1 is never valid msgpack: random bytes that stay bad
            "not-a-map": msgpack.packb([1, 2, 3]),
            "wrong-schema": encode(other, **GOOD[other.name]),
            "wrong-version": packed(schema, v=schema.version + 1),
            "missing-field": packed(schema, **{first_field: ...}),
            "wrong-type": packed(schema, **{first_field: 1.5}),
            "oversized": b"\x00" * (schema.max_bytes + 1),
            # a header as the attachment that holds every field: only an image may ride apart, and
            # then not also in the header (bus/codec.py)
            "wrong-form": Wire(b"x", packed(schema)),
        }
        | (  # well-formed, but a name that leads out of a folder, a round of no run
            {"bad_name": packed(schema, robot="../../x")} if "robot" in schema.fields else {}
        )
        | ({"bad_round": packed(schema, round=10**6)} if "round" in schema.fields else {})
    )


def wire(port) -> schemas.Schema:
    """What the port's messages are on the bus: its schema, or the first of those a view reads."""
    return schemas.ALL[port.schema.accepted[0]]


class StageUnderTest:
    """One stage process of the default topology on the test's bus, its heartbeats watched. Each
    runs in a pipeline of its own (`pipeline`), so stages sharing a router never hear each other."""

    def __init__(self, storage, bus, name, pipeline="demo"):
        self.overrides = [f"storage.root={storage}", f"pipeline={pipeline}", *bus.overrides, *CHEAP]
        self.topo = topology.load(ROOT / "topology.yaml", self.overrides)
        self.spec = self.topo.stages[name]
        self.bus = bus
        self.beats = bus.listen(
            keys.heartbeat_key(self.topo.pipeline, "local", name), schemas.HEARTBEAT, "state"
        )
        self.proc = start_stage(name, self.overrides)
        self.publishers = {}

    def counters(self) -> dict:
        return self.beats[-1]["counters"] if self.beats else {}

    def put(self, port: str, payload: bytes) -> None:
        key = self.spec.inputs[port][0]
        # reliable and blocking: nothing we send may be lost on the way
        if key not in self.publishers:
            self.publishers[key] = self.bus.publisher(key, "stream")
        self.publishers[key].put(payload)

    def close(self) -> int:
        return self.proc.stop(timeout=self.spec.config.stop_timeout_s + 5, sig=signal.SIGTERM)

    @property
    def out(self) -> str:
        return self.proc.out

    @property
    def lines(self) -> list[str]:
        return self.out.splitlines()


STAGE_OF_KIND = {st.kind: name for name, st in topology.load(ROOT / "topology.yaml").stages.items()}
FLOODED = (
    "flooded"  # the flood test's sampler, a second one: its counters must hold the flood alone
)


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    """A stage of every kind and the flood's sampler, all started at once on one router (a process
    each takes seconds to start: together, the file waits for that once), each fresh and in a
    pipeline of its own; a test stops the one it used. Up before any test runs, so none is measured
    while the others start."""
    bus = Bus()
    under_test = {}
    try:
        for kind in [*registry.KINDS, FLOODED]:
            name = STAGE_OF_KIND.get(kind, "sampler")
            storage = tmp_path_factory.mktemp(kind)
            under_test[kind] = StageUnderTest(storage, bus, name, pipeline=kind)
        for stage in under_test.values():
            assert wait_for(
                lambda: stage.counters() and any(b["state"] != "starting" for b in stage.beats),
                timeout=120,
            ), stage.out
        yield under_test
    finally:
        for stage in under_test.values():
            stage.proc.kill()  # those a failed test left running
        bus.close()


@pytest.mark.parametrize("kind", list(registry.KINDS))
def test_every_input_counts_drops_and_logs_bad_messages_once_per_kind_and_goes_on(stages, kind):
    stage = stages[kind]
    ports = registry.kind(kind).INPUTS
    try:
        for port, spec in ports.items():
            if port not in stage.spec.inputs:
                continue
            for _ in range(2):  # twice: counted twice, logged once
                for payload in bad_payloads(wire(spec)).values():
                    stage.put(port, payload)
            stage.put(port, encode(wire(spec), **GOOD[wire(spec).name]))
        wired = [p for p in ports if p in stage.spec.inputs]
        assert wired == list(ports), (
            f"the default topology leaves {set(ports) - set(wired)} of {kind} unwired"
        )
        assert wait_for(
            lambda: all(stage.counters().get(f"in.{p}") == 1 for p in ports), timeout=120
        ), (stage.counters(), stage.out[-3000:])
        counters = stage.counters()
        for port, spec in ports.items():
            for bad_kind in bad_payloads(wire(spec)):
                assert counters.get(f"malformed.{port}.{bad_kind}") == 2, (port, bad_kind, counters)
            assert not counters.get(f"handler_failed.{port}"), stage.out[-3000:]
        assert stage.proc.proc.poll() is None, "the stage died"
    finally:
        code = stage.close()
    assert code == 0, stage.out[-3000:]
    for port, spec in ports.items():
        logged = [
            line for line in stage.lines if f"dropped a malformed message on {port} (" in line
        ]
        assert len(logged) == len(bad_payloads(wire(spec))), (
            logged
        )  # once per kind, not per message
    assert "Traceback" not in stage.out


FLOOD, GOOD_EVERY = (
    20_000,
    100,
)  # garbage messages; a good prediction after every GOOD_EVERY of them


def test_a_flood_of_garbage_is_counted_and_the_stage_keeps_deciding(stages):
    stage = stages[FLOODED]
    decisions, times = [], []
    stage.bus.on(
        stage.spec.outputs["decisions"],
        lambda k, p: (
            decisions.extend(decode_all(p, schemas.DECISION)[0]),
            times.append(time.monotonic()),
        ),
    )
    garbage = [p for kind, p in bad_payloads(schemas.PREDICTION).items() if kind != "oversized"]
    try:
        assert wait_for(lambda: any(b["state"] == "running" for b in stage.beats), timeout=120), (
            stage.out
        )
        # the same good predictions alone first: the pace to keep
        started = time.monotonic()
        for i in range(FLOOD // GOOD_EVERY):
            stage.put(
                "predictions",
                encode(
                    schemas.PREDICTION,
                    **{**GOOD[schemas.PREDICTION.name], "seq": i, "frame_id": f"alone-{i}"},
                ),
            )
        assert wait_for(lambda: len(decisions) == FLOOD // GOOD_EVERY, timeout=60)
        alone_s = times[-1] - started
        started = time.monotonic()
        for i in range(FLOOD):
            stage.put("predictions", garbage[i % len(garbage)])
            if i % GOOD_EVERY == GOOD_EVERY - 1:
                seq = FLOOD // GOOD_EVERY + i // GOOD_EVERY
                stage.put(
                    "predictions",
                    encode(
                        schemas.PREDICTION,
                        **{**GOOD[schemas.PREDICTION.name], "seq": seq, "frame_id": f"flood-{seq}"},
                    ),
                )
        sent_s = time.monotonic() - started
        assert wait_for(lambda: len(decisions) == 2 * FLOOD // GOOD_EVERY, timeout=120), len(
            decisions
        )
        flood_s = times[-1] - started
        assert [d["seq"] for d in decisions] == list(
            range(2 * FLOOD // GOOD_EVERY)
        )  # all, in order
        assert wait_for(
            lambda: (
                sum(
                    n for k, n in stage.counters().items() if k.startswith("malformed.predictions.")
                )
                == FLOOD
            ),
            timeout=30,
        ), stage.counters()
        lag_ms = max(b["counters"].get("loop_lag_ms", 0) for b in stage.beats)
    finally:
        stage.close()
    assert sum("dropped a malformed message on predictions" in line for line in stage.lines) == len(
        garbage
    )
    rate = (FLOOD + FLOOD // GOOD_EVERY) / flood_s
    print(
        f"\n[flood] {FLOOD} garbage + {FLOOD // GOOD_EVERY} good predictions: published in {sent_s:.2f} s, all "
        f"handled in {flood_s:.2f} s ({rate:,.0f} messages/s); the good ones alone: {alone_s:.2f} s; "
        f"max loop lag {lag_ms} ms"
    )
    # docs/design.md, Faults, bad input: "59,600–87,500 messages/s through the sampler ..., loop lag
    # 0 ms". Bounds with room for a loaded 2-core machine: a sixth of the rate, a lag under 0.5 s.
    assert rate > 10_000, f"the stage could not keep up with the flood: {rate:,.0f} messages/s"
    assert lag_ms < 500, f"a heartbeat saw the loop {lag_ms} ms into one message"
