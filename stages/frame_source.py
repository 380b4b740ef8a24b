"""frame_source: emits round i's frames, then an end-of-round marker (DESIGN §5 step 1).

Frames come from a source (harvestnet.sources: the built-in scenario, a class-per-folder tree, video
files, a camera, an MCAP recording); ground truth, where the source has it, rides with the frame.
In lockstep mode it starts round i+1 only when every stage listed in `ready` holds the model and
threshold fitted after round i (Algorithm 1: the robot runs f^{i+1}, θ^{i+1} in round i+1).
"""
from __future__ import annotations

import time
from typing import Literal

from pydantic import Field, field_validator

from harvestnet import sources
from harvestnet.initial_data import builtin_scenario
from harvestnet.bus import keys, schemas
from harvestnet.bus.session import Port
from harvestnet.images import encode_image
from harvestnet.stages.base import NoParams, Stage


class Params(NoParams):
    source: sources.SourceSpec = sources.BuiltinSpec()
    seed: int = 0
    prevalence: list[float] | None = None  # built-in scenario: target share per round (None: its schedule)
    drift: float = Field(0.2, ge=0)  # built-in scenario: how far the target's look moves per round
    encoding: Literal["png", "jpeg", "raw"] = "png"
    # 0: as fast as the pipeline takes (paced by `progress`); "native": the source's own rate
    # (a video's fps); a number: that many frames per second.
    fps: float | Literal["native"] = 0.0
    window: int = Field(32, ge=1)  # frames in flight when paced by `progress`

    @field_validator("fps")
    @classmethod
    def _non_negative(cls, v):
        if v != "native" and v < 0:
            raise ValueError(f"fps must be >= 0 or 'native', got {v}")
        return v


class FrameSource(Stage):
    kind = "frame_source"
    Params = Params
    INPUTS = {
        "ready": Port(schemas.READY, qos="state", many=True),
        "progress": Port(schemas.PREDICTION),  # the consumer's output: frames it has taken
    }
    OUTPUTS = {"frames": Port(schemas.FRAME, qos="frames"), "rounds": Port(schemas.ROUND)}
    TICK_S = 0.01
    STALL_S = 2.0  # no progress for this long with a full window: assume frames were dropped

    def output_qos(self, port: str) -> str:
        # A paced source (a replay) must not lose frames: its window already bounds what is queued,
        # so it blocks instead of dropping. A camera (fps > 0, live) keeps latest-wins.
        if port == "frames" and "progress" in self.spec.inputs and self.params.fps == 0:
            return "stream"
        return super().output_qos(port)

    def setup(self) -> None:
        self.source = sources.open_source(self.params.source, frames_per_round=self.rounds.frames_per_round,
                                          rounds=self.rounds.count, seed=self.params.seed,
                                          builtin=builtin_scenario(self.topo), base_dir=self.topo.path.parent)
        self.n_rounds = self.rounds.count
        if self.source.rounds() is not None and self.source.rounds() < self.n_rounds:
            self.log.warning("the source holds %d rounds, the topology asks for %d: running %d",
                             self.source.rounds(), self.n_rounds, self.source.rounds())
            self.n_rounds = self.source.rounds()
        fps = self.source.fps if self.params.fps == "native" else self.params.fps
        if fps is None:
            raise ValueError(f"fps: native, but the {self.params.source.kind} source has no rate of its own")
        self.interval = 1.0 / fps if fps else 0.0
        self.ready: dict[str, int] = {}  # stage -> the last round whose feedback it holds
        self.round = 0
        self.frames = None  # iterator over the current round's frames
        self.seq = 0
        self.sent = self.taken = 0
        self.last_taken_at = time.monotonic()
        self.waiting_since = time.monotonic()
        self.paced = "progress" in self.spec.inputs
        self.next_frame_at = 0.0
        self.done = False
        self.alive: set[str] = set()  # stages whose liveliness token is on the bus
        self._tokens = self.session.liveliness().declare_subscriber(
            keys.pipeline_wildcard(self.topo.pipeline, keys.ALIVE), self._on_token, history=True)

    def _on_token(self, sample) -> None:  # a Zenoh thread: set operations only
        stage = keys.parse(str(sample.key_expr))[2]
        if str(sample.kind).endswith("PUT"):
            self.alive.add(stage)
        else:
            self.alive.discard(stage)

    def teardown(self) -> None:
        self._tokens.undeclare()
        self.source.close()

    def on_ready(self, msg: dict) -> None:
        self.ready[msg["stage"]] = max(msg["through_round"], self.ready.get(msg["stage"], -2))
        self._pump()

    def on_progress(self, msg: dict) -> None:
        self.taken += 1
        self.last_taken_at = time.monotonic()
        self._pump()

    def tick(self) -> None:
        self._pump()

    def _feedback_in(self) -> bool:
        if self.rounds.mode == "live":
            return True
        expected = {keys.parse(k)[2] for k in self.spec.inputs.get("ready", [])}
        behind = [s for s in sorted(expected) if self.ready.get(s, -2) < self.round - 1]
        if self.round == 0:  # lockstep: nothing of round 0 may pass a stage that is not up yet
            behind += sorted(set(self.topo.stages) - self.alive - {self.name})
        if not behind:
            return True
        if time.monotonic() - self.waiting_since > self.rounds.deadline_s:
            self.log.warning("round %d starts without feedback from %s: deadline %.0f s passed",
                             self.round, ", ".join(behind), self.rounds.deadline_s)
            return True
        return False

    def _pump(self) -> None:
        if self.done:
            return
        if self.frames is None:
            if not self._feedback_in():
                return
            self.frames = self.source.round_frames(self.round)
            self.seq = 0
            self.state = f"round {self.round}"
            self.publish("rounds", robot=self.host, round=self.round, event="start", frames=0, info={})
            self.log.info("round %d: start", self.round)
        while True:
            if not self._may_send():
                return  # paced: the rest of the round goes out as the pipeline takes it
            frame = next(self.frames, None)
            if frame is None:
                break
            self.publish("frames", robot=self.host, round=self.round, seq=self.seq,
                         frame_id=f"{self.host}-r{self.round}-{self.seq:06d}", t_ns=time.time_ns(),
                         image=encode_image(frame.image, self.params.encoding), format=self.params.encoding,
                         shape=list(frame.image.shape), truth=frame.truth)
            self.seq += 1
            self.sent += 1
            self.counters["frames"] += 1
        self.publish("rounds", robot=self.host, round=self.round, event="end", frames=self.seq, info={})
        self.log.info("round %d: end after %d frames", self.round, self.seq)
        self.frames = None
        self.round += 1
        self.waiting_since = time.monotonic()
        if self.round == self.n_rounds:
            self.publish("rounds", robot=self.host, round=self.round - 1, event="done", frames=0, info={})
            self.state = "done"
            self.done = True

    def _may_send(self) -> bool:
        now = time.monotonic()
        if self.interval and now < self.next_frame_at:
            return False
        if self.paced and self.sent - self.taken >= self.params.window:
            if now - self.last_taken_at < self.STALL_S:
                return False
            self.counters["stalls"] += 1  # frames were lost downstream; don't wait for them forever
            self.taken = self.sent
            self.last_taken_at = now
        if self.interval:  # the slot is spent only when a frame may go
            self.next_frame_at = max(now, self.next_frame_at) + self.interval
        return True
