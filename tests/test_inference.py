"""The inference stage with a model from a local file (TorchScript), run by the stage test kit."""

import numpy as np
import pytest
import torch
from conftest import ROOT, wait_for

from harvestnet import perception, scenario
from harvestnet.images import encode_image
from harvestnet.stages.testing import StageKit, make


# TorchScript is what users have
@pytest.mark.filterwarnings("ignore:`torch.jit.trace:DeprecationWarning")
@pytest.mark.filterwarnings("ignore:`torch.jit.load:DeprecationWarning")
def test_a_local_torchscript_model_runs_without_the_cloud(tmp_path):
    torch.manual_seed(0)
    model = perception.build("small_cnn", 4).eval()
    images = np.stack(
        [img for img, _ in scenario.round_stream(scenario.ScenarioConfig(frames_per_round=5), 0)]
    )
    traced = torch.jit.trace(model, perception.to_tensor(images[:1]))
    traced.save(str(tmp_path / "detector.pt"))
    expected = torch.softmax(traced(perception.to_tensor(images)), 1).detach().numpy()

    overrides = [
        "stages.inference.inputs={frames: source.frames, rounds: source.rounds}",
        f"stages.inference.params.model={{format: torchscript, weights: {tmp_path / 'detector.pt'}, "
        "num_classes: 4}",
    ]
    kit = StageKit((ROOT / "topology.yaml").read_text(), "inference", tmp_path, overrides=overrides)
    threads = torch.get_num_threads()  # the stage sets its own: this process's is put back
    try:
        kit.start()
        for seq, img in enumerate(images):
            frame = make.frame(seq=seq, frame_id=f"f{seq}", image=encode_image(img, "png"))
            kit.feed("frames", {**frame, "shape": list(img.shape), "truth": None})
        # the batch runs when its wait is over
        assert wait_for(
            lambda: kit.tick() or len(kit.published("predictions")) == len(images), timeout=10
        )
        predictions = kit.published("predictions")
        counters = kit.counters()
        kit.stop()
    finally:
        kit.close()
        torch.set_num_threads(threads)
    predictions.sort(key=lambda p: p["seq"])
    # the local model, not one from the cloud
    assert all(p["model_version"] == -1 for p in predictions)
    got = np.stack([np.frombuffer(p["conf"], np.float32) for p in predictions])
    assert np.allclose(got, expected, atol=1e-5)
    # the model's and the decode's CPU apart from the stage's: what a benchmark tells the rest by
    assert counters["model_cpu_us"] > 0 and counters["decode_cpu_us"] > 0, counters
