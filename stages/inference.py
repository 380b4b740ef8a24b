"""inference: y^t = [ŷ, conf, emb] = f^i(x^t) for every frame (Algorithm 1, line 7).

Frames are batched while more are queued; with batch_wait_ms > 0 a batch also waits that long
for more frames before it runs (throughput for a bounded latency), never longer. A new model
from the bus is decoded without executing code and swapped in at the round boundary: the first
frame of a later round switches to it.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
from pydantic import Field

from harvestnet.bus import schemas
from harvestnet.bus.session import Port
from harvestnet.images import decode_image
from harvestnet.model_spec import DEVICE_PATTERN, LocalModel
from harvestnet.stages.base import Buffer, MiB, NoParams, payload_bytes
from harvestnet.stages.rounds import (
    FEEDBACK_WAIT_S,
    RoundFollower,
    UntilFeedback,
    out_of_run,
)

# torch (through perception) is imported where the model runs: topology.load imports every stage
# kind, and a stage that runs no model starts without it (harvestnet/model_spec.py).


class Params(NoParams):
    model: LocalModel | None = None
    """A local model to run until the cloud's first one: `{weights: path, num_classes: N, arch:
    small_cnn | resnet20, format: state_dict | torchscript}`; needed when no `model` input is wired."""
    batch_max: int = Field(32, ge=1)
    """The most frames one forward pass takes."""
    # Measured (docs/benchmarks.md): 0 ms runs batch 1 behind a paced source; 2 ms doubles the robot
    # pipeline's frames/s (743 -> 1,489 on 2 cores) for at most 2 ms more latency.
    batch_wait_ms: float = Field(2.0, ge=0)
    """How long a batch may wait for more frames; 0: never."""
    threads: int = Field(1, ge=1)
    """torch intra-op threads: the robot shares its CPU with the other stages."""
    device: str = Field("auto", pattern=DEVICE_PATTERN)
    """Where the model runs: `auto` (a CUDA GPU, else Apple's MPS, else the CPU), `cpu`, `cuda`,
    `cuda:N` or `mps`; one that is not there stops the start."""


class Inference(RoundFollower):
    kind = "inference"
    WRITES = False  # nothing of its own on disk
    Params = Params
    INPUTS = {
        "frames": Port(schemas.FRAME, required=True, ring=256),
        "rounds": Port(schemas.ROUND, required=True),
        "model": Port(schemas.MODEL),
    }
    OUTPUTS = {
        "predictions": Port(schemas.PREDICTION),
        "rounds": Port(schemas.ROUND),
        "ready": Port(schemas.READY),
    }
    TICK_S = 0.05
    BUFFERS = {
        "early": Buffer(
            192 * MiB,
            "a restarted inference's frames that came before the cloud's model (at most "
            "10 s): the oldest is dropped, counted `dropped_waiting_for_feedback`",
        )
    }

    def setup(self) -> None:
        import torch

        from harvestnet import perception

        super().setup()
        torch.set_num_threads(self.params.threads)
        self.device = perception.pick_device(self.params.device)
        self.model = None
        self.version = -1
        self.pending = None  # (version, through_round, model) waiting for the round boundary
        self.round = None  # the round being processed
        self.batch: list[dict] = []
        self.undecodable: Counter = Counter()  # per round: frames whose image did not decode
        self.unpredicted: Counter = Counter()  # per round: frames that came before any model
        self.batch_due = 0.0  # when the batch being gathered must run
        local = self.params.model
        # a restarted inference: frames may come before the replay of the cloud's latest model
        self.early = UntilFeedback(
            self,
            self.restarts > 0 and local is None and "model" in self.spec.inputs,
            most=self.INPUTS["frames"].ring,
            max_bytes=self.buffer_bytes("early"),
            size_of=lambda msg: payload_bytes(msg["image"]),
        )
        if local is None and "model" not in self.spec.inputs:
            raise ValueError(
                f"stage {self.name}: no model: wire the `model` input or give params.model"
            )
        if local is not None:
            path = self.topo.path_of(local.weights)
            self.model = perception.load_model(
                local.arch,
                local.num_classes,
                path,
                local.format,
                head="load",
                input_size=local.input_size,
            ).to(self.device)
            # version -1: any model from the cloud replaces it
            self.state = f"local model {path.name}"
            self.log.info(
                "running the local model %s (%s) until the cloud sends one", path, local.format
            )
        self.log.info("models run on %s", self.device)

    def on_model(self, msg: dict) -> None:
        from harvestnet import perception

        if problem := out_of_run("model", msg, self.rounds.count):
            self.count_dropped("model_out_of_run", "refused: %s", problem)
            return
        if msg["version"] <= max(self.version, self.pending[0] if self.pending else -1):
            return  # a late-joiner replay of what we already hold
        try:
            model, _meta = perception.model_from_bytes(msg["payload"])
        except ValueError as exc:
            self.counters["rejected_models"] += 1
            self.log.error("rejected model v%d: %s", msg["version"], exc)
            return
        self.pending = (msg["version"], msg["through_round"], model.to(self.device))
        self.log.info(
            "model v%d received (trained through round %d)", msg["version"], msg["through_round"]
        )
        if self.round is None or self.model is None:
            self._swap()
        self.publish(
            "ready", stage=self.name, through_round=msg["through_round"], version=msg["version"]
        )
        for frame in self.early.release():
            self.on_frames(frame)

    def _swap(self) -> None:
        self.version, _, self.model = self.pending
        self.pending = None
        self.state = f"model v{self.version}"

    def on_frames(self, msg: dict) -> None:
        self._no_model_in_time()
        if self.model is None and self.early.hold(msg):
            return
        self.saw(msg["round"])
        if self.round is not None and msg["round"] != self.round:
            self._flush()
        if msg["round"] != self.round and self.pending is not None:
            self._swap()  # the round boundary: Algorithm 1 runs f^{i} for all of round i
        self.round = msg["round"]
        if self.model is None:  # held past FEEDBACK_WAIT_S, or the source went on at its deadline
            self.counters["no_model"] += 1
            self.unpredicted[msg["round"]] += 1
            self.handled(msg["round"])  # not missing: the marker counts it lost
            return
        if not self.batch:
            self.batch_due = time.monotonic() + self.params.batch_wait_ms / 1000
            self.tick_by(self.batch_due)
        self.batch.append(msg)
        if len(self.batch) >= self.params.batch_max or (
            self.inbox.pending() == 0 and time.monotonic() >= self.batch_due
        ):
            self._flush()

    def _flush(self) -> None:
        from harvestnet import perception

        if not self.batch:
            return
        batch, self.batch = self.batch, []
        # each frame decoded straight to the model's input size: a batch of 720p frames never sits
        # in memory at full size
        size = self.model.input_size
        c0 = time.process_time()
        images, frames = [], []
        for m in batch:
            try:
                images.append(decode_image(m["image"], m["format"], tuple(m["shape"]), size))
                frames.append(m)
            except (ValueError, TypeError) as exc:  # one bad image: dropped, its batch goes on
                self._undecodable(m, exc)
        if not frames:
            self.handled(batch[0]["round"], len(batch))
            return
        c1 = time.process_time()
        labels, conf, emb = perception.predict(self.model, np.stack(images))
        # CPU of the decode and of the model, apart: what the rest of the stage costs is the difference
        self.counters["decode_cpu_us"] += round((c1 - c0) * 1e6)
        self.counters["model_cpu_us"] += round((time.process_time() - c1) * 1e6)
        conf, emb = conf.astype(np.float32, copy=False), emb.astype(np.float32, copy=False)
        with self.batched():  # the batch's predictions in one put
            for m, label, c, e in zip(frames, labels.tolist(), conf, emb):
                self.publish(
                    "predictions",
                    robot=m["robot"],
                    round=m["round"],
                    seq=m["seq"],
                    frame_id=m["frame_id"],
                    label=label,
                    conf=c.tobytes(),
                    embedding=e.tobytes(),
                    model_version=self.version,
                    truth=m["truth"],
                )
            self.counters["batches"] += 1
            # a batch is one round's frames: on_frames flushes it when a later round's comes
            self.handled(batch[0]["round"], len(batch))

    def _undecodable(self, frame: dict, exc: Exception) -> None:
        """Counted per round: the round's end marker promises no prediction for it, and says it is
        lost (the sampler waits for none)."""
        self.undecodable[frame["round"]] += 1
        self.count_dropped(
            "undecodable", "frame %s: its image does not decode (%s)", frame["frame_id"], exc
        )

    def _no_model_in_time(self) -> None:
        if self.early.expired():
            self.log.warning(
                "no model from the cloud within %.0f s of the start: the frames that came first "
                "are not predicted",
                FEEDBACK_WAIT_S,
            )
            for frame in self.early.release():
                self.on_frames(frame)

    def tick(self) -> None:
        self._no_model_in_time()
        if self.batch and time.monotonic() >= self.batch_due:
            self._flush()
        super().tick()

    def busy(self) -> bool:
        return bool(self.batch)

    def close_round(self, r: int, robot: str, missing: int) -> None:
        # frames handled before the restart count as missing to this start
        if missing and self.restarts:
            self.log.info(
                "round %d: closed; %d of its frames not seen since the restart (handled before it, or "
                "lost with the stage)",
                r,
                missing,
            )
        elif missing:
            self.log.warning("round %d: %d frames never arrived (latest-wins link)", r, missing)
        if self.unpredicted[r]:
            self.log.warning(
                "round %d: %d frames came before any model and were not predicted",
                r,
                self.unpredicted[r],
            )
        bad = self.undecodable.pop(r, 0) + self.unpredicted.pop(r, 0)
        self.publish(
            "rounds",
            robot=robot,
            round=r,
            event="end",
            frames=self.closer.handled[r] - bad,  # the predictions sent
            model_version=self.version,
            lost=missing + bad,
        )
