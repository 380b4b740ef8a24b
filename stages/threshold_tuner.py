"""threshold_tuner: θ^{i+1} <- AdaptThresh(D^{i+1}, f^{i+1}) (Algorithm 1, line 15; paper eq. 3).

For every new model it scores the dataset's validation split (data the model was not fitted on)
and fits a decision boundary between target and non-target scores; the boundary is the new θ,
published with its version and how well it separates (ROC AUC). Scores are conf[target], or the
median squared embedding distance to a few target images (then θ is ρ, and the target images'
embeddings under the new model travel with it: every model has its own embedding space).

Restart: θ v(k+1) answers model v k, and a sampler ignores a version it already holds. A tuner
restarted, or started on another host, is handed model v k again (state replay), but refitting it
would put a second θ under v(k+1) (the dataset may have grown since), which a sampler that starts
later would take. So each θ is recorded in the cloud's database before it is published
(storage/thresholds.py), and a model answered before is answered with that θ again.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from harvestnet import adapt, policies
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.stages.base import NoParams, Stage
from harvestnet.stages.rounds import out_of_run
from harvestnet.storage.database import describe
from harvestnet.storage.dataset import Dataset
from harvestnet.storage.thresholds import ThresholdBook

# torch (through perception) is imported where a model runs: topology.load imports every stage
# kind, and a stage that runs no model starts without it (harvestnet/model_spec.py).


class Params(NoParams):
    method: Literal["logistic", "svm"] = "logistic"
    """AdaptThresh's fit on the validation scores: a logistic regression or a linear SVM."""
    score: Literal["confidence", "distance"] = "confidence"
    """θ on conf[target], or ρ on the median squared embedding distance to target images."""
    references: int = Field(5, ge=1)
    """Distance: how many target images the robot compares with (their embeddings ride with θ)."""
    class_weight: Literal["balanced", "none"] = "balanced"
    """`balanced`: unbalanced fits put θ too high on rare targets."""
    targets: list[int] = Field(default_factory=lambda: [3], min_length=1)
    """The target class indices, as the sampler's."""
    threshold: float = Field(0.5, ge=0, le=1)
    """θ kept while a fit is impossible."""
    min_per_class: int = Field(3, ge=1)
    """Fewer validation targets than this: fit on train and validation together."""
    robots: list[str] | None = Field(None, min_length=1)
    """A θ of their own for these robots, fitted on what they harvested and D^0; null: the whole
    fleet's."""
    threads: int = Field(1, ge=1)
    """torch intra-op threads: the tuner scores the validation set with each new model."""


class ThresholdTuner(Stage):
    kind = "threshold_tuner"
    Params = Params
    INPUTS = {"model": Port(schemas.MODEL, required=True)}
    OUTPUTS = {"params": Port(schemas.PARAMS)}

    @classmethod
    def check(cls, topo, spec) -> None:
        topo.check_same_targets(spec, "model", "trainer")  # the model scored for its targets

    def setup(self) -> None:
        import torch

        torch.set_num_threads(self.params.threads)
        self.dataset = Dataset(self.topo.cloud_database)
        self.book = ThresholdBook(self.topo.cloud_database, self.name)
        self.threshold = self.params.threshold
        self.model_version = -1
        self.reference_ids: list[str] = []  # distance: the target images the robot compares with
        latest = self.book.latest()
        if latest is not None:  # the fallback θ and the references go on from its last answer
            params, self.reference_ids = latest
            self.threshold = params["threshold"]

    def teardown(self) -> None:
        self.dataset.close()
        self.book.close()

    def on_model(self, msg: dict) -> None:
        from harvestnet import perception

        if problem := out_of_run("model", msg, self.rounds.count):
            self.count_dropped("model_out_of_run", "refused: %s", problem)
            return
        if msg["version"] <= self.model_version:
            return
        recorded = self.book.answer(msg["version"])
        if recorded is not None:
            self._answer_again(*recorded)
            return
        try:
            model, _ = perception.model_from_bytes(msg["payload"])
        except ValueError as exc:
            self.counters["rejected_models"] += 1
            self.log.error("rejected model v%d: %s", msg["version"], exc)
            return
        self.model_version = msg["version"]
        images, labels, split = self._fit_data(model.input_size)
        _, conf, embeddings = perception.predict(model, images)
        references = None
        if self.params.score == "distance":
            references = self._references(model)
            if references is None:
                self.log.warning(
                    "model v%d: no target images in the dataset to take references from",
                    msg["version"],
                )
                return
            scores = policies.median_sq_distances(embeddings, references)
        else:
            scores = conf[:, self.params.targets].max(axis=1)
        is_target = np.isin(labels, self.params.targets)
        fit = adapt.adapt_threshold(
            scores,
            is_target,
            method=self.params.method,
            class_weight=None if self.params.class_weight == "none" else "balanced",
            direction="below" if references is not None else "above",
            previous=self.threshold,
        )
        self.threshold = fit.threshold
        report = {
            "on": split,
            "auc": fit.auc,
            "n_pos": fit.n_pos,
            "n_neg": fit.n_neg,
            "coef": fit.coef,
            "intercept": fit.intercept,
            "fallback": fit.fallback,
        }
        params = dict(
            version=self.model_version + 1,
            through_round=msg["through_round"],
            model_version=self.model_version,
            targets=self.params.targets,
            threshold=fit.threshold,
            method=self.params.method,
            fit=report,
            score=self.params.score,
            references=None if references is None else [r.tobytes() for r in references],
        )
        # recorded first: a restart then answers with this θ
        if not self.book.record(params, self.reference_ids):
            self._answer_again(*self.book.answer(self.model_version))
            return
        self.publish("params", **params)
        auc = f"{fit.auc:.3f}" if fit.auc is not None else "n/a"
        self.log.info(
            "θ v%d = %.4f for model v%d (fitted on %s: %d targets, %d others, AUC %s%s)",
            self.model_version + 1,
            fit.threshold,
            self.model_version,
            split,
            fit.n_pos,
            fit.n_neg,
            auc,
            f"; kept the previous θ: {fit.fallback}" if fit.fallback else "",
        )
        self.state = f"θ v{self.model_version + 1}={fit.threshold:.3f}"

    def _answer_again(self, params: dict, reference_ids: list[str]) -> None:
        self.model_version, self.threshold = params["model_version"], params["threshold"]
        self.reference_ids = reference_ids
        self.publish("params", **params)
        self.log.warning(
            "model v%d answered before: published θ v%d = %.4f again, as recorded in %s",
            params["model_version"],
            params["version"],
            params["threshold"],
            describe(self.topo.cloud_database),
        )
        self.state = f"θ v{params['version']}={params['threshold']:.3f}"

    def _references(self, model) -> np.ndarray | None:
        """The embeddings of a few training targets. The first draw (the lowest content hashes) is
        kept while those items stay, so the robot compares with the same images under every model."""
        from harvestnet import perception

        images, labels, ids = self.dataset.arrays("train", size=model.input_size)
        targets = {ids[i]: i for i, label in enumerate(labels) if label in self.params.targets}
        self.reference_ids = [i for i in self.reference_ids if i in targets]
        for item_id in sorted(targets):
            if len(self.reference_ids) >= self.params.references:
                break
            if item_id not in self.reference_ids:
                self.reference_ids.append(item_id)
        if not self.reference_ids:
            return None
        _, _, embeddings = perception.predict(
            model, images[[targets[i] for i in self.reference_ids]]
        )
        return embeddings.astype(np.float32)

    def _fit_data(self, size):
        """The validation split, unless it holds too few targets to draw a boundary through; each
        image at `size` (the model's input)."""
        robots = self.params.robots
        images, labels, _ = self.dataset.arrays("val", robots=robots, size=size)
        if np.isin(labels, self.params.targets).sum() >= self.params.min_per_class:
            return images, labels, "val"
        images, labels, _ = self.dataset.arrays(["train", "val"], robots=robots, size=size)
        return images, labels, "train+val"
