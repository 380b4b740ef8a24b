"""frame_source: emits round i's frames, then an end-of-round marker (DESIGN §5 step 1).

Frames come from a source (harvestnet.sources: the built-in scenario, a class-per-folder tree, video
files, a camera, an MCAP recording, a ROS 2 bag or live topic); ground truth, where the source has
it, rides with the frame. In lockstep mode it starts round i+1 only when every stage listed in
`ready` holds the model and threshold fitted after round i (Algorithm 1: the robot runs f^{i+1}, θ^{i+1} in round i+1).

Restart: before each frame goes out the source notes its round and the next frame's seq in
`<storage>/robots/<host>/<stage>.progress` (a restart note, stages/notes.py), and after each end marker
the round that is next. Restarted by the launcher, it resumes there: mid-round it sends the rest of
the round (a replayed source skips what it sent; a camera sends what the round still lacks), so no
frame id goes out twice; a frame noted but not yet sent is lost and the followers count it missing.
A paced replay in lockstep also holds while a stage its frames pass through is off the bus (being
restarted), so only the frames in flight to it are lost.
"""

from __future__ import annotations

import time
from itertools import islice
from typing import Literal

from pydantic import Field, field_validator

from harvestnet import sources
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import MalformedMessage, decode
from harvestnet.bus.session import Port, subscribe
from harvestnet.images import encode_image
from harvestnet.initial_data import builtin_scenario
from harvestnet.sources.spec import resolve
from harvestnet.stages.base import NoParams, Stage
from harvestnet.stages.notes import RestartNote
from harvestnet.storage.layout import progress_path


class Params(NoParams):
    source: sources.SourceSpec = sources.BuiltinSpec()
    """Where frames come from: `{kind: builtin}`, `folder`, `video`, `camera`, `mcap`, `rosbag` or
    `ros2` (see Sources)."""
    seed: int = 0
    """The built-in scenario's and a folder source's draws: the same seed plays the same stream."""
    prevalence: list[float] | None = None
    """Built-in scenario: the target's share per round; null: its own schedule."""
    drift: float = Field(0.2, ge=0)
    """Built-in scenario: how far the target's look moves per round, up to 1."""
    encoding: Literal["png", "jpeg", "raw"] = "png"
    """How a frame's image travels: `jpeg` for camera-sized frames (a 1280x720 frame is ~150 KB at
    quality 90, 2.7 MB raw)."""
    jpeg_quality: int = Field(90, ge=1, le=100)
    """JPEG's quality, 1-100, when the encoding is jpeg."""
    fps: float | Literal["native"] = 0.0
    """0: as fast as `progress` allows; `native`: the source's own rate (a video's fps); a number:
    that many frames per second."""
    # Measured on the default topology (docs/benchmarks.md): 64 runs a round in 0.67 s, 32 in 1.05 s,
    # 128 no faster.
    window: int = Field(64, ge=1)
    """Frames in flight when paced by `progress`: at most what a killed stage loses."""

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
        "ready": Port(schemas.READY, many=True),
        "progress": Port(
            schemas.PROGRESS
        ),  # the last consumer's predictions or decisions: frames it has taken
    }
    OUTPUTS = {"frames": Port(schemas.FRAME), "rounds": Port(schemas.ROUND)}
    TICK_S = 0.01
    STALL_S = 2.0  # no progress for this long with a full window: assume frames were dropped
    WAIT_LOG_S = 30.0  # a lockstep wait says whom it waits for this often

    def output_qos(self, port: str) -> str:
        # A paced source (a replay) must not lose frames: its window already bounds what is queued,
        # so it blocks instead of dropping. A camera (fps > 0, live) keeps latest-wins.
        if port == "frames" and "progress" in self.spec.inputs and self.params.fps == 0:
            return "stream"
        return super().output_qos(port)

    @classmethod
    def check(cls, topo, spec) -> None:
        source = spec.params.source
        for field in ("root", "path"):  # a folder, video or MCAP source's files
            value = getattr(source, field, None)
            if value is not None and not resolve(value, topo.path.parent).exists():
                raise topo.error(
                    ("stages", spec.name, "params", "source", field),
                    f"no such file or folder {resolve(value, topo.path.parent)}",
                )
        try:
            source.check(topo.path.parent)
        except sources.SourceError as exc:
            raise topo.error(("stages", spec.name, "params", "source"), str(exc)) from None

    def setup(self) -> None:
        self.source = sources.open_source(
            self.params.source,
            frames_per_round=self.rounds.frames_per_round,
            rounds=self.rounds.count,
            seed=self.params.seed,
            builtin=builtin_scenario(self.topo, self.params),
            base_dir=self.topo.path.parent,
        )
        self.n_rounds = self.rounds.count
        if self.source.rounds() is not None and self.source.rounds() < self.n_rounds:
            self.log.warning(
                "the source holds %d rounds, the topology asks for %d: running %d",
                self.source.rounds(),
                self.n_rounds,
                self.source.rounds(),
            )
            self.n_rounds = self.source.rounds()
        fps = self.source.fps if self.params.fps == "native" else self.params.fps
        if fps is None:
            raise ValueError(
                f"fps: native, but the {self.params.source.kind} source has no rate of its own"
            )
        self.interval = 1.0 / fps if fps else 0.0
        self.ready: dict[str, int] = {}  # stage -> the last round whose feedback it holds
        self.round = 0
        self.frames = None  # iterator over the current round's frames
        self.seq = 0
        # Frames go out in order and each consumer keeps it, so what is in flight is what was sent
        # after the last frame the consumer took: `taken` is that frame's index + 1 (robust to lost
        # and repeated progress, unlike a count).
        self.sent = self.taken = 0
        self.round_base: dict[int, int] = {}  # round -> the index its seq 0 has (or would have had)
        self.full_since: float | None = None  # when the window last filled up
        self.waiting_since = time.monotonic()
        self.next_wait_log = self.WAIT_LOG_S  # seconds into the wait
        self.paced = "progress" in self.spec.inputs
        self.next_frame_at = 0.0
        self.done = False
        self.alive: set[str] = set()  # stages whose liveliness token is on the bus
        self._tokens = self.session.liveliness().declare_subscriber(
            keys.pipeline_wildcard(self.topo.pipeline, keys.ALIVE), self._on_token, history=True
        )
        # A paced replay in lockstep loses nothing, so it also holds while a stage its frames go through
        # is off the bus (being restarted) rather than send frames nobody takes; live mode never waits.
        self.holds = self.paced and self.params.fps == 0 and self.rounds.mode == "lockstep"
        self.frame_path = self.topo.frame_path(self.spec)
        # ... every stage but other robots' (in a fleet, a robot that is down must not stall the rest)
        robots = {st.host for st in self.topo.stages.values() if st.kind == "frame_source"} - {
            self.host
        }
        self.waits_for = {st.name for st in self.topo.stages.values() if st.host not in robots} - {
            self.name
        }
        self.held_since: float | None = None
        self.held_for: list[str] = []  # the stages it waits for
        # stage -> (its host, why the disk it writes to has too little room), from its heartbeat
        self.low_disks: dict[str, tuple[str, str]] = {}
        self.disk_held_since: float | None = None
        self.next_disk_log = 0.0
        self._beats = subscribe(
            self.session,
            keys.pipeline_wildcard(self.topo.pipeline, keys.HEARTBEAT),
            "state",
            self._on_heartbeat,
        )
        self.gave_up = False  # ... past the deadline
        # Where the source is, a head of (phase, round, next seq) rewritten before each frame.
        self.progress = None
        if self.run_id is not None:
            self.progress = RestartNote(
                progress_path(self.storage, self.host, self.name), self.run_id, head=(str, int, int)
            )
            noted = self.progress.read()
            if noted is not None and noted[0][0] in ("sending", "waiting"):
                self._resume(*noted[0])

    def _resume(self, phase: str, r: int, next_seq: int) -> None:
        """A restart within the run: go on from the noted round and frame."""
        self.round = r
        if phase == "sending":
            frames = self.source.round_frames(r)
            # live: nothing to replay; the round gets what it still lacks
            if self.source.rounds() is None:
                frames = islice(frames, max(0, self.rounds.frames_per_round - next_seq))
            else:  # replayed: the same frames again, so skip the ones already sent
                frames = islice(frames, next_seq, None)
            self.frames, self.seq = frames, next_seq
            self.round_base[r] = self.sent - next_seq
            self.state = f"round {r}"
            self.log.warning("restarted: resuming round %d at frame %d", r, next_seq)
        elif r < self.n_rounds:
            self.log.warning("restarted: round %d is next", r)
        # its done marker may not have gone out: again (followers ignore a repeat)
        if r >= self.n_rounds:
            self.publish("rounds", robot=self.host, round=self.n_rounds - 1, event="done", frames=0)
            self.state = "done"
            self.done = True
            self.log.warning("restarted: all %d rounds were sent already", self.n_rounds)

    def _path_up(self, now: float) -> bool:
        """False while a stage of the frame path is off the bus (for at most the round deadline)."""
        missing = sorted(self.frame_path - self.alive)
        if not missing:
            if self.held_since is not None:
                self.log.info(
                    "round %d: %s back after %.1f s; going on at frame %d",
                    self.round,
                    ", ".join(self.held_for),
                    now - self.held_since,
                    self.seq,
                )
                self.held_since = None
                self.taken = self.sent  # frames in flight reached their stage or died with it
                self.full_since = None
            return True
        if self.held_since is None:
            self.held_since, self.held_for, self.gave_up = now, missing, False
            self.counters["holds"] += 1
            self.log.warning(
                "round %d: holding at frame %d: %s not on the bus",
                self.round,
                self.seq,
                ", ".join(missing),
            )
        if now - self.held_since <= self.rounds.deadline_s:
            return False
        if not self.gave_up:
            self.log.warning(
                "round %d: going on without %s: deadline %.0f s passed",
                self.round,
                ", ".join(missing),
                self.rounds.deadline_s,
            )
            self.gave_up = True
        return True

    def _on_heartbeat(self, key: str, payload) -> None:  # a Zenoh thread: dict operations only
        try:
            beat = decode(payload, schemas.HEARTBEAT)
        except MalformedMessage:
            return  # counted by whoever reads heartbeats for what they say (harvestnet-tap)
        if beat["disk_low"]:
            self.low_disks[beat["stage"]] = (beat["host"], beat["disk_low"])
        else:
            self.low_disks.pop(beat["stage"], None)

    def _room_everywhere(self, now: float) -> bool:
        """False while a stage this source waits for (itself included) says its disk is low: its
        next writes would fail. Held with one line per host, again every WAIT_LOG_S, and one at the
        end."""
        low = {s: at for s, at in list(self.low_disks.items()) if s in self.alive}
        if self.disk_low:
            low[self.name] = (self.host, self.disk_low)
        by_host: dict[str, tuple[list[str], str]] = {}
        for stage, (host, why) in sorted(low.items()):
            if stage in self.waits_for or stage == self.name:
                by_host.setdefault(host, ([], why))[0].append(stage)
        if not by_host:
            if self.disk_held_since is not None:
                self.log.warning(
                    "round %d: every disk has room again after %.0f s; going on at frame %d",
                    self.round,
                    now - self.disk_held_since,
                    self.seq,
                )
                self.disk_held_since = None
            return True
        if self.disk_held_since is None or now >= self.next_disk_log:
            first = self.disk_held_since is None
            if first:
                self.disk_held_since = now
                self.counters["disk_holds"] += 1
            self.next_disk_log = now + self.WAIT_LOG_S
            self.state = f"round {self.round}: holding: disk low"
            for host, (stages, why) in sorted(by_host.items()):
                self.log.warning(
                    "round %d: %s at frame %d%s: disk low on %s (%s): %s",
                    self.round,
                    "holding" if first else "still holding",
                    self.seq,
                    "" if first else f" after {now - self.disk_held_since:.0f} s",
                    host,
                    ", ".join(stages),
                    why,
                )
        return False

    def _on_token(self, sample) -> None:  # a Zenoh thread: set operations only
        stage = keys.parse(str(sample.key_expr))[2]
        if str(sample.kind).endswith("PUT"):
            self.alive.add(stage)
        else:
            self.alive.discard(stage)

    def stop(self, reason: str, exit_code: int = 0) -> None:
        super().stop(reason, exit_code)
        source = getattr(self, "source", None)  # none before setup()
        if source is not None:
            source.interrupt()  # a live source waiting on a silent topic would hold the loop

    def teardown(self) -> None:
        self._tokens.undeclare()
        self._beats.undeclare()
        self.source.close()
        if self.progress is not None:
            self.progress.close()

    def _note(self, phase: str, round_index: int, next_seq: int) -> None:
        if self.progress is not None:
            self.progress.head(phase, round_index, next_seq)

    def on_ready(self, msg: dict) -> None:
        r = msg["through_round"]
        if not -1 <= r < self.n_rounds:  # a forged 10^9 would let every round start unfed
            self.count_dropped("ready_out_of_run", "ready through round %d refused", r)
            return
        self.ready[msg["stage"]] = max(r, self.ready.get(msg["stage"], -2))
        self._pump()

    def on_progress(self, msg: dict) -> None:
        base = self.round_base.get(msg["round"])
        if base is None or msg["robot"] != self.host:
            return  # a round this start sent nothing of, or another robot's frame
        # A frame this stage sent before a restart has an index below 0: not in this window.
        taken = base + msg["seq"] + 1
        if taken > self.sent:  # a frame not sent yet: taken as the last one sent, so a forged
            self.counters["progress_ahead"] += 1  # seq of 2^62 cannot turn the pacing off
            taken = self.sent
        self.taken = max(self.taken, taken)
        self._pump()

    def tick(self) -> None:
        self._pump()

    def _feedback_in(self) -> bool:
        if self.rounds.mode == "live":
            return True
        expected = {keys.parse(k)[2] for k in self.spec.inputs.get("ready", [])}
        behind = [s for s in sorted(expected) if self.ready.get(s, -2) < self.round - 1]
        if self.round == 0:  # lockstep: nothing of round 0 may pass a stage that is not up yet
            behind += sorted(self.waits_for - self.alive)
        if not behind:
            return True
        waited = time.monotonic() - self.waiting_since
        if waited > self.rounds.deadline_s:
            self.log.warning(
                "round %d starts without feedback from %s: deadline %.0f s passed",
                self.round,
                ", ".join(behind),
                self.rounds.deadline_s,
            )
            return True
        if waited >= self.next_wait_log:  # a silent wait looks like a hang
            self.next_wait_log += self.WAIT_LOG_S
            self.state = f"round {self.round}: waiting for {', '.join(behind)}"
            feedback = (
                "f^0 and θ, fitted on D^0"
                if self.round == 0
                else f"the model and θ fitted after round {self.round - 1}"
            )
            self.log.info(
                "round %d: waiting %.0f s for %s to hold %s (deadline %.0f s)",
                self.round,
                waited,
                ", ".join(behind),
                feedback,
                self.rounds.deadline_s,
            )
        return False

    def heartbeat_counters(self) -> dict:
        counters = super().heartbeat_counters()
        counters.update({f"source.{k}": n for k, n in dict(self.source.counters).items()})
        return counters

    def _pump(self) -> None:
        if self.done:
            return
        if self.frames is None:
            if not self._feedback_in():
                return
            self.frames = self.source.round_frames(self.round)
            self.seq = 0
            self.round_base[self.round] = self.sent
            self._note("sending", self.round, 0)
            self.state = f"round {self.round}"
            self.publish("rounds", robot=self.host, round=self.round, event="start", frames=0)
            self.log.info("round %d: start", self.round)
        while True:
            if not self._may_send():
                return  # paced: the rest of the round goes out as the pipeline takes it
            frame = next(self.frames, None)
            if frame is None:
                if self.stopping:  # a live source gave up waiting: the round is not over
                    return
                break
            # noted before it goes: a kill in between loses this frame rather than sending it twice
            self._note("sending", self.round, self.seq + 1)
            self.publish(
                "frames",
                robot=self.host,
                round=self.round,
                seq=self.seq,
                frame_id=f"{self.host}-r{self.round}-{self.seq:06d}",
                t_ns=frame.captured_ns or time.time_ns(),
                image=self._encoded(frame),
                format=self.params.encoding,
                shape=list(frame.shape),
                truth=frame.truth,
                track=frame.track,
            )
            self.seq += 1
            self.sent += 1
            self.counters["frames"] += 1
        self.publish("rounds", robot=self.host, round=self.round, event="end", frames=self.seq)
        self.log.info("round %d: end after %d frames", self.round, self.seq)
        self.frames = None
        self.round += 1
        # noted after the marker: a kill in between sends the marker again, which followers ignore
        self._note("waiting", self.round, 0)
        self.waiting_since = time.monotonic()
        self.next_wait_log = self.WAIT_LOG_S  # seconds into the wait
        if self.round == self.n_rounds:
            self.publish("rounds", robot=self.host, round=self.round - 1, event="done", frames=0)
            self.state = "done"
            self.done = True

    def _encoded(self, frame: sources.SourceFrame) -> bytes:
        """The frame's image in the encoding it travels in: as the source got it, where that is
        the same (a ROS camera's JPEG: neither decoded nor encoded again)."""
        if frame.encoded is not None and frame.encoded.format == self.params.encoding:
            return frame.encoded.data
        return encode_image(frame.image, self.params.encoding, self.params.jpeg_quality)

    def _may_send(self) -> bool:
        now = time.monotonic()
        if self.holds and not self._path_up(now):
            return False
        if not self._room_everywhere(now):
            return False
        if self.interval and now < self.next_frame_at:
            self.tick_by(self.next_frame_at)  # wake at the slot, not up to TICK_S after it
            return False
        if self.paced and self.sent - self.taken >= self.params.window:
            if self.full_since is None:
                self.full_since = now
            if now - self.full_since < self.STALL_S:
                return False
            self.counters["stalls"] += 1  # frames were lost downstream; don't wait for them forever
            self.log.warning(
                "round %d: the window has been full for %.0f s; taking its %d frames as lost",
                self.round,
                self.STALL_S,
                self.sent - self.taken,
            )
            self.taken = self.sent
        self.full_since = None
        if self.interval:  # the slot is spent only when a frame may go
            # Each slot follows the last one's, not the moment a tick noticed it: a tick's lateness
            # would add to every interval (25 fps ran at 21.5). Behind by more than a slot (a pause,
            # a hold), the schedule starts again from now instead of catching up in a burst.
            behind = now - self.next_frame_at > self.interval
            self.next_frame_at = (now if behind else self.next_frame_at) + self.interval
        return True
