"""trainer: pre-train f^0 on D^0 (Algorithm 1, line 2), then f^{i+1} <- Retrain(f^i, D_train^{i+1}) after
every round (line 14): transfer learning from the current model, early stopping on D_val, scored on
an independent test set that is never trained on. Publishes model v(i+1) and its metrics.
"""

from __future__ import annotations

import copy
import logging
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, model_validator

from harvestnet import scenario
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.initial_data import initial_data, plan
from harvestnet.model_spec import ARCHITECTURES, DEVICE_PATTERN
from harvestnet.stages.base import NoParams, Stage
from harvestnet.storage.database import describe
from harvestnet.storage.dataset import Dataset
from harvestnet.storage.models import ModelRegistry

if TYPE_CHECKING:
    from harvestnet import perception

# torch (through perception) is imported where a model is trained: topology.load imports every
# stage kind, and a stage that runs no model starts without it (harvestnet/model_spec.py).


class Params(NoParams):
    arch: Literal[ARCHITECTURES] = "small_cnn"
    """The model's architecture."""
    weights: Path | None = None
    """A state dict to start from, e.g. the pretrained ResNet-20
    (`../shared/data/weights/resnet20_cifar10.th`): its backbone is loaded, its head too when it
    has our number of classes."""
    targets: list[int] = Field(default_factory=lambda: [scenario.TARGET_CLASS], min_length=1)
    """The target class indices, as the sampler's."""
    bootstrap_per_class: int = Field(120, ge=1)
    """D^0: images of every other class."""
    bootstrap_targets: int = Field(12, ge=0)
    """D^0: target images (built-in scenario): only a few."""
    bootstrap_target_tracks: int = Field(2, ge=0)
    """D^0: target tracks (image trees: whole tracks)."""
    bootstrap_dir: Path | None = None
    """D^0 from this class-per-folder tree (harvestnet/initial_data.py); null: the scenario, or a
    folder source's `bootstrap` split."""
    test_dir: Path | None = None
    """The independent test set from this tree; null: the scenario, or a folder source's `test`
    split."""
    test_per_class: int = Field(100, ge=1)
    """Test images per class, where the trainer draws them."""
    # Measured on the built-in scenario (5 seeds, 4 rounds): shorter runs leave the small CNN
    # undertrained, and the round-to-round F1 is then dominated by retraining noise.
    epochs_bootstrap: int = Field(40, ge=1)
    """Epochs for f^0 on D^0."""
    epochs: int = Field(15, ge=1)
    """Epochs for each round's fine-tune."""
    lr: float = Field(1e-3, gt=0)
    """Adam's step size for f^0 (and the rounds, unless `round_lr`)."""
    # A gentler step than f^0's: on GTSRB 1e-4 narrowed a round's spread of target F1 over training
    # seeds 2-4x, and left the lead over random as it was (docs/results/README.md).
    round_lr: float | None = Field(None, gt=0)
    """Each round's fine-tune from f^i; null: `lr`."""
    batch_size: int = Field(64, ge=1)
    """Images per training step."""
    patience: int = Field(5, ge=1)
    """Epochs without a better validation loss before training stops early."""
    fine_tune: Literal["all", "head"] | Annotated[int, Field(strict=True, ge=1)] = "all"
    """What a round trains: `all`; `head` (a frozen backbone, only the classifier learns); or k,
    the last k backbone blocks and the head."""
    class_weight: Literal["balanced", "none"] = "balanced"
    """Weigh the loss by inverse class frequency, so a rare target counts."""
    threads: int = Field(2, ge=1)
    """torch intra-op threads."""
    device: str = Field("auto", pattern=DEVICE_PATTERN)
    """Where training runs: `auto` (a CUDA GPU, else Apple's MPS, else the CPU), `cpu`, `cuda`,
    `cuda:N` or `mps`; one that is not there stops the start."""
    clip_every_n: int = Field(1, ge=1)
    """Clips in bootstrap_dir / test_dir: keep every n-th frame."""
    clip_every_s: float | None = Field(None, gt=0)
    """Clips in bootstrap_dir / test_dir: keep a frame every so many seconds (instead of every_n)."""
    seed: int = 0
    """Training's draws (initialisation, batches, D^0's tracks)."""

    @model_validator(mode="after")
    def _one_clip_rate(self) -> Params:
        if self.clip_every_s is not None and self.clip_every_n != 1:
            raise ValueError("clip_every_n or clip_every_s, not both")
        return self


class _Stopped(Exception):
    pass


def training_seed(params: Params, version: int) -> int:
    """The seed that trains model `version`: each version its own, and the same on a rerun."""
    return params.seed + version


def round_lr(params: Params) -> float:
    return params.lr if params.round_lr is None else params.round_lr


def fit(
    model,
    dataset: Dataset,
    params: Params,
    *,
    epochs: int,
    lr: float,
    fine_tune: perception.FineTune,
    seed: int,
    progress=None,
) -> dict:
    """Train `model` in place on the dataset's train split, stopping early on its val split."""
    from harvestnet import perception

    # the harvest keeps its native size, the model sees its own; a row it cannot learn from is
    # quarantined (Dataset.arrays)
    size, classes = model.input_size, model.num_classes
    train = dataset.arrays("train", size=size, classes=classes)
    val = dataset.arrays("val", size=size, classes=classes)
    return perception.train(
        model,
        train[0],
        train[1],
        epochs=epochs,
        lr=lr,
        batch_size=params.batch_size,
        class_weight=None if params.class_weight == "none" else "balanced",
        val=(val[0], val[1]) if len(val[1]) else None,
        patience=params.patience,
        seed=seed,
        fine_tune=fine_tune,
        progress=progress,
    )


class Trainer(Stage):
    kind = "trainer"
    Params = Params
    # many: every annotator's; a cache announced by several counts once
    INPUTS = {
        "labelled": Port(schemas.LABELLED, required=True, many=True),
        # the robots' round markers: a round's caches are waited for from its end there
        "rounds": Port(schemas.ROUND, many=True),
    }
    OUTPUTS = {"model": Port(schemas.MODEL), "metrics": Port(schemas.METRICS)}

    @classmethod
    def check(cls, topo, spec) -> None:
        # a trainer with no D^0 or test set, or the wrong classes
        classes = plan(topo, spec.params, spec.name).classes
        # the trainer's data say how many classes there are: every other stage's targets too
        for st in topo.stages.values():
            bad = [t for t in getattr(st.params, "targets", ()) if not 0 <= t < len(classes)]
            if bad and st.kind != "trainer":
                raise topo.error(
                    ("stages", st.name, "params", "targets"),
                    f"{bad} are not class indices: the trainer's data have {len(classes)} "
                    f"classes (0-{len(classes) - 1})",
                )

    def setup(self) -> None:
        import torch

        from harvestnet import perception

        torch.set_num_threads(self.params.threads)
        self.device = perception.pick_device(self.params.device)
        self.dataset = Dataset(self.topo.cloud_database)
        self.registry = ModelRegistry(self.topo.cloud_database)
        self.model = None
        self.version = -1
        self.through_round = -1
        self.labelled: dict[int, set[str]] = {}  # round -> caches labelled
        # round -> when the wait for its caches began (monotonic) and on what: its end on the first
        # robot, or its first label if that came first (or the topology wires no robot's markers)
        self.waiting_since: dict[int, tuple[float, str]] = {}
        # round -> robot -> items labelled, new to the dataset, targets among them
        self.harvest: defaultdict[int, defaultdict[str, Counter]] = defaultdict(
            lambda: defaultdict(Counter)
        )
        # A round is complete when the cache of every cache_writer in the topology (of every robot)
        # is labelled; caches of stages attached later join the dataset but are not waited for.
        self.robot_of = self.topo.cache_names()
        self.expected = set(self.robot_of)
        # here, so a trainer without data (a wrong path, a video source alone) stops the start
        self.initial = initial_data(self.topo, self.params, self.name)
        self.classes = self.initial.classes
        if isinstance(self.params.fine_tune, int):  # fail at the start, not after the bootstrap
            blocks = len(perception.build(self.params.arch, len(self.classes)).blocks())
            if self.params.fine_tune > blocks:
                raise ValueError(
                    f"fine_tune: {self.params.arch} has {blocks} backbone blocks, "
                    f"cannot fine-tune the last {self.params.fine_tune}"
                )
        self.weights = self.params.weights
        if self.weights is not None:
            self.weights = self.topo.path_of(self.weights)
            if not self.weights.is_file():
                raise ValueError(f"weights: {self.weights} does not exist")

    def teardown(self) -> None:
        self.dataset.close()
        self.registry.close()

    def tick(self) -> None:
        if self.model is None:
            self._bootstrap()
        r = self.through_round + 1
        self._train_if_complete(r)  # one held while the disk was low
        if self.through_round >= r or self.disk_low:
            return
        since, began = self.waiting_since.get(r, (time.monotonic(), ""))
        if time.monotonic() - since > self.rounds.deadline_s:
            labelled = self.labelled.get(r, set())
            self.log.warning(
                "round %d: %s missed the deadline (%.0f s after %s): training with %d of %d "
                "caches; theirs join the dataset when they come",
                r,
                ", ".join(f"{self.robot_of[c]} ({c})" for c in sorted(self.expected - labelled)),
                self.rounds.deadline_s,
                began,
                len(labelled),
                len(self.expected),
            )
            self._train_round(r)

    def _bootstrap(self) -> None:
        import torch

        from harvestnet import perception

        data, self.initial = self.initial, None
        if self.dataset.count() == 0:
            self.dataset.bootstrap(*data.bootstrap, groups=data.bootstrap_tracks)
        if self.dataset.count("test") == 0:
            self.dataset.add_test_set(*data.test)
        size = perception.ARCHITECTURES[self.params.arch].INPUT_SIZE
        self.test = self.dataset.arrays("test", size=size)[:2]
        latest = self.registry.latest()
        if latest is not None:  # a restarted trainer resumes from its registry
            self.version, payload, meta = latest
            model, _ = perception.model_from_bytes(payload)
            self.model = model.to(self.device)
            self.through_round = meta["through_round"]
            self.log.info(
                "resumed model v%d (through round %d) from %s",
                self.version,
                self.through_round,
                describe(self.registry.where),
            )
            self._publish(payload, meta["dataset_version"], meta["metrics"])
            return
        self.log.info("pre-training f^0 on D^0: %d items", self.dataset.count(["train", "val"]))
        torch.manual_seed(self.params.seed)  # build() initialises weights from torch's global RNG
        weights = self.weights
        model = perception.load_model(self.params.arch, len(self.classes), weights)
        model.to(self.device)
        self.log.info("training on %s", self.device)
        if weights is not None:
            self.log.info("%s: backbone from %s", self.params.arch, weights.name)
        if self._fit(model, self.params.epochs_bootstrap, self.params.lr, fine_tune="all"):
            self._release(model, through_round=-1)

    def on_labelled(self, msg: dict) -> None:
        r = msg["round"]
        if msg["sampler"] not in self.expected:
            return
        if r <= self.through_round or msg["sampler"] in self.labelled.get(r, ()):
            return  # replayed to a restarted trainer (or after a router outage): counted already
        self.labelled.setdefault(r, set()).add(msg["sampler"])
        self.harvest[r][msg["robot"]].update(
            labelled=msg["items"], new_items=msg["new_items"], targets_labelled=msg["targets"]
        )
        self.waiting_since.setdefault(r, (time.monotonic(), "its first cache"))
        if self.model is not None and r == self.through_round + 1:
            self._train_if_complete(r)

    def on_rounds(self, msg: dict) -> None:
        # A robot's frames of the round are over: its cache is on its way. A replay to a restarted
        # trainer starts the clock late, never early; the rounds taken are the one being waited
        # for and the next (a live robot runs one ahead while the trainer trains), so a forged
        # marker cannot start the clock of a round far ahead.
        r = msg["round"]
        if msg["event"] == "end" and self.through_round < r <= self.through_round + 2:
            self.waiting_since.setdefault(r, (time.monotonic(), "the round ended"))

    def _train_if_complete(self, r: int) -> None:
        # not while the disk is low: the model could not be stored (tick() tries again)
        ready = self.labelled.get(r, set()) >= self.expected
        if ready and not self.disk_low and not self.stopping:
            self._train_round(r)

    def _train_round(self, r: int) -> None:
        model = copy.deepcopy(self.model)
        if not self._fit(
            model, self.params.epochs, round_lr(self.params), fine_tune=self.params.fine_tune
        ):
            return
        self._release(model, through_round=r)
        self._train_if_complete(r + 1)

    def _fit(self, model, epochs: int, lr: float, fine_tune: perception.FineTune) -> bool:
        """Train in place; False when a stop arrived mid-training (the model is then discarded)."""

        def progress(p: dict) -> None:
            done = round(20 * p["epoch"] / epochs)
            self.state = f"training v{self.version + 1} epoch {p['epoch']}/{epochs}"
            # the bar at every quarter in the log (the console shows it), every epoch at DEBUG
            level = logging.INFO if p["epoch"] % max(1, epochs // 4) == 0 else logging.DEBUG
            self.log.log(
                level,
                "v%d [%s%s] epoch %d/%d: train loss %.4f, %s",
                self.version + 1,
                "#" * done,
                "." * (20 - done),
                p["epoch"],
                epochs,
                p["train_loss"],
                "no val split (no early stopping)"
                if p["val_loss"] is None
                else f"val loss {p['val_loss']:.4f}, val acc {p['val_acc']:.3f}",
            )
            if self.stopping:
                raise _Stopped

        started = time.monotonic()
        try:
            self.fit_report = fit(
                model,
                self.dataset,
                self.params,
                epochs=epochs,
                lr=lr,
                fine_tune=fine_tune,
                seed=training_seed(self.params, self.version + 1),
                progress=progress,
            )
        except _Stopped:
            return False
        self.fit_report["train_s"] = round(time.monotonic() - started, 3)
        self.fit_report["lr"] = lr
        return True

    def _release(self, model, through_round: int) -> None:
        from harvestnet import perception

        self.model, self.version, self.through_round = model, self.version + 1, through_round
        metrics = perception.evaluate(model, *self.test, target=self.params.targets)
        by_robot = self.harvest.pop(through_round, {})
        metrics.update(
            n_train=int(self.dataset.count("train")),
            train_s=self.fit_report["train_s"],
            epochs=self.fit_report["epochs_run"],
            **{
                k: sum(c[k] for c in by_robot.values())
                for k in ("labelled", "new_items", "targets_labelled")
            },
            robots={
                robot: dict(c) for robot, c in sorted(by_robot.items())
            },  # each robot's harvest
            caches_missing=sorted(self.expected - self.labelled.get(through_round, set()))
            if through_round >= 0
            else [],
        )
        data_version = self.dataset.version()
        meta = {
            "version": self.version,
            "through_round": through_round,
            "dataset_version": data_version,
            "classes": list(self.classes),
            "metrics": metrics,
        }
        payload = perception.model_to_bytes(
            model, self.params.arch, {"num_classes": len(self.classes)}, meta
        )
        self.registry.save(self.version, payload, meta)
        self.log.info(
            "model v%d (through round %d): %d epochs (best %d) at lr %g on %d items in %.1f s; test "
            "accuracy %.3f, target F1 %.3f",
            self.version,
            through_round,
            self.fit_report["epochs_run"],
            self.fit_report["best_epoch"],
            self.fit_report["lr"],
            metrics["n_train"],
            self.fit_report["train_s"],
            metrics["accuracy"],
            metrics["target_f1"],
        )
        self._publish(payload, data_version, metrics)

    def _publish(self, payload: bytes, data_version: int, metrics: dict) -> None:
        self.publish(
            "model",
            version=self.version,
            through_round=self.through_round,
            arch=self.params.arch,
            payload=payload,
            dataset_version=data_version,
            metrics=metrics,
        )
        self.publish(
            "metrics",
            model_version=self.version,
            through_round=self.through_round,
            dataset_version=data_version,
            values=metrics,
        )
        self.state = f"model v{self.version}"
