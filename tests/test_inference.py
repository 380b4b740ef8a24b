"""The inference stage with a model from a local file (TorchScript), run by the stage test kit."""

import cv2
import numpy as np
import pytest
import torch
from conftest import ROOT, wait_for

from harvestnet import perception, scenario
from harvestnet.images import decode_image, encode_image
from harvestnet.stages.base import CannotStart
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


def test_a_720p_jpeg_frame_is_decoded_to_the_model_s_input_and_predicted_as_at_that_size(tmp_path):
    torch.manual_seed(0)
    model = perception.build("small_cnn", 4).eval()
    torch.save(model.state_dict(), tmp_path / "model.th")
    rng = np.random.default_rng(0)
    big = cv2.resize(rng.integers(0, 256, (9, 16, 3), dtype=np.uint8), (1280, 720))
    jpeg = encode_image(big, "jpeg")
    overrides = [
        "stages.inference.inputs={frames: source.frames, rounds: source.rounds}",
        f"stages.inference.params.model={{weights: {tmp_path / 'model.th'}, num_classes: 4}}",
        "stages.inference.params.device=cpu",
    ]
    kit = StageKit((ROOT / "topology.yaml").read_text(), "inference", tmp_path, overrides=overrides)
    threads = torch.get_num_threads()
    try:
        kit.start()
        frame = make.frame(seq=0, frame_id="f0", image=jpeg)
        kit.feed("frames", {**frame, "format": "jpeg", "shape": [720, 1280, 3]})
        assert wait_for(lambda: kit.tick() or kit.published("predictions"), timeout=10)
        [prediction] = kit.published("predictions")
        kit.stop()
    finally:
        kit.close()
        torch.set_num_threads(threads)
    # what the model gives for the frame shrunk to its 32x32 (the reduced JPEG decode is close to
    # a full decode shrunk by area)
    small = cv2.resize(decode_image(jpeg, "jpeg"), (32, 32), interpolation=cv2.INTER_AREA)
    _, expected, _ = perception.predict(model, small[np.newaxis])
    assert np.allclose(np.frombuffer(prediction["conf"], np.float32), expected[0], atol=0.02)


def test_a_device_that_is_not_there_stops_the_start_with_one_line(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this host has a CUDA GPU")
    kit = StageKit(
        (ROOT / "topology.yaml").read_text(),
        "inference",
        tmp_path,
        overrides=["stages.inference.params.device=cuda:1"],
    )
    # CannotStart: the launcher does not restart it
    with pytest.raises(CannotStart, match=r"device cuda:1: not on this host \(torch .* sees cpu"):
        kit.start()
    kit.close()
    assert perception.pick_device("auto").type == "cpu"


@pytest.mark.filterwarnings("ignore:`torch.jit.trace:DeprecationWarning")
@pytest.mark.filterwarnings("ignore:`torch.jit.load:DeprecationWarning")
def test_a_frame_whose_image_does_not_decode_is_dropped_and_its_batch_goes_on(tmp_path):
    """Issue 24: a schema-valid frame with a bad image crashed inference and lost its batch."""
    model = perception.build("small_cnn", 4).eval()
    traced = torch.jit.trace(model, torch.zeros(1, 3, 32, 32))
    traced.save(str(tmp_path / "detector.pt"))
    overrides = [
        "stages.inference.inputs={frames: source.frames, rounds: source.rounds}",
        f"stages.inference.params.model={{format: torchscript, weights: {tmp_path / 'detector.pt'}, "
        "num_classes: 4}",
        "stages.inference.params.batch_wait_ms=50",  # the six frames go as one batch
    ]
    kit = StageKit((ROOT / "topology.yaml").read_text(), "inference", tmp_path, overrides=overrides)
    threads = torch.get_num_threads()
    try:
        kit.start()
        for seq in range(6):
            frame = make.frame(seq=seq, frame_id=f"f{seq}")
            if seq in (2, 4):  # a PNG that is not, and raw bytes short of their shape
                frame |= {"image": b"\x89PNG garbage"} if seq == 2 else {"format": "raw"}
            kit.feed("frames", frame)
        kit.feed("rounds", make.marker(frames=6))
        assert wait_for(lambda: kit.tick() or kit.published("rounds"), timeout=10), kit.logs()
        predicted = sorted(p["seq"] for p in kit.published("predictions"))
        [marker] = kit.published("rounds")
        counters, logs = kit.counters(), kit.logs()
        assert kit.stage.state != "failed"
        kit.stop()
    finally:
        kit.close()
        torch.set_num_threads(threads)
    assert predicted == [0, 1, 3, 5], "the good frames of the batch"
    assert (marker["frames"], marker["lost"]) == (4, 2), "the sampler waits for 4 predictions"
    assert counters["undecodable"] == 2 and counters.get("batches") == 1, counters
    assert len([m for m in logs if "does not decode" in m]) == 1, "logged once"
    assert not [m for m in logs if "never arrived" in m], "not blamed on the link"


def test_a_model_version_no_trainer_of_this_run_makes_is_refused(tmp_path):
    """Issue 24, item 5: a forged v901 locked inference out of every real model."""
    model = perception.build("small_cnn", 4)
    payload = perception.model_to_bytes(model, "small_cnn", {"num_classes": 4}, {})
    kit = StageKit((ROOT / "topology.yaml").read_text(), "inference", tmp_path)
    threads = torch.get_num_threads()
    try:
        kit.start()
        kit.feed("model", make.model(version=901, payload=payload))  # through round 900 of 6
        kit.feed("model", make.model(version=5, through_round=1, payload=payload))
        kit.feed("model", make.model(version=1, payload=payload))  # the trainer's, after round 0
        kit.drain()
        assert [r["version"] for r in kit.published("ready")] == [1]
        assert kit.stage.version == 1 and kit.counters()["model_out_of_run"] == 2
        [refused] = [m for m in kit.logs() if "refused" in m]
        assert "model v901 is fitted through round 900: the run has rounds 0-5" in refused
    finally:
        kit.close()
        torch.set_num_threads(threads)


def test_frames_that_come_before_any_model_are_counted_lost_not_blamed_on_the_link(tmp_path):
    """A source that went on at its deadline while f^0 still trained: inference has nothing to
    predict with. The round's marker says those frames are lost, so the sampler waits for none."""
    kit = StageKit((ROOT / "topology.yaml").read_text(), "inference", tmp_path)
    try:
        kit.start()
        kit.feed("frames", *(make.frame(seq=seq) for seq in range(3)))
        kit.feed("rounds", make.marker(frames=3))
        kit.stage.close_due()
        [marker] = kit.published("rounds")
        logs = kit.logs()
    finally:
        kit.close()
    assert (marker["frames"], marker["lost"]) == (0, 3)
    assert any("3 frames came before any model and were not predicted" in m for m in logs), logs
    assert not [m for m in logs if "never arrived" in m], "not blamed on the link"
