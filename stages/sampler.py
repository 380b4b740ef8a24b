"""sampler: a^t = π_sample(x^t, y^t, targets, θ^i); cache x^t iff a^t = 1, within N_cache (Algorithm 1, line 8).

θ^i comes from the cloud (the threshold tuner) and, like the model, changes only at a round
boundary. Every decision records the threshold and the version it used.
"""
from __future__ import annotations

from collections import Counter
from typing import Literal

import numpy as np
from pydantic import Field

from harvestnet import policies
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.stages.base import NoParams
from harvestnet.stages.rounds import RoundFollower


class Params(NoParams):
    policy: Literal["threshold"] = "threshold"  # the other policies: see the robot-side issue
    targets: list[int] = Field(default_factory=lambda: [3], min_length=1)
    cache_size: int = Field(40, ge=0)  # N_cache: frames cached per round
    threshold: float = Field(0.5, ge=0, le=1)  # θ^0 until the tuner publishes one


class Sampler(RoundFollower):
    kind = "sampler"
    Params = Params
    INPUTS = {
        "predictions": Port(schemas.PREDICTION, required=True),
        "rounds": Port(schemas.ROUND, required=True),
        "params": Port(schemas.PARAMS, qos="state"),
    }
    OUTPUTS = {"decisions": Port(schemas.DECISION), "rounds": Port(schemas.ROUND),
               "ready": Port(schemas.READY, qos="state")}

    def setup(self) -> None:
        super().setup()
        self.threshold, self.version = self.params.threshold, 0
        self.pending: dict | None = None
        self.round: int | None = None
        self.budget = policies.RoundBudget(self.params.cache_size)
        self.cached: Counter = Counter()  # per round
        self.in_force: dict[int, dict] = {}  # per round: θ, its version, the model version

    def on_params(self, msg: dict) -> None:
        if sorted(msg["targets"]) != sorted(self.params.targets):
            self.counters["params_for_other_targets"] += 1
            return
        if msg["version"] <= max(self.version, self.pending["version"] if self.pending else 0):
            return
        self.pending = msg
        self.log.info("θ v%d = %.4f received (fitted through round %d)", msg["version"], msg["threshold"],
                      msg["through_round"])
        if self.round is None:
            self._apply()
        self.publish("ready", stage=self.name, through_round=msg["through_round"], version=msg["version"])

    def _apply(self) -> None:
        self.threshold, self.version = float(self.pending["threshold"]), self.pending["version"]
        self.pending = None
        self.state = f"θ v{self.version}={self.threshold:.3f}"

    def on_predictions(self, msg: dict) -> None:
        if msg["round"] != self.round:
            if self.pending is not None:
                self._apply()  # the round boundary
            self.round = msg["round"]
            self.budget = policies.RoundBudget(self.params.cache_size)
            self.in_force[self.round] = {"threshold": self.threshold, "params_version": self.version,
                                         "model_version": msg["model_version"]}
        conf = np.frombuffer(msg["conf"], dtype=np.float32)
        score = policies.target_score(conf, self.params.targets)
        cached = policies.confidence_threshold(score, self.threshold) and self.budget.take()
        self.publish("decisions", robot=msg["robot"], sampler=self.name, round=msg["round"], seq=msg["seq"],
                     frame_id=msg["frame_id"], cached=cached, score=score, threshold=self.threshold,
                     params_version=self.version, model_version=msg["model_version"], policy=self.params.policy,
                     label=msg["label"], conf=msg["conf"], evicts=None)
        self.counters["cached" if cached else "skipped"] += 1
        self.cached[msg["round"]] += cached
        self.closer.count(msg["round"])
        self.close_due()

    def close_round(self, r: int, robot: str, missing: int) -> None:
        used = self.in_force.pop(r, {"threshold": self.threshold, "params_version": self.version, "model_version": -1})
        self.publish("rounds", robot=robot, round=r, event="end", frames=self.closer.handled[r],
                     info={"cached": self.cached[r], "lost": missing, **used})
        self.log.info("round %d: %d frames seen, %d cached (θ v%d = %.3f)", r, self.closer.handled[r],
                      self.cached.pop(r, 0), used["params_version"], used["threshold"])
