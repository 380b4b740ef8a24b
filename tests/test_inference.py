"""The inference stage with a model from a local file (TorchScript), as a real process on a real router."""

import time

import numpy as np
import pytest
import torch
from test_runtime import ROOT, start_stage, wait_for

from harvestnet import perception, scenario, topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import decode_all, encode
from harvestnet.bus.session import open_router, open_session, subscribe
from harvestnet.images import encode_image


@pytest.mark.filterwarnings(
    "ignore:`torch.jit.trace:DeprecationWarning"
)  # TorchScript is what users have
def test_a_local_torchscript_model_runs_without_the_cloud(tmp_path, router_endpoint):
    torch.manual_seed(0)
    model = perception.build("small_cnn", 4).eval()
    images = np.stack(
        [img for img, _ in scenario.round_stream(scenario.ScenarioConfig(frames_per_round=5), 0)]
    )
    traced = torch.jit.trace(model, perception.to_tensor(images[:1]))
    traced.save(str(tmp_path / "detector.pt"))
    expected = torch.softmax(traced(perception.to_tensor(images)), 1).detach().numpy()

    overrides = [
        f"storage.root={tmp_path}",
        f"zenoh.router.listen=[{router_endpoint}]",
        "stages.inference.inputs={frames: source.frames, rounds: source.rounds}",
        f"stages.inference.params.model={{format: torchscript, weights: {tmp_path / 'detector.pt'}, "
        "num_classes: 4}",
    ]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    router = open_router(topo)
    session = open_session(topo, "local")
    proc = start_stage(overrides, "inference")
    try:
        inf = topo.stages["inference"]
        predictions = []
        sub = subscribe(
            session,
            inf.outputs["predictions"],
            "stream",
            lambda k, p: predictions.extend(decode_all(p, schemas.PREDICTION)[0]),
        )
        alive = []
        token = session.liveliness().declare_subscriber(
            f"harvestnet/{topo.pipeline}/local/inference/alive",
            lambda s: alive.append(s),
            history=True,
        )
        assert wait_for(lambda: alive), "the inference stage never came up"
        frames = session.declare_publisher(inf.inputs["frames"][0])
        for seq, img in enumerate(images):
            frames.put(
                encode(
                    schemas.FRAME,
                    robot="local",
                    round=0,
                    seq=seq,
                    frame_id=f"f{seq}",
                    t_ns=time.time_ns(),
                    image=encode_image(img, "png"),
                    format="png",
                    shape=list(img.shape),
                    truth=None,
                )
            )
        assert wait_for(lambda: len(predictions) == len(images)), predictions
        predictions.sort(key=lambda p: p["seq"])
        assert all(
            p["model_version"] == -1 for p in predictions
        )  # the local model, not one from the cloud
        got = np.stack([np.frombuffer(p["conf"], np.float32) for p in predictions])
        assert np.allclose(got, expected, atol=1e-5)
        token.undeclare()
        sub.undeclare()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        session.close()
        router.close()
