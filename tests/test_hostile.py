"""Well-formed but hostile messages against a real pipeline (issue 24): each case the issue found,
put on the keys of the stages that own them while the default topology runs. The run must end as an
undisturbed one does: exit 0, no stage failed or restarted, every frame decided once, each round on
the real model and θ, and the dataset equal to the caches; each hostile message counted and logged
once per kind by the stage it reached. Forged round markers, done markers and Labelled are not in
it: only the secure topology's access control (docs/examples/secure.yaml) keeps those off the bus,
as it keeps a robot from writing the cloud's keys."""

from collections import Counter, defaultdict

import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    Client,
    assert_every_round_in_a_dataset_equal_to_the_caches,
    logged,
    start_launcher,
    wait_for,
)

from harvestnet import perception, topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import encode
from harvestnet.images import encode_image
from harvestnet.stages.testing import make
from harvestnet.storage.dataset import content_hash

ROUNDS, FRAMES, N_CACHE = 3, 300, 20
SMALL = [
    f"rounds.count={ROUNDS}",
    f"rounds.frames_per_round={FRAMES}",
    f"stages.sampler.params.cache_size={N_CACHE}",
    "stages.trainer.params.epochs_bootstrap=3",
    "stages.trainer.params.epochs=2",
    "stages.trainer.params.bootstrap_per_class=40",
    "stages.trainer.params.test_per_class=20",
]


def model_payload(poison: bool = False) -> bytes:
    model = perception.build("small_cnn", 4)
    if poison:
        with torch.no_grad():
            next(model.parameters()).fill_(float("nan"))
    return perception.model_to_bytes(model, "small_cnn", {"num_classes": 4}, {})


def item(image: bytes, **fields) -> dict:
    return make.item(item_id=content_hash(image), image=image, **fields)


def catalogue(before_round_0: bool) -> list[tuple[str, str, dict]]:
    """(output port as stage.port, schema name, fields) of each hostile message. Before round 0 the
    feedback's next versions are v1 (model) and v2 (θ): the poisoned ones come before the real."""
    png = encode_image(np.zeros((64, 64, 3), np.uint8), "png")
    out = [
        ("trainer.model", "MODEL", make.model(version=901, payload=model_payload())),
        ("trainer.metrics", "METRICS", make.metrics(through_round=-1)),  # no scores
        ("trainer.metrics", "METRICS", make.metrics(through_round=999, model_version=1000)),
        ("tuner.params", "PARAMS", make.params(version=900, threshold=0.9)),
        # feedback "held" through a round of no run: every round would start without its own
        ("sampler.ready", "READY", make.ready(through_round=10**6, version=10**6)),
        ("sampler.decisions", "DECISION", make.decision(robot="../../../../x", round=1)),
        # a round of no run: it would have started a round of its own, budget and all
        ("inference.predictions", "PREDICTION", make.prediction(round=99, seq=0)),
        # progress far ahead: the source must not take it for frames taken
        ("sampler.decisions", "DECISION", make.decision(seq=2**62, cached=False)),
        ("uploader.items", "ITEM", item(png, shape=[32, 32, 3], truth=1)),  # not its shape
        ("uploader.items", "ITEM", item(b"\x89PNG not an image", truth=1)),
        ("uploader.items", "ITEM", item(png, shape=[64, 64, 3], truth=99)),  # no such class
        ("uploader.items", "ITEM", make.item(item_id="not-its-hash", side=32, truth=1)),
    ]
    if before_round_0:
        out += [
            ("trainer.model", "MODEL", make.model(version=1, payload=model_payload(poison=True))),
            *(
                ("tuner.params", "PARAMS", make.params(version=2, threshold=theta))
                for theta in (float("nan"), -5.0, 1e9)
            ),
        ]
    else:  # a frame of the round whose image does not decode
        frame = make.frame(round=1, seq=10**6, frame_id="forged", image=b"\x89PNG not an image")
        out.append(("source.frames", "FRAME", frame))
    return out


# What the stages count for the catalogue: every kind at least once.
COUNTED = {
    "inference": ["model_out_of_run", "rejected_models", "undecodable"],
    "tuner": ["model_out_of_run", "rejected_models"],
    "sampler": ["params_out_of_run", "threshold_out_of_range", "malformed.predictions.bad_round"],
    "cache": ["malformed.decisions.bad_name"],
    "source": ["progress_ahead", "ready_out_of_run"],
    "annotator": ["bad_image", "unknown_label", "hash_mismatch"],
}


@pytest.mark.integration
def test_a_run_under_hostile_messages_ends_as_an_undisturbed_one(tmp_path, router_endpoint):
    overrides = [f"storage.root={tmp_path}", f"zenoh.router.listen=[{router_endpoint}]", *SMALL]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    run = start_launcher("topology.yaml", overrides=overrides)
    bus = Client(router_endpoint)
    try:
        decisions = bus.listen(topo.stages["sampler"].outputs["decisions"], schemas.DECISION)
        beats = bus.listen(
            keys.pipeline_wildcard(topo.pipeline, keys.HEARTBEAT), schemas.HEARTBEAT, "state"
        )
        publishers = {}

        def send(before_round_0: bool) -> None:
            for output, schema, fields in catalogue(before_round_0):
                stage, port = output.split(".")
                key = topo.stages[stage].outputs[port]
                if key not in publishers:
                    publishers[key] = bus.publisher(key)
                publishers[key].put(encode(getattr(schemas, schema), **fields))

        assert wait_for(lambda: "[launch] all 8 stages up" in run.out, 180), run.out[-3000:]
        send(before_round_0=True)
        assert wait_for(lambda: logged(run.out, "source", "INFO", "round 1: start"), 300), run.out[
            -3000:
        ]
        send(before_round_0=False)
        code = run.wait(timeout=600)
    finally:
        bus.close()
        run.kill()
    out = run.out
    assert code == 0, out[-4000:]
    assert "restart 1/" not in out and "failed for good" not in out, out[-4000:]

    last = {b["stage"]: b["counters"] for b in beats}
    for stage, kinds in COUNTED.items():
        missing = [k for k in kinds if not last[stage].get(k)]
        assert not missing, (stage, missing, last[stage])
    assert not [(s, k) for s, c in last.items() for k in c if k.startswith("handler_failed")]
    assert logged(out, "inference", "WARNING", "refused: model v901 is fitted through round 900")
    outside = (tmp_path / "robots" / "../../../../x").resolve()  # where its caches once went
    assert not outside.exists(), "a forged robot name made a folder outside the storage root"

    # as undisturbed: every frame decided once, each round on the real model and θ
    real = [d for d in decisions if d["robot"] == "local" and d["seq"] < FRAMES]
    per_round = Counter(d["round"] for d in real)
    assert [per_round[r] for r in range(ROUNDS)] == [FRAMES] * ROUNDS, per_round
    assert len({(d["round"], d["seq"]) for d in real}) == len(real), "a frame decided twice"
    versions = defaultdict(set)
    for d in real:
        versions[d["round"]].add((d["model_version"], d["params_version"]))
    assert dict(versions) == {r: {(r, r + 1)} for r in range(ROUNDS)}

    assert_every_round_in_a_dataset_equal_to_the_caches(tmp_path, ROUNDS)
