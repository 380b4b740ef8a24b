import io
import os
import pickle
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import torch

from harvestnet import model_spec
from harvestnet.perception import (
    ARCHITECTURES,
    PerceptionModel,
    ResNet20,
    SmallCNN,
    TorchScriptModel,
    balanced_weights,
    build,
    evaluate,
    load_model,
    model_from_bytes,
    model_to_bytes,
    predict,
    to_tensor,
    train,
)
from harvestnet.scenario import CLASSES, TARGET_CLASS, ScenarioConfig, bootstrap_set, test_set

CONFIG = {"num_classes": len(CLASSES), "embedding_dim": 32, "width": 8}
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RESNET20_CIFAR10 = DATA / "weights" / "resnet20_cifar10.th"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not at {DATA}")


def _model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build("small_cnn", **CONFIG)


@pytest.fixture(scope="module")
def d0() -> tuple[np.ndarray, np.ndarray]:
    return bootstrap_set(ScenarioConfig(seed=3), per_class=40, target_count=12)


@pytest.fixture(scope="module")
def trained(d0) -> torch.nn.Module:
    model = _model()
    train(model, *d0, epochs=1)  # BatchNorm running stats now differ from their defaults
    return model


def _payload(model: torch.nn.Module) -> dict:
    return msgpack.unpackb(model_to_bytes(model, "small_cnn", CONFIG, {"version": 3}), raw=False)


def test_build_and_architecture_parts():
    model = _model()
    assert isinstance(model, SmallCNN) and isinstance(model, PerceptionModel)
    # every name the topology accepts builds, and every architecture built here is accepted
    assert tuple(ARCHITECTURES) == model_spec.ARCHITECTURES == ("small_cnn", "resnet20")
    assert model.head.in_features == 32 and model.head.out_features == 4
    assert model.embed(torch.zeros(2, 3, 32, 32)).shape == (2, 32)
    with pytest.raises(ValueError, match="small_cnn"):
        build("resnet1000", num_classes=4)


def test_to_tensor_layout_and_checks():
    images = np.zeros((2, 32, 32, 3), dtype=np.uint8)
    images[0, :, :, 0] = 255
    x = to_tensor(images)
    assert x.shape == (2, 3, 32, 32) and x.dtype == torch.float32
    assert x[0, 0].min() > x[0, 1].max()  # the red plane went to channel 0
    assert x.min() == 0 and x.max() == 1  # [0, 1]: normalising is each model's business
    assert to_tensor(np.zeros((1, 24, 40, 3), dtype=np.uint8)).shape == (1, 3, 24, 40)
    with pytest.raises(ValueError):
        to_tensor(images.astype(np.float32))
    with pytest.raises(ValueError):
        to_tensor(images[0])


def test_predict_shapes_and_softmax(d0):
    labels, conf, emb = predict(_model(), d0[0][:37], batch_size=16)
    assert labels.shape == (37,) and labels.dtype == np.int64
    assert conf.shape == (37, 4) and conf.dtype == np.float32
    assert emb.shape == (37, 32) and emb.dtype == np.float32
    np.testing.assert_allclose(conf.sum(axis=1), 1.0, atol=1e-5)
    assert np.array_equal(labels, conf.argmax(axis=1))


def test_serialisation_round_trip_gives_identical_outputs(trained, d0):
    data = model_to_bytes(trained, "small_cnn", CONFIG, {"version": 3, "round": 1})
    loaded, meta = model_from_bytes(data)
    assert meta == {"version": 3, "round": 1} and not loaded.training
    buffers = dict(loaded.named_buffers())
    assert any(name.endswith("running_mean") for name in buffers)
    for name, value in trained.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    a, b = predict(trained, d0[0][:50]), predict(loaded, d0[0][:50])
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_a_model_with_a_nan_or_infinite_weight_is_rejected(trained):
    """Issue 24: inference took a NaN-weight model, and the tuner went silent on it."""
    for bad in (float("nan"), float("inf")):
        model = build("small_cnn", **CONFIG)
        model.load_state_dict(trained.state_dict())
        with torch.no_grad():
            next(model.parameters()).view(-1)[7] = bad
        data = model_to_bytes(model, "small_cnn", CONFIG, {})
        with pytest.raises(ValueError, match="holds NaN or infinite values"):
            model_from_bytes(data)


def test_random_bytes_are_rejected():
    with pytest.raises(ValueError):
        model_from_bytes(np.random.default_rng(0).bytes(256))
    with pytest.raises(ValueError):
        model_from_bytes(b"")
    with pytest.raises(ValueError):
        model_from_bytes(msgpack.packb([1, 2, 3]))


def test_pickle_payload_is_rejected_without_running_it(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    assert (
        pickle.loads(pickle.dumps(Exploit())) == 0 and marker.exists()
    )  # the payload works when unpickled
    marker.unlink()
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        with pytest.raises(ValueError):
            model_from_bytes(pickle.dumps(Exploit(), protocol=protocol))
    saved = io.BytesIO()
    torch.save(Exploit(), saved)  # torch's own format: a zip holding a pickle
    with pytest.raises(ValueError):
        model_from_bytes(saved.getvalue())
    # The same bytes smuggled into a tensor's data are only ever read as numbers.
    with pytest.raises(ValueError):
        model_from_bytes(
            msgpack.packb(
                {
                    "format": "harvestnet.model",
                    "format_version": 1,
                    "arch": "small_cnn",
                    "config": CONFIG,
                    "tensors": {"x": pickle.dumps(Exploit())},
                    "meta": {},
                }
            )
        )
    assert not os.path.exists(marker)


def _mutated(model: torch.nn.Module, change) -> bytes:
    payload = _payload(model)
    change(payload)
    return msgpack.packb(payload, use_bin_type=True)


def _shrink(payload: dict) -> None:
    spec = payload["tensors"]["head.weight"]
    spec["shape"] = [spec["shape"][0], spec["shape"][1] // 2]
    spec["data"] = spec["data"][: len(spec["data"]) // 2]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p: p.update(format="other.model"), "harvestnet.model"),
        (lambda p: p.update(format_version=99), "format_version"),
        (lambda p: p.update(arch="vgg"), "unknown architecture"),
        (lambda p: p.update(arch=["small_cnn"]), "unknown architecture"),
        (lambda p: p["config"].update(width=10**9), "config"),
        (lambda p: p["config"].update(depth=3), "config"),
        (
            lambda p: p["tensors"].update(
                extra={"dtype": "float32", "shape": [1], "data": b"\0" * 4}
            ),
            "unexpected",
        ),
        (lambda p: p["tensors"].pop("head.bias"), "missing"),
        (_shrink, "shape"),
        (lambda p: p["tensors"]["head.bias"].update(data=b"\0" * 3), "bytes"),
        (lambda p: p["tensors"]["head.bias"].update(dtype="object"), "dtype"),
        (lambda p: p.update(meta=[1]), "meta"),
    ],
)
def test_malformed_payloads_are_rejected(trained, change, message):
    with pytest.raises(ValueError, match=message):
        model_from_bytes(_mutated(trained, change))


def test_training_on_d0_learns_the_classes():
    # test targets in D0's look: this checks learning, not drift
    cfg = ScenarioConfig(seed=5, drift=0.0)
    images, labels = bootstrap_set(cfg, per_class=60, target_count=30)
    test_images, test_labels = test_set(cfg, per_class=40)
    torch.manual_seed(0)
    model = build("small_cnn", num_classes=len(CLASSES))
    before = evaluate(model, test_images, test_labels, TARGET_CLASS)
    reports = []
    result = train(model, images, labels, epochs=6, batch_size=32, progress=reports.append)
    after = evaluate(model, test_images, test_labels, TARGET_CLASS)
    # Seen at seeds 0-3: accuracy 0.68-0.74, target F1 0.81-0.89; chance accuracy is 0.25.
    assert after["accuracy"] > 0.5 and after["accuracy"] > before["accuracy"] + 0.2
    assert after["target_f1"] > 0.5
    assert after["n"] == len(test_labels) and 0 <= after["balanced_accuracy"] <= 1
    assert after["target_auc"] > max(
        0.8, before["target_auc"]
    )  # conf[target] separates targets once trained
    assert (
        evaluate(
            model,
            test_images[test_labels != TARGET_CLASS],
            test_labels[test_labels != TARGET_CLASS],
            TARGET_CLASS,
        )["target_auc"]
        is None
    )  # no targets: no AUC
    assert [r["epoch"] for r in reports] == [1, 2, 3, 4, 5, 6] and reports[-1][
        "train_loss"
    ] < reports[0]["train_loss"]
    assert (
        result["epochs_run"] == 6
        and result["n_train"] == len(labels)
        and result["best_val_loss"] is None
    )


def test_balanced_weights():
    # n=4 over k=2 present classes; classes 2 and 3 are absent.
    np.testing.assert_allclose(balanced_weights(np.array([0, 0, 0, 1]), 4), [4 / 6, 2.0, 1.0, 1.0])


def test_training_is_deterministic(d0):
    a, b = _model(), _model()
    train(a, *d0, epochs=1, seed=7)
    train(b, *d0, epochs=1, seed=7)
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), name


def test_early_stopping_restores_the_best_epoch(d0):
    images, labels = d0
    order = np.random.default_rng(0).permutation(len(labels))
    fit, held = order[:100], order[100:]
    reports = []
    model = _model()
    # A high learning rate makes the validation loss bounce, so patience has something to do.
    result = train(
        model,
        images[fit],
        labels[fit],
        epochs=12,
        lr=0.03,
        class_weight=None,
        val=(images[held], labels[held]),
        patience=2,
        progress=reports.append,
    )
    losses = [r["val_loss"] for r in reports]
    assert result["epochs_run"] == len(reports) and result["best_epoch"] == 1 + int(
        np.argmin(losses)
    )
    assert result["best_val_loss"] == pytest.approx(min(losses))
    assert (
        result["epochs_run"] == result["best_epoch"] + 2 < 12
    )  # stopped after `patience` worse epochs
    with torch.no_grad():
        model.eval()
        loss = torch.nn.functional.cross_entropy(
            model(to_tensor(images[held])), torch.from_numpy(labels[held])
        )
    assert loss.item() == pytest.approx(min(losses), rel=1e-4)  # the best weights, not the last


def test_fine_tune_head_trains_only_the_head(trained, d0):
    model = _model()
    model.load_state_dict(trained.state_dict())
    backbone = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    head = {k: v.clone() for k, v in model.head.state_dict().items()}
    train(model, *d0, epochs=1, fine_tune="head")
    for name, value in model.backbone.state_dict().items():
        assert torch.equal(value, backbone[name]), name  # running stats included
    assert not all(torch.equal(v, head[k]) for k, v in model.head.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())  # a later full fine-tune still works


def test_evaluate_matches_its_definition(trained):
    images, labels = test_set(ScenarioConfig(seed=4), per_class=20)
    predicted, _, _ = predict(trained, images)
    result = evaluate(trained, images, labels, [TARGET_CLASS])
    truth, hit = labels == TARGET_CLASS, predicted == TARGET_CLASS
    tp = np.sum(truth & hit)
    assert result["accuracy"] == pytest.approx(np.mean(predicted == labels))
    assert result["target_recall"] == pytest.approx(tp / truth.sum())
    assert result["target_precision"] == pytest.approx(tp / hit.sum() if hit.any() else 0.0)
    assert evaluate(trained, images, labels, TARGET_CLASS) == result


# --- ResNet-20 -------------------------------------------------------------------------------------


def _resnet(num_classes: int = 4, seed: int = 0) -> ResNet20:
    torch.manual_seed(seed)
    return build("resnet20", num_classes=num_classes)


def test_resnet20_shapes_and_interface():
    model = _resnet().eval()
    assert isinstance(model, PerceptionModel) and model.num_classes == 4
    assert model.head.in_features == 64 and model.head.out_features == 4
    backbone = sum(p.numel() for p in model.backbone.parameters())
    assert (
        backbone == 269_072
    )  # He et al.'s 0.27 M, less the CIFAR head: no parameters in the shortcuts
    assert not any("shortcut" in name for name in model.state_dict())
    x = torch.rand(2, 3, 32, 32)
    assert model.embed(x).shape == (2, 64) and model(x).shape == (2, 4)
    assert torch.equal(model(x), model.head(model.embed(x)))
    assert model.embed(torch.rand(1, 3, 45, 37)).shape == (1, 64)  # global pooling: any size
    assert len(model.blocks()) == 10
    for size in ((32, 32), (40, 56)):
        labels, conf, emb = predict(model, np.zeros((3, *size, 3), dtype=np.uint8))
        assert labels.shape == (3,) and conf.shape == (3, 4) and emb.shape == (3, 64)


@pytest.mark.parametrize("size", [8, 7])
def test_option_a_shortcut_subsamples_and_zero_pads_both_sides(size):
    model = _resnet()
    shortcuts = {
        name: block.shortcut
        for name, block in model.backbone.named_modules()
        if hasattr(block, "shortcut")
    }
    assert [n for n, s in shortcuts.items() if not isinstance(s, torch.nn.Identity)] == [
        "layer2.0",
        "layer3.0",
    ]
    x = torch.rand(2, 16, size, size)
    out = shortcuts["layer2.0"](x)
    block = model.backbone.layer2[0]
    assert (
        out.shape == block.conv1(x).shape == (2, 32, 4, 4)
    )  # odd sizes too: it must add to the conv path
    assert torch.equal(out[:, 8:24], x[:, :, ::2, ::2])  # 16 channels in the middle ...
    assert not out[:, :8].any() and not out[:, 24:].any()  # ... and 8 zero channels on each side


def test_normalisation_belongs_to_the_model_and_survives_bytes():
    model = _resnet()
    # non-default BatchNorm statistics, so the round trip has something to carry
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
    model.eval()
    x = torch.rand(3, 3, 32, 32)
    mean, std = (
        torch.tensor(ResNet20.MEAN).view(1, 3, 1, 1),
        torch.tensor(ResNet20.STD).view(1, 3, 1, 1),
    )
    assert torch.equal(model.embed(x), model.backbone((x - mean) / std))
    assert ResNet20.MEAN != SmallCNN.MEAN and torch.equal(
        _model().mean.flatten(), torch.tensor(SmallCNN.MEAN)
    )
    assert (
        "mean" not in model.state_dict() and "std" not in model.state_dict()
    )  # payloads carry weights only

    loaded, _ = model_from_bytes(model_to_bytes(model, "resnet20", {"num_classes": 4}, {}))
    assert (
        isinstance(loaded, ResNet20)
        and torch.equal(loaded.mean, model.mean)
        and torch.equal(loaded.std, model.std)
    )
    assert loaded.state_dict()["backbone.bn1.num_batches_tracked"].dtype == torch.int64
    for name, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    images = np.random.default_rng(0).integers(0, 256, (20, 32, 32, 3), dtype=np.uint8)
    for a, b in zip(predict(model, images), predict(loaded, images)):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="resnet20"):
        model_to_bytes(model, "small_cnn", {"num_classes": 4}, {})  # the arch must be the model's


# --- models by path --------------------------------------------------------------------------------


def _as_cifar_checkpoint(model: ResNet20) -> dict:
    """model's weights named as pytorch_resnet_cifar10 names them (DataParallel prefix, `linear` head)."""
    renamed = {}
    for name, value in model.state_dict().items():
        name = (
            name.replace("head.", "linear.", 1)
            if name.startswith("head.")
            else name.removeprefix("backbone.")
        )
        renamed["module." + name] = value.clone()
    return {"best_prec1": 91.0, "state_dict": renamed}


def test_state_dict_file_as_backbone_or_full_model(tmp_path):
    source = _resnet(num_classes=10, seed=1)
    torch.save(_as_cifar_checkpoint(source), tmp_path / "cifar.th")
    torch.save(source.state_dict(), tmp_path / "plain.pt")  # our own names, no wrapper
    for path in (tmp_path / "cifar.th", tmp_path / "plain.pt"):
        full = load_model("resnet20", 10, path)  # head "auto": 10 outputs fit
        assert not full.training
        for name, value in source.state_dict().items():
            assert torch.equal(full.state_dict()[name], value), (path, name)
        torch.manual_seed(5)
        transfer = load_model("resnet20", 4, path)  # our classes differ: a fresh head
        assert transfer.head.out_features == 4
        for name, value in source.backbone.state_dict().items():
            assert torch.equal(transfer.backbone.state_dict()[name], value), (path, name)
        torch.manual_seed(5)
        assert torch.equal(transfer.head.weight, build("resnet20", 4).head.weight)
    fresh = load_model("resnet20", 10, tmp_path / "cifar.th", head="fresh")
    assert not torch.equal(fresh.head.weight, source.head.weight)
    with pytest.raises(ValueError, match=r"linear|head.*4 classes"):
        load_model("resnet20", 4, tmp_path / "cifar.th", head="load")


def test_state_dict_file_that_does_not_fit_names_the_keys(tmp_path):
    checkpoint = _as_cifar_checkpoint(_resnet(num_classes=10))
    state = checkpoint["state_dict"]
    del state["module.layer2.1.conv1.weight"]
    state["module.fc.weight"] = torch.zeros(10, 64)
    torch.save(checkpoint, tmp_path / "doctored.th")
    with pytest.raises(
        ValueError,
        match=r"missing \['backbone.layer2.1.conv1.weight'\], "
        r"unexpected \['backbone.fc.weight'\]",
    ):
        load_model("resnet20", 4, tmp_path / "doctored.th")
    torch.save({"module.conv1.weight": torch.zeros(16, 3, 5, 5)}, tmp_path / "misshapen.th")
    with pytest.raises(
        ValueError, match=r"backbone.conv1.weight \(16, 3, 5, 5\) \(needs \(16, 3, 3, 3\)\)"
    ):
        load_model("resnet20", 4, tmp_path / "misshapen.th")
    torch.save([1, 2, 3], tmp_path / "list.th")
    with pytest.raises(ValueError, match="not a state dict"):
        load_model("resnet20", 4, tmp_path / "list.th")
    with pytest.raises(ValueError, match="resnet1000"):
        load_model("resnet1000", 4, tmp_path / "list.th")


def test_state_dict_file_is_loaded_without_running_code(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    torch.save({"state_dict": Exploit()}, tmp_path / "exploit.th")
    with pytest.raises(ValueError, match="weights-only"):
        load_model("resnet20", 4, tmp_path / "exploit.th")
    assert not marker.exists()


@needs_data
def test_cifar10_resnet20_loads_as_a_pretrained_backbone():
    checkpoint = torch.load(RESNET20_CIFAR10, map_location="cpu", weights_only=True)["state_dict"]
    model = load_model("resnet20", 4, RESNET20_CIFAR10)
    assert model.head.out_features == 4  # fresh: CIFAR's 10 classes are not ours
    for name, value in model.backbone.state_dict().items():
        if not name.endswith("num_batches_tracked"):  # the checkpoint predates that counter
            assert torch.equal(value, checkpoint["module." + name]), name
    cifar = load_model("resnet20", 10, RESNET20_CIFAR10, head="load")
    assert torch.equal(cifar.head.weight, checkpoint["module.linear.weight"])


def _bn_statistics_error(model: PerceptionModel, images: np.ndarray) -> np.ndarray:
    """For each BatchNorm, how far the batch's channel means lie from its running means (in units of
    its running std): small where the layers see what they saw in training."""
    errors = []

    def measure(module, inputs, _):
        mean = inputs[0].mean(dim=(0, 2, 3))
        errors.append(
            ((mean - module.running_mean).abs().mean() / module.running_var.sqrt().mean()).item()
        )

    hooks = [
        m.register_forward_hook(measure)
        for m in model.modules()
        if isinstance(m, torch.nn.BatchNorm2d)
    ]
    with torch.no_grad():
        model.eval()(to_tensor(images))
    for hook in hooks:
        hook.remove()
    return np.array(errors)


class _OneSidedPad(torch.nn.Module):
    """The mistake the option-A test must catch: new channels all on one side."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.pad(x[:, :, ::2, ::2], (0, 0, 0, 0, 0, x.shape[1]))


@needs_data
def test_pretrained_weights_see_activations_like_in_training(gtsrb):
    """The option-A layout checked against the real weights: with it right, every BatchNorm sees
    inputs close to its CIFAR-10 running statistics, even on traffic signs."""
    images = gtsrb[0]
    model = load_model("resnet20", 10, RESNET20_CIFAR10, head="load")
    right = _bn_statistics_error(model, images)
    # Seen: 0.05-0.16 across the 19 BatchNorms; up to 0.45 with one-sided padding, 0.53 with no
    # input normalisation at all.
    assert len(right) == 19 and right.max() < 0.22
    for block in (model.backbone.layer2[0], model.backbone.layer3[0]):
        block.shortcut = _OneSidedPad()
    assert _bn_statistics_error(model, images).max() > 0.3


# --- TorchScript -----------------------------------------------------------------------------------


@pytest.mark.filterwarnings(
    "ignore::DeprecationWarning"
)  # torch 2.13 deprecates TorchScript for torch.export
def test_torchscript_file_behind_the_same_interface(trained, d0, tmp_path):
    images = d0[0][:40]
    labels, conf, emb = predict(trained, images)
    torch.jit.script(trained).save(str(tmp_path / "scripted.pt"))
    scripted = load_model("small_cnn", 4, tmp_path / "scripted.pt", format="torchscript")
    assert isinstance(scripted, TorchScriptModel) and not scripted.training
    s_labels, s_conf, s_emb = predict(scripted, images)
    assert np.array_equal(s_labels, labels)
    np.testing.assert_allclose(s_conf, conf, atol=1e-6)
    np.testing.assert_allclose(
        s_emb, emb, atol=1e-5
    )  # its own embed(): 32-d, normalisation included

    # A traced file keeps only forward(): the logits then serve as the embedding.
    torch.jit.trace(trained, to_tensor(images[:2])).save(str(tmp_path / "traced.pt"))
    traced = load_model("anything", 4, tmp_path / "traced.pt", format="torchscript")
    t_labels, t_conf, t_emb = predict(traced, images)
    assert np.array_equal(t_labels, labels) and t_emb.shape == (40, 4)
    np.testing.assert_allclose(t_conf, conf, atol=1e-6)
    with torch.no_grad():
        np.testing.assert_allclose(t_emb, trained(to_tensor(images)).numpy(), atol=1e-5)

    # Code never travels: such a model cannot become a payload, and a file's bytes are no payload.
    with pytest.raises(ValueError, match="TorchScriptModel"):
        model_to_bytes(scripted, "small_cnn", CONFIG, {})
    with pytest.raises(ValueError):
        model_from_bytes((tmp_path / "scripted.pt").read_bytes())
    with pytest.raises(ValueError, match="5"):
        predict(load_model("small_cnn", 5, tmp_path / "scripted.pt", format="torchscript"), images)
    with pytest.raises(ValueError, match="block order"):
        train(scripted, *d0, epochs=1, fine_tune=1)


# --- fine-tuning choices ---------------------------------------------------------------------------


def _changed(before: dict, model: torch.nn.Module) -> set[str]:
    return {
        name for name, value in model.state_dict().items() if not torch.equal(value, before[name])
    }


def test_fine_tune_last_k_blocks_trains_only_those_and_the_head(d0):
    model = _resnet()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    train(model, d0[0][:64], d0[1][:64], epochs=1, fine_tune=2)
    changed = _changed(before, model)
    trained = ("backbone.layer3.1.", "backbone.layer3.2.", "head.")
    assert changed and all(name.startswith(trained) for name in changed)
    # Every weight, bias and running statistic of the trained blocks moved; nothing else did.
    expected = {
        name
        for name in before
        if name.startswith(trained) and not name.endswith("num_batches_tracked")
    }
    assert expected <= changed
    assert all(p.requires_grad for p in model.parameters())

    small = _model()
    before = {k: v.clone() for k, v in small.state_dict().items()}
    train(small, *d0, epochs=1, fine_tune=1)  # SmallCNN's last block: the embedding layer
    assert {name.rsplit(".", 1)[0] for name in _changed(before, small)} == {"backbone.17", "head"}
    assert len(small.blocks()) == 5


@pytest.mark.parametrize("fine_tune", [0, 11, True, "backbone", 2.0])
def test_fine_tune_choices_are_checked(d0, fine_tune):
    with pytest.raises(ValueError, match="fine_tune"):
        train(_resnet(), *d0, epochs=1, fine_tune=fine_tune)


# --- real data: transfer learning on GTSRB ----------------------------------------------------------

# Speed limit 30, right-of-way, stop, general caution, road work: three of them red-rimmed triangles.
GTSRB_CLASSES = (1, 11, 14, 18, 25)


def _gtsrb_tracks(label: int, tracks: np.ndarray, frame_step: int) -> list[np.ndarray]:
    folder = DATA / "gtsrb" / "train" / f"{label:05d}"
    images = []
    for track in tracks:
        for frame in range(0, 30, frame_step):
            path = folder / f"{track:05d}_{frame:05d}.ppm"
            if path.exists():  # a few tracks are shorter than 30 frames
                rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
                images.append(cv2.resize(rgb, (32, 32), interpolation=cv2.INTER_AREA))
    return images


@pytest.fixture(scope="module")
def gtsrb() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(train images, labels, test images, labels) split by track: the 30 frames of a track show one
    physical sign, so a split by image would test on near copies of training images. 10 tracks a
    class to train on (every 6th frame), 6 others to test on (every 3rd frame)."""
    rng = np.random.default_rng(0)
    train_x, train_y, test_x, test_y = [], [], [], []
    for label, gtsrb_class in enumerate(GTSRB_CLASSES):
        folder = DATA / "gtsrb" / "train" / f"{gtsrb_class:05d}"
        tracks = rng.permutation(sorted({int(p.name[:5]) for p in folder.glob("*.ppm")}))
        fit, held = tracks[:10], tracks[10:16]
        assert not set(fit) & set(held)
        fit_images, held_images = (
            _gtsrb_tracks(gtsrb_class, fit, 6),
            _gtsrb_tracks(gtsrb_class, held, 3),
        )
        train_x += fit_images
        test_x += held_images
        train_y += [label] * len(fit_images)
        test_y += [label] * len(held_images)
    return np.stack(train_x), np.array(train_y), np.stack(test_x), np.array(test_y)


@pytest.fixture
def two_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


@needs_data
def test_pretrained_resnet20_transfers_to_gtsrb(gtsrb, two_threads):
    train_x, train_y, test_x, test_y = gtsrb
    assert len(train_x) == 250 and len(test_x) == 300

    def accuracy(pretrained: bool, fine_tune, epochs: int, lr: float) -> float:
        torch.manual_seed(0)
        model = load_model("resnet20", len(GTSRB_CLASSES), RESNET20_CIFAR10 if pretrained else None)
        train(model, train_x, train_y, epochs=epochs, lr=lr, fine_tune=fine_tune)
        return float(np.mean(predict(model, test_x)[0] == test_y))

    started = time.perf_counter()
    # The same budget for both: 15 epochs of the head alone (a linear probe), 5 epochs of everything.
    head = {pretrained: accuracy(pretrained, "head", 15, 1e-2) for pretrained in (True, False)}
    full = {pretrained: accuracy(pretrained, "all", 5, 1e-3) for pretrained in (True, False)}
    print(
        f"GTSRB, 5 classes, split by track: head {head}, all {full}; {time.perf_counter() - started:.1f} s"
    )
    # Seen at seeds 0-5 (chance 0.2): head 0.57-0.63 pretrained, 0.11-0.24 random;
    # all 0.84-0.96 pretrained, 0.37-0.46 random.
    assert head[True] > 0.45 and head[True] > head[False] + 0.2
    assert full[True] > 0.75 and full[True] > full[False] + 0.25
