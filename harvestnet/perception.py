"""The perception DNN of eq. 1: image -> (label, softmax confidences, embedding).

Every model is backbone -> embedding -> head -> softmax (PerceptionModel), whatever its origin: one
of the architectures built here (a small CNN; the CIFAR ResNet-20, which can start from pretrained
weights), a state dict file for one of them, or a local TorchScript file. Also training (transfer
learning, Insight 1: fine-tune everything, only the head, or the last k blocks), evaluation, and a
serialisation that is safe to load from the bus: a msgpack map of raw tensors, never pickle, never code.
"""

from __future__ import annotations

import copy
import os
import pickle
import time
from collections.abc import Callable, Sequence
from typing import Literal

import msgpack
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from harvestnet.images import resize

MODEL_FORMAT = "harvestnet.model"
MODEL_FORMAT_VERSION = 1
_DTYPES = {"float32": np.float32, "float64": np.float64, "float16": np.float16, "int64": np.int64}
_MAX_CONFIG_INT = 4096  # a payload must not be able to ask for an absurdly large model

# Datasets here are a few hundred images, a few batches an epoch: with BatchNorm's default momentum
# 0.1 the running statistics lag the weights for epochs, and early stopping then keeps a model that
# predicts one class in eval mode.
_BN_MOMENTUM = 0.3

FineTune = Literal["all", "head"] | int  # what train() updates; see _trained_modules


class PerceptionModel(nn.Module):
    """The contract that inference, trainer and tuner rely on, for every model.

    Input: float32 (N, 3, H, W) RGB in [0, 1], as to_tensor gives it. The backbones pool globally, so
    any H, W runs, but a model is trained and run at its `input_size` (width, height): predict and
    train resize images to it (harvestnet/images.py), so frames travel at their native size and
    only the model sees them small. The model normalises its input itself, so weights never part
    from the statistics they were trained with (in predict, in train, after a round trip through
    bytes). embed(x) is the backbone's embedding
    (N, D); head maps it to logits (N, num_classes); forward(x) = head(embed(x)).
    """

    INPUT_SIZE: tuple[int, int] = (32, 32)  # the CIFAR-sized architectures built here

    def __init__(
        self,
        backbone: nn.Module,
        head: nn.Module,
        num_classes: int,
        mean: Sequence[float],
        std: Sequence[float],
        input_size: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        self.backbone, self.head, self.num_classes = backbone, head, num_classes
        self.input_size = tuple(input_size or self.INPUT_SIZE)
        # Not persistent: the architecture fixes them, so state dicts and payloads carry weights only.
        self.register_buffer(
            "mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False
        )

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone((x - self.mean) / self.std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(x))

    def blocks(self) -> list[nn.Module]:
        """The backbone's parameterised blocks, input to output: fine_tune=k trains the last k."""
        raise ValueError(
            f"{type(self).__name__} defines no block order: fine_tune must be 'all' or 'head'"
        )


class SmallCNN(PerceptionModel):
    """Four conv blocks and a linear embedding layer (the backbone), and a linear head."""

    MEAN = (0.45, 0.45, 0.45)  # fixed, so a model's inputs never depend on which data it saw
    STD = (0.25, 0.25, 0.25)

    def __init__(self, num_classes: int, embedding_dim: int = 64, width: int = 16) -> None:
        def block(c_in: int, c_out: int, pool: bool) -> list[nn.Module]:
            conv = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)  # BatchNorm supplies the bias
            layers: list[nn.Module] = [
                conv,
                nn.BatchNorm2d(c_out, momentum=_BN_MOMENTUM),
                nn.ReLU(),
            ]
            return layers + [nn.MaxPool2d(2)] if pool else layers

        # One flat Sequential, so state dict names (backbone.<i>.*) stay those of models already saved.
        backbone = nn.Sequential(
            *block(3, width, False),
            *block(width, width, True),
            *block(width, 2 * width, True),
            *block(2 * width, 4 * width, True),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
            nn.Linear(4 * width, embedding_dim),
            nn.ReLU(),
        )
        super().__init__(
            backbone, nn.Linear(embedding_dim, num_classes), num_classes, self.MEAN, self.STD
        )

    def blocks(self) -> list[nn.Module]:
        """Each conv with its BatchNorm, then the embedding layer: 5 blocks."""
        groups: list[list[nn.Module]] = []
        for layer in self.backbone:
            if isinstance(layer, (nn.Conv2d, nn.Linear)):
                groups.append([layer])
            elif isinstance(layer, nn.BatchNorm2d):
                groups[-1].append(layer)
        return [nn.Sequential(*group) for group in groups]


class _OptionAShortcut(nn.Module):
    """He et al.'s option A: the identity, subsampled by 2 and zero-padded with the new channels
    (half on each side, as the CIFAR ResNet-20 weights expect); it has no parameters."""

    def __init__(self, extra_channels: int) -> None:
        super().__init__()
        self.pad = extra_channels // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pad(x[:, :, ::2, ::2], (0, 0, 0, 0, self.pad, self.pad))


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out, momentum=_BN_MOMENTUM)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out, momentum=_BN_MOMENTUM)
        self.shortcut = (
            _OptionAShortcut(c_out - c_in) if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + self.shortcut(x))


class _ResNet20Backbone(nn.Module):
    """Names as in the CIFAR ResNet-20 checkpoints (conv1, bn1, layer{1,2,3}.{0,1,2}.*), so their
    state dicts load as they are."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 16, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(16, momentum=_BN_MOMENTUM)
        stages, c_in = [], 16
        for c_out, stride in ((16, 1), (32, 2), (64, 2)):
            stages.append(
                nn.Sequential(
                    _BasicBlock(c_in, c_out, stride),
                    _BasicBlock(c_out, c_out, 1),
                    _BasicBlock(c_out, c_out, 1),
                )
            )
            c_in = c_out
        self.layer1, self.layer2, self.layer3 = stages

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layer3(self.layer2(self.layer1(F.relu(self.bn1(self.conv1(x))))))
        return F.adaptive_avg_pool2d(x, 1).flatten(1)  # global pooling: any input size


class ResNet20(PerceptionModel):
    """ResNet-20 for 32x32 inputs (He et al. 2016, sec. 4.2): 3 stages of 3 BasicBlocks at 16/32/64
    channels, option-A shortcuts, global average pooling to a 64-d embedding; about 0.27 M parameters.
    Laid out like Yerlan Idelbayev's pytorch_resnet_cifar10, whose CIFAR-10 weights it loads."""

    MEAN = (0.485, 0.456, 0.406)  # the normalisation those weights were trained with
    STD = (0.229, 0.224, 0.225)
    HEAD_ALIASES = ("linear.",)  # the head's name in those checkpoints

    def __init__(self, num_classes: int) -> None:
        super().__init__(
            _ResNet20Backbone(), nn.Linear(64, num_classes), num_classes, self.MEAN, self.STD
        )
        for module in self.modules():  # the initialisation of the reference implementation
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(module.weight)

    def blocks(self) -> list[nn.Module]:
        """The stem (conv1, bn1), then the 9 BasicBlocks: 10 blocks."""
        b = self.backbone
        return [nn.Sequential(b.conv1, b.bn1), *b.layer1, *b.layer2, *b.layer3]


# their names, for a topology: model_spec.ARCHITECTURES
ARCHITECTURES: dict[str, type[PerceptionModel]] = {"small_cnn": SmallCNN, "resnet20": ResNet20}


def build(arch: str, num_classes: int, **config) -> PerceptionModel:
    """A freshly initialised model (from torch's global RNG)."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; known: {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[arch](num_classes=num_classes, **config)


class _ScriptedEmbedding(nn.Module):
    def __init__(self, scripted: torch.jit.ScriptModule) -> None:
        super().__init__()
        self.scripted = scripted

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scripted.embed(x)


class TorchScriptModel(PerceptionModel):
    """A local TorchScript file behind the same contract. It carries its own code, preprocessing
    included, so it gets to_tensor's [0, 1] RGB as it is: no normalisation is added."""

    def __init__(
        self, scripted: torch.jit.ScriptModule, num_classes: int, input_size: tuple[int, int]
    ) -> None:
        if hasattr(scripted, "embed") and hasattr(scripted, "head"):
            backbone, head = _ScriptedEmbedding(scripted), scripted.head
        else:
            # Only forward() to go by: it gives logits, and the logits double as the embedding. A
            # coarse one (num_classes dimensions): similarity and diversity scores see less than they
            # would in a backbone's embedding.
            backbone, head = scripted, nn.Identity()
        super().__init__(backbone, head, num_classes, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), input_size)


def load_model(
    arch: str,
    num_classes: int,
    weights: str | os.PathLike | None = None,
    format: Literal["state_dict", "torchscript"] = "state_dict",
    *,
    head: Literal["auto", "fresh", "load"] = "auto",
    input_size: tuple[int, int] | None = None,
) -> PerceptionModel:
    """A model named in the topology: a local file, never a payload from the bus.

    format "state_dict": architecture arch, with weights (if any) from a torch.save'd state dict,
    plain or under 'state_dict', names optionally prefixed 'module.' (DataParallel). head "load"
    takes the file's head too (a full model), "fresh" keeps the backbone only (a pretrained backbone
    for our classes), "auto" loads the head when the file has one of num_classes outputs.
    format "torchscript": any TorchScript file (arch is then only a name); it runs code from the file.
    input_size (width, height): what predict resizes images to; None: the architecture's (32x32).
    """
    if format == "torchscript":
        if weights is None:
            raise ValueError("a TorchScript model needs its file: weights=None")
        try:
            scripted = torch.jit.load(os.fspath(weights), map_location="cpu")
        except RuntimeError as exc:  # a torch.save file, say: a zip, but no TorchScript archive
            raise ValueError(f"{weights}: not a TorchScript file: {exc}") from None
        return TorchScriptModel(scripted, num_classes, input_size or (32, 32)).eval()
    if format != "state_dict":
        raise ValueError(f"format must be 'state_dict' or 'torchscript', got {format!r}")
    if head not in ("auto", "fresh", "load"):
        raise ValueError(f"head must be 'auto', 'fresh' or 'load', got {head!r}")
    model = build(arch, num_classes)
    if input_size is not None:  # the backbones pool globally: any input size runs
        model.input_size = tuple(input_size)
    if weights is not None:
        _load_state_dict_file(model, weights, head)
    return model.eval()


def _load_state_dict_file(model: PerceptionModel, path: str | os.PathLike, head: str) -> None:
    try:
        # weights_only: tensors, never code
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ValueError(f"{path}: not a weights-only torch file: {exc}") from None
    state = raw["state_dict"] if isinstance(raw, dict) and "state_dict" in raw else raw
    if (
        not isinstance(state, dict)
        or not state
        or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items())
    ):
        raise ValueError(f"{path}: not a state dict (a map of names to tensors)")
    state = {_own_name(name, type(model)): value for name, value in state.items()}
    own = model.state_dict()
    own_head = {k for k in own if k.startswith("head.")}
    file_head = {k for k in state if k.startswith("head.")}
    head_fits = file_head == own_head and all(state[k].shape == own[k].shape for k in own_head)
    if head == "load" and not head_fits:
        raise ValueError(
            f"{path}: its head {_shapes(state, file_head)} does not fit the model's "
            f"{_shapes(own, own_head)} ({model.num_classes} classes)"
        )
    if head == "fresh" or (head == "auto" and not head_fits):
        state = {k: v for k, v in state.items() if k not in file_head}
        own = {k: v for k, v in own.items() if k not in own_head}
    # Checkpoints from before torch 0.4.1 (the CIFAR ResNet-20's among them) lack BatchNorm's
    # num_batches_tracked; it only counts batches, unused at a fixed momentum, so it may stay 0.
    missing = sorted(k for k in set(own) - set(state) if not k.endswith("num_batches_tracked"))
    unexpected = sorted(set(state) - set(own))
    misshapen = sorted(
        f"{k} {tuple(state[k].shape)} (needs {tuple(own[k].shape)})"
        for k in set(own) & set(state)
        if state[k].shape != own[k].shape
    )
    if missing or unexpected or misshapen:
        raise ValueError(
            f"{path} does not fit architecture {type(model).__name__}: missing {_listed(missing)}, "
            f"unexpected {_listed(unexpected)}, wrong shape {_listed(misshapen)}"
        )
    model.load_state_dict(
        state, strict=False
    )  # strict=False only for num_batches_tracked, checked above


def _own_name(name: str, arch: type[PerceptionModel]) -> str:
    """A checkpoint's tensor name as this module names it: backbone.* / head.*."""
    name = name.removeprefix("module.")
    if name.startswith(("backbone.", "head.")):
        return name
    for alias in getattr(arch, "HEAD_ALIASES", ()):
        if name.startswith(alias):
            return "head." + name.removeprefix(alias)
    return "backbone." + name  # checkpoints of other code name the backbone's layers at top level


def _shapes(state: dict, names: set[str]) -> dict[str, tuple[int, ...]]:
    return {k: tuple(state[k].shape) for k in sorted(names)}


def _listed(names: list[str], most: int = 12) -> str:
    return str(names) if len(names) <= most else f"{names[:most]} and {len(names) - most} more"


def pick_device(name: str = "auto") -> torch.device:
    """`auto` (a CUDA GPU, else Apple's MPS, else the CPU), `cpu`, `cuda`, `cuda:N` or `mps`; a
    ValueError naming what this host has when the device is not there."""
    cuda, mps = torch.cuda.is_available(), torch.backends.mps.is_available()
    if name == "auto":
        return torch.device("cuda" if cuda else "mps" if mps else "cpu")
    device = torch.device(name)  # RuntimeError on a malformed name: Params' pattern refuses those
    there = {
        "cpu": True,
        "cuda": cuda and (device.index or 0) < torch.cuda.device_count(),
        "mps": mps,
    }.get(device.type, False)
    if not there:
        present = ["cpu"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())] * cuda
        present += ["mps"] * mps
        raise ValueError(
            f"device {name}: not on this host (torch {torch.__version__} sees {', '.join(present)})"
        )
    return device


def device_of(model: nn.Module) -> torch.device:
    return next(model.parameters(), torch.empty(0)).device


def model_inputs(images: np.ndarray, model: PerceptionModel) -> np.ndarray:
    """uint8 (N, H, W, 3) images at the model's input size (a no-op when they are)."""
    width, height = model.input_size
    if images.shape[1:3] == (height, width):
        return images
    return np.stack([resize(image, (width, height)) for image in images])


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) RGB -> float32 (N, 3, H, W) in [0, 1]; each model normalises it its own way."""
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(
            f"expected uint8 images of shape (N, H, W, 3), got {images.dtype} {images.shape}"
        )
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


@torch.no_grad()
def predict(
    model: PerceptionModel, images: np.ndarray, batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels (N,) int64, softmax confidences (N, C) float32 and embeddings (N, D) float32."""
    model.eval()
    confidences, embeddings = [], []
    device = device_of(model)
    for start in range(0, len(images), batch_size):
        batch = model_inputs(images[start : start + batch_size], model)
        emb = model.embed(to_tensor(batch).to(device))
        logits = model.head(emb)
        if logits.shape[1] != model.num_classes:  # a TorchScript file may not have said the truth
            raise ValueError(
                f"the model gives {logits.shape[1]} outputs, it was declared with {model.num_classes}"
            )
        confidences.append(torch.softmax(logits, dim=1).cpu().numpy())
        embeddings.append(emb.cpu().numpy())
    if not confidences:
        raise ValueError("predict needs at least one image")
    conf = np.concatenate(confidences).astype(np.float32)
    return conf.argmax(axis=1).astype(np.int64), conf, np.concatenate(embeddings).astype(np.float32)


def model_to_bytes(model: PerceptionModel, arch: str, config: dict, meta: dict) -> bytes:
    """config holds the build() arguments, num_classes included. Only registered architectures go
    on the bus: a TorchScript model is code and stays a local file."""
    if arch not in ARCHITECTURES or not isinstance(model, ARCHITECTURES[arch]):
        raise ValueError(
            f"a {type(model).__name__} cannot travel as architecture {arch!r}; "
            f"registered: {sorted(ARCHITECTURES)}"
        )
    tensors = {}
    for name, value in model.state_dict().items():
        array = value.detach().cpu().contiguous().numpy()
        dtype = array.dtype.name
        if dtype not in _DTYPES:
            raise ValueError(f"tensor {name!r} has dtype {dtype}, which the format does not carry")
        tensors[name] = {"dtype": dtype, "shape": list(array.shape), "data": array.tobytes()}
    payload = {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "arch": arch,
        "config": dict(config),
        "tensors": tensors,
        "meta": meta,
    }
    return msgpack.packb(payload, use_bin_type=True)


def model_from_bytes(data: bytes) -> tuple[PerceptionModel, dict]:
    """(model in eval mode, meta). Raises ValueError on anything but a well-formed model payload."""
    try:
        payload = msgpack.unpackb(data, raw=False)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ValueError(f"model payload is not msgpack: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise ValueError(f"model payload is not a {MODEL_FORMAT!r} map")
    if payload.get("format_version") != MODEL_FORMAT_VERSION:
        raise ValueError(
            f"model format_version {payload.get('format_version')!r} is not {MODEL_FORMAT_VERSION}"
        )
    arch, config, tensors, meta = (payload.get(k) for k in ("arch", "config", "tensors", "meta"))
    if not isinstance(arch, str) or arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; known: {sorted(ARCHITECTURES)}")
    if not isinstance(config, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= _MAX_CONFIG_INT
        for v in config.values()
    ):
        raise ValueError(
            f"model config must map names to integers in [1, {_MAX_CONFIG_INT}], got {config!r}"
        )
    if not isinstance(tensors, dict) or not isinstance(meta, dict):
        raise ValueError("model payload needs a 'tensors' map and a 'meta' map")
    try:
        model = build(arch, **config)
    except TypeError as exc:
        raise ValueError(f"config does not fit architecture {arch!r}: {exc}") from None
    expected = model.state_dict()
    missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    if missing or extra:
        raise ValueError(
            f"tensor names do not match {arch!r}: missing {missing}, unexpected {extra}"
        )
    state = {name: _tensor(name, tensors[name], tuple(ref.shape)) for name, ref in expected.items()}
    model.load_state_dict(state)
    return model.eval(), meta


def _tensor(name: str, spec: object, shape: tuple[int, ...]) -> torch.Tensor:
    if (
        not isinstance(spec, dict)
        or spec.get("dtype") not in _DTYPES
        or not isinstance(spec.get("data"), bytes)
    ):
        raise ValueError(f"tensor {name!r} needs a dtype in {sorted(_DTYPES)} and binary data")
    if spec.get("shape") != list(shape):
        raise ValueError(
            f"tensor {name!r} has shape {spec.get('shape')!r}, the architecture needs {list(shape)}"
        )
    dtype = np.dtype(_DTYPES[spec["dtype"]])
    if len(spec["data"]) != int(np.prod(shape)) * dtype.itemsize:
        raise ValueError(
            f"tensor {name!r} has {len(spec['data'])} bytes, {spec['dtype']} {list(shape)} needs "
            f"{int(np.prod(shape)) * dtype.itemsize}"
        )
    array = np.frombuffer(spec["data"], dtype=dtype).reshape(shape)
    if dtype.kind == "f" and not np.isfinite(array).all():  # it would predict NaN for every frame
        raise ValueError(f"tensor {name!r} holds NaN or infinite values")
    return torch.from_numpy(array.copy())


def balanced_weights(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """n / (k * count) for each of the k classes present, so each weighs as much as a whole
    class would at equal counts; classes absent from labels keep weight 1."""
    present, counts = np.unique(labels, return_counts=True)
    weights = np.ones(num_classes)
    weights[present] = len(labels) / (len(present) * counts)
    return weights


def train(
    model: PerceptionModel,
    images: np.ndarray,
    labels: np.ndarray,
    *,
    epochs: int = 8,
    lr: float = 1e-3,
    batch_size: int = 64,
    class_weight: str | None = "balanced",
    val: tuple[np.ndarray, np.ndarray] | None = None,
    patience: int = 3,
    seed: int = 0,
    fine_tune: FineTune = "all",
    augment: bool = True,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Fit with Adam and (class-weighted) cross-entropy. With val, stop early on the validation
    loss and keep the best epoch's weights. fine_tune: "all" trains everything, "head" only the
    head, an int k the last k of model.blocks() and the head; what is not trained stays as it was,
    BatchNorm running statistics included."""
    if len(images) != len(labels) or len(images) == 0:
        raise ValueError(
            f"need as many labels as images, and at least one: {len(images)} images, {len(labels)} labels"
        )
    if class_weight not in ("balanced", None):
        raise ValueError(f"class_weight must be 'balanced' or None, got {class_weight!r}")
    started = time.perf_counter()
    # all of training's randomness, so the global torch RNG stays untouched
    rng = np.random.default_rng(seed)
    labels = np.asarray(labels, dtype=np.int64)
    device = device_of(model)
    x, y = to_tensor(model_inputs(images, model)), torch.from_numpy(labels)
    weights = (
        balanced_weights(labels, model.num_classes)
        if class_weight == "balanced"
        else np.ones(model.num_classes)
    )
    criterion = nn.CrossEntropyLoss(weight=torch.from_numpy(weights).float().to(device))
    trained_modules = _trained_modules(model, fine_tune)
    trained = list({id(p): p for m in trained_modules for p in m.parameters()}.values())
    if not trained:
        raise ValueError(
            f"fine_tune={fine_tune!r} leaves no parameters to train in {type(model).__name__}"
        )
    trained_ids = {id(p) for p in trained}
    frozen = [p for p in model.parameters() if id(p) not in trained_ids]
    optimizer = torch.optim.Adam(trained, lr=lr)
    val_xy = (
        (
            to_tensor(model_inputs(val[0], model)),
            torch.from_numpy(np.asarray(val[1], dtype=np.int64)),
        )
        if val is not None
        else None
    )

    best_loss, best_epoch, best_state, stale, epoch = float("inf"), 0, None, 0, 0
    was_trainable = [p.requires_grad for p in frozen]
    try:
        for p in frozen:  # no gradients into frozen layers: that is also what makes "head" cheap
            p.requires_grad_(False)
        for epoch in range(1, epochs + 1):
            model.eval()  # frozen means BatchNorm's running statistics too ...
            for module in trained_modules:
                module.train()  # ... only what is trained updates them
            total = 0.0
            # Near-equal batches: a lone sample left over at the end would break BatchNorm.
            for batch in np.array_split(rng.permutation(len(x)), max(1, -(-len(x) // batch_size))):
                index = torch.from_numpy(batch)
                inputs = _augment(x[index], rng) if augment else x[index]
                loss = criterion(model(inputs.to(device)), y[index].to(device))
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += loss.item() * len(batch)
            report = {
                "epoch": epoch,
                "train_loss": total / len(x),
                "val_loss": None,
                "val_acc": None,
            }
            if val_xy is not None:
                report["val_loss"], report["val_acc"] = _validate(model, criterion, *val_xy)
                if report["val_loss"] < best_loss:
                    best_loss, best_epoch, stale = report["val_loss"], epoch, 0
                    best_state = copy.deepcopy(model.state_dict())
                else:
                    stale += 1
            if progress is not None:
                progress(report)
            if val_xy is not None and stale >= patience:
                break
    finally:  # a later fine-tune with other choices must find every parameter as it was
        for p, flag in zip(frozen, was_trainable):
            p.requires_grad_(flag)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return {
        "epochs_run": epoch,
        "best_epoch": best_epoch if val_xy is not None else epoch,
        "best_val_loss": best_loss if val_xy is not None else None,
        "train_s": time.perf_counter() - started,
        "n_train": len(x),
    }


def _trained_modules(model: PerceptionModel, fine_tune: FineTune) -> list[nn.Module]:
    if fine_tune == "all":
        return [model]
    if fine_tune == "head":
        return [model.head]
    if isinstance(fine_tune, int) and not isinstance(fine_tune, bool):
        blocks = model.blocks()
        if not 1 <= fine_tune <= len(blocks):
            raise ValueError(
                f"fine_tune={fine_tune}: {type(model).__name__} has {len(blocks)} blocks"
            )
        return [*blocks[-fine_tune:], model.head]
    raise ValueError(f"fine_tune must be 'all', 'head' or a number of blocks, got {fine_tune!r}")


def _augment(x: torch.Tensor, rng: np.random.Generator, max_shift: int = 2) -> torch.Tensor:
    """Mirror half the batch left-right (roads look alike mirrored) and shift each image by a
    few pixels, filling the border by replication."""
    flip = torch.from_numpy(rng.random(len(x)) < 0.5)
    x = torch.where(flip.view(-1, 1, 1, 1), x.flip(3), x)
    n, _, h, w = x.shape
    padded = F.pad(x, (max_shift,) * 4, mode="replicate")
    dy, dx = (torch.from_numpy(d) for d in rng.integers(0, 2 * max_shift + 1, size=(2, n)))
    # One gather for the whole batch: image i's window starts at (dy[i], dx[i]). Indexing with the
    # channel slice between advanced indices puts the channels last, hence the permute.
    rows = (dy[:, None] + torch.arange(h))[:, :, None]
    cols = (dx[:, None] + torch.arange(w))[:, None, :]
    return padded[torch.arange(n)[:, None, None], :, rows, cols].permute(0, 3, 1, 2).contiguous()


@torch.no_grad()
def _validate(
    model: PerceptionModel, criterion: nn.Module, x: torch.Tensor, y: torch.Tensor
) -> tuple[float, float]:
    model.eval()
    device = device_of(model)
    logits = torch.cat([model(x[i : i + 256].to(device)) for i in range(0, len(x), 256)])
    y = y.to(device)
    return criterion(logits, y).item(), (logits.argmax(1) == y).float().mean().item()


def evaluate(
    model: PerceptionModel, images: np.ndarray, labels: np.ndarray, target: int | Sequence[int]
) -> dict:
    """Overall accuracy, target-vs-rest scores on the predicted labels, and the ROC AUC of
    conf[target] (how well the sampler's score can separate targets, whatever θ)."""
    # here, not at the top: only the trainer scores, and scikit-learn costs every other stage
    # process ~70 MiB and ~1 s of start-up (docs/benchmarks.md, Profile)
    from sklearn.metrics import (
        accuracy_score,
        balanced_accuracy_score,
        precision_recall_fscore_support,
        roc_auc_score,
    )

    targets = np.atleast_1d(np.asarray(target))
    labels = np.asarray(labels, dtype=np.int64)
    predicted, conf, _ = predict(model, images)
    truth, hit = np.isin(labels, targets), np.isin(predicted, targets)
    precision, recall, f1, _ = precision_recall_fscore_support(
        truth, hit, average="binary", zero_division=0
    )
    auc = (
        float(roc_auc_score(truth, conf[:, targets].max(axis=1)))
        if 0 < truth.sum() < len(truth)
        else None
    )
    return {
        "accuracy": float(accuracy_score(labels, predicted)),
        "balanced_accuracy": float(balanced_accuracy_score(truth, hit)),
        "target_precision": float(precision),
        "target_recall": float(recall),
        "target_f1": float(f1),
        "target_auc": auc,
        "n": len(labels),
    }
