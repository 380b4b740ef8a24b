"""sampler: a^t = π_sample(x^t, y^t, targets, θ^i); cache x^t iff a^t = 1, within N_cache (Algorithm 1, line 8).

θ^i (and, for the distance score, the target images' embeddings under the current model) comes
from the cloud's threshold tuner and, like the model, changes only at a round boundary. Every
decision records its score, the threshold and the versions it used; a priority-queue or random
policy's decision names the earlier frame it evicts, so the cache writer drops that one.

Restart: before each decision goes out the sampler notes it in `<storage>/robots/<host>/<stage>.round`
(a restart note, stages/notes.py: a head of round and frames decided, rewritten after each
decision, and one record per cached decision: what the policy takes back — frame id, score, the
frame it evicted — and the decision as sent), so a restart within the run goes on with the round's
budget, queue or reservoir instead of starting them afresh, which would cache past N_cache. One
write a frame, two for a cached one. The restart then sends the round's cached decisions again
(`resent`): one the kill caught between its note and its send reaches the cache writer after all.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from pydantic import Field, model_validator

from harvestnet import policies
from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.stages.base import NoParams
from harvestnet.stages.notes import RestartNote
from harvestnet.stages.rounds import FEEDBACK_WAIT_S, RoundFollower, UntilFeedback, out_of_run
from harvestnet.storage.layout import round_notes_path


class Params(NoParams):
    # Their meanings are the registry's own (harvestnet/policies.py), so a new one documents itself.
    policy: policies.PolicyName = Field(
        "threshold", description=policies.choices(policies.POLICIES)
    )
    score: policies.ScoreName = Field("confidence", description=policies.choices(policies.SCORES))
    targets: list[int] = Field(default_factory=lambda: [3], min_length=1)
    """The target class indices."""
    cache_size: int = Field(40, ge=0)
    """N_cache: frames cached per round."""
    threshold: float = 0.5
    """θ (ρ for distances) until the tuner publishes one."""
    fill: bool = Field(False, description=policies.Threshold.variants[("fill",)].description)
    diverse: bool = Field(False, description=policies.Threshold.variants[("diverse",)].description)
    explore: float = Field(
        0.0, ge=0.0, lt=1.0, description=policies.Threshold.variants[("explore",)].description
    )
    seed: int = 0
    """Random and non-adaptive draws, per round, so a rerun decides alike."""

    @model_validator(mode="after")
    def _confidence_in_unit_interval(self):
        if self.score != "distance" and not 0 <= self.threshold <= 1:
            raise ValueError(
                f"threshold must be in [0, 1] for the {self.score} score, got {self.threshold}"
            )
        _ = self.policy_class  # refuses an option it lacks
        return self

    @property
    def policy_class(self) -> type[policies.Policy]:
        return policies.policy_class(self.policy, self.fill, self.diverse, self.explore)


class Sampler(RoundFollower):
    kind = "sampler"
    Params = Params
    INPUTS = {
        "predictions": Port(schemas.PREDICTION, required=True),
        "rounds": Port(schemas.ROUND, required=True),
        "params": Port(schemas.PARAMS),
    }
    OUTPUTS = {
        "decisions": Port(schemas.DECISION),
        "rounds": Port(schemas.ROUND),
        "ready": Port(schemas.READY),
    }

    @classmethod
    def check(cls, topo, spec) -> None:
        topo.check_same_targets(spec, "params", "threshold_tuner")  # θ fitted for its targets

    def setup(self) -> None:
        super().setup()
        self.threshold, self.version, self.references = self.params.threshold, 0, None
        self.pending: dict | None = None
        self.round: int | None = None
        self.policy: policies.Policy | None = None
        self.history = policies.RecentScores()
        self.decided: Counter = Counter()  # per round: decisions that cached (before evictions)
        self.evicted: Counter = Counter()  # per round: cached frames those decisions displaced
        self.in_force: dict[int, dict] = {}  # per round: θ, its version, the model version
        # Started by the launcher (a run id): note each decision, and go on with the round noted by this
        # run's previous start, if any.
        self.notes = None
        # (round, frames decided, cached decisions)
        self.resumed: tuple[int, int, list] | None = None
        if self.run_id is not None:
            self.notes = RestartNote(
                round_notes_path(self.storage, self.host, self.name), self.run_id, head=(int, int)
            )
            noted = self.notes.read()  # (round, frames decided), cached decisions
            if noted is not None:
                self.resumed = (*noted[0], noted[1])
        self.unsent: tuple[int, list[dict]] | None = None  # (round, its decisions to send again)
        if self.resumed is not None:
            r, seen, cached = self.resumed
            self.unsent = (r, [decision for _, decision in cached])
            self.closer.count(r, seen)  # the frames the previous start decided: not missing
            self.saw(r)  # this start's first round: replayed markers of rounds before it are over
            self.decided[r] = len(cached)
            self.evicted[r] = sum(noted[2] is not None for noted, _ in cached)
            self.log.warning(
                "restarted: round %d goes on after %d frames decided, %d cached (%d evicted)",
                r,
                seen,
                self.decided[r],
                self.evicted[r],
            )
        # a restarted sampler: predictions may come before the replay of the tuner's latest θ
        self.early = UntilFeedback(
            self, self.restarts > 0 and "params" in self.spec.inputs and self.uses_cloud_params
        )

    @property
    def uses_cloud_params(self) -> bool:
        """Whether θ or the references from the tuner enter this sampler's decisions."""
        return self.params.policy_class.uses_cloud_params(self.params.score)

    def on_params(self, msg: dict) -> None:
        if (
            sorted(msg["targets"]) != sorted(self.params.targets)
            or msg["score"] != self.params.score
        ):
            self.counters["params_for_other_samplers"] += 1
            if not self.uses_cloud_params:  # still tell the source this round's feedback is in
                self.publish(
                    "ready",
                    stage=self.name,
                    through_round=msg["through_round"],
                    version=msg["version"],
                )
            return
        if self.params.score == "distance" and not msg["references"]:
            self.counters["params_without_references"] += 1
            return
        if problem := out_of_run("θ", msg, self.rounds.count):
            self.count_dropped("params_out_of_run", "refused: %s", problem)
            return
        if not policies.SCORES[self.params.score].holds(msg["threshold"]):
            # a θ no score reaches (NaN, -5, 1e9) would cache all or nothing from now on
            self.count_dropped(
                "threshold_out_of_range",
                "θ v%d = %r is no %s threshold",
                msg["version"],
                msg["threshold"],
                self.params.score,
            )
            return
        if msg["version"] <= max(self.version, self.pending["version"] if self.pending else 0):
            return
        self.pending = msg
        self.log.info(
            "θ v%d = %.4f received (fitted through round %d)",
            msg["version"],
            msg["threshold"],
            msg["through_round"],
        )
        if self.round is None:
            self._apply()
        self.publish(
            "ready", stage=self.name, through_round=msg["through_round"], version=msg["version"]
        )
        for prediction in self.early.release():
            self.on_predictions(prediction)

    def _apply(self) -> None:
        msg, self.pending = self.pending, None
        self.threshold, self.version = float(msg["threshold"]), msg["version"]
        if msg["references"]:
            self.references = np.stack(
                [np.frombuffer(r, dtype=np.float32) for r in msg["references"]]
            )
        self.state = f"θ v{self.version}={self.threshold:.3f}"

    def _start_round(self, r: int, model_version: int) -> None:
        if self.pending is not None:
            self._apply()  # the round boundary
        self.round = r
        if self.params.score == "distance" and self.references is None:
            self.log.warning(
                "round %d: no reference embeddings from the tuner yet; caching nothing", r
            )
            self.policy = None
        else:
            self.policy = self.params.policy_class(
                self.params.score,
                self.params.targets,
                self.params.cache_size,
                self.threshold,
                np.random.default_rng([self.params.seed, r]),
                references=self.references,
                history=self.history,
                explore=self.params.explore,
            )
        resumed, self.resumed = self.resumed, None
        if resumed is not None and resumed[0] == r:
            if self.policy is not None:
                self.policy.resume(resumed[1], [noted for noted, _ in resumed[2]])
            self._resend(r)
        elif self.notes is not None:
            self.notes.reset(r, 0)
        self.in_force[r] = {
            "threshold": self.threshold,
            "params_version": self.version,
            "model_version": model_version,
        }

    def _resend(self, r: int) -> None:
        """Sends the resumed round's noted cached decisions again, marked `resent`, once: as it goes
        on, or as it closes. The killed process may have noted some it never sent; the cache writer
        takes only those it has not had. Without this, an eviction lost so kept its victim in the
        cache, and a later cached frame found the cache over N_cache."""
        if self.unsent is None or self.unsent[0] != r:
            return
        _, decisions = self.unsent
        self.unsent = None
        for decision in decisions:
            self.publish("decisions", **decision, resent=True)
        self.counters["resent"] += len(decisions)
        self.log.info("round %d: sent its %d noted cached decisions again", r, len(decisions))

    def on_predictions(self, msg: dict) -> None:
        self._no_params_in_time()
        if self.version == 0 and self.pending is None and self.early.hold(msg):
            return
        if msg["round"] != self.round:
            self._start_round(msg["round"], msg["model_version"])
        choice, embedding = self._decide(msg)
        decision = {
            "robot": msg["robot"],
            "sampler": self.name,
            "round": msg["round"],
            "seq": msg["seq"],
            "frame_id": msg["frame_id"],
            "cached": choice.cached,
            "score": choice.score,
            "threshold": self.threshold,
            "params_version": self.version,
            "model_version": msg["model_version"],
            "policy": self.params.policy,
            "label": msg["label"],
            "conf": msg["conf"],
            "evicts": choice.evicts,
        }
        if self.notes is not None:
            # noted before it goes out: a kill in between loses the message, not the budget it
            # spent, and a restart sends it again (_resend)
            if choice.cached:
                self.notes.append([self.policy.noted(msg["frame_id"], choice, embedding), decision])
            self.notes.head(msg["round"], self.closer.handled[msg["round"]] + 1)
        self.publish("decisions", **decision)
        self.counters["cached" if choice.cached else "skipped"] += 1
        self.counters["evicted"] += choice.evicts is not None
        self.decided[msg["round"]] += choice.cached
        self.evicted[msg["round"]] += choice.evicts is not None
        self.handled(msg["round"])

    def _decide(self, msg: dict) -> tuple[policies.Choice, np.ndarray | None]:
        """The policy's choice, and the embedding it was made on (None: the policy needs none)."""
        skip = policies.Choice(False, float("nan"))
        if self.policy is None:
            return skip, None
        conf = np.frombuffer(msg["conf"], dtype=np.float32)
        embedding = None
        if self.params.score == "distance" or self.policy.uses_embedding:
            embedding = np.frombuffer(msg["embedding"], dtype=np.float32)
            # a model the references, or the round's earlier embeddings, were not made with
            if len(embedding) == 0 or len(embedding) != self.policy.embedding_size(embedding):
                self.count_dropped(
                    "embedding_size_mismatch",
                    "a prediction's embedding has %d values, the round's %d: not cached",
                    len(embedding),
                    self.policy.embedding_size(embedding),
                )
                return skip, None
        return self.policy.decide(msg["frame_id"], conf, embedding, msg["truth"]), embedding

    def close_round(self, r: int, robot: str, missing: int) -> None:
        self._resend(r)  # a resumed round that ended while this sampler was down: before its marker
        used = self.in_force.pop(
            r, {"threshold": self.threshold, "params_version": self.version, "model_version": -1}
        )
        decided = self.decided.pop(r, 0)
        kept = decided - self.evicted.pop(r, 0)
        # cached: what the round's cache holds; decided: cached decisions, evicted ones included —
        # the writes the cache writer waits for.
        self.publish(
            "rounds",
            robot=robot,
            round=r,
            event="end",
            frames=self.closer.handled[r],
            cached=kept,
            decided=decided,
            lost=missing,
            **used,
        )
        self.log.info(
            "round %d: %d frames seen, %d cached (%d evicted; θ v%d = %.3f)",
            r,
            self.closer.handled[r],
            kept,
            decided - kept,
            used["params_version"],
            used["threshold"],
        )

    def _no_params_in_time(self) -> None:
        if self.early.expired():
            self.log.warning(
                "no θ from the tuner within %.0f s of the start: deciding with the topology's θ = %.3f",
                FEEDBACK_WAIT_S,
                self.threshold,
            )
            for prediction in self.early.release():
                self.on_predictions(prediction)

    def tick(self) -> None:
        self._no_params_in_time()
        super().tick()

    def teardown(self) -> None:
        if self.notes is not None:
            self.notes.close()
