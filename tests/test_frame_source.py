"""The frame_source stage's pacing, as a real process on a real Zenoh router on loopback.

The test plays the consumer the source is paced by (its `progress`) and the stage whose feedback
starts each lockstep round (its `ready`), on raw keys, and counts the frames the source sends.
"""

import time

import pytest
from conftest import ROOT, Running, launch, start_stage, wait_for

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all, encode
from harvestnet.stages.testing import make

pytestmark = pytest.mark.integration

WINDOW, FRAMES = 8, 24
READY = "harvestnet/fstest/local/tester/ready"  # a stage of no topology: the test
TOPOLOGY = """
pipeline: fstest
zenoh:
  mode: peer
  router: {{embedded: true, listen: ["{endpoint}"]}}
hosts: {{local: {{}}}}
storage: {{root: "{root}"}}
rounds: {{count: 2, frames_per_round: {frames}, mode: lockstep, deadline_s: 60}}
stages:
  source:
    kind: frame_source
    params: {{source: {{kind: builtin}}, window: {window}}}
    inputs: {{progress: test/progress, ready: [{ready}]}}
"""


class Consumer:
    """The frames and markers the source sends, and the test's progress and ready, on the bus."""

    def __init__(self, tmp_path, bus):
        path = tmp_path / "topology.yaml"
        path.write_text(
            TOPOLOGY.format(
                endpoint=bus.endpoint,
                root=tmp_path / "run",
                frames=FRAMES,
                window=WINDOW,
                ready=READY,
            )
        )
        self.path = path
        self.topo = topology.load(path)
        source = self.topo.stages["source"]
        self.frames: list[tuple[int, int]] = []
        self.ends: list[int] = []
        bus.on(
            source.outputs["frames"],
            lambda k, p: self.frames.extend(_round_seq(f) for f in decode_all(p, schemas.FRAME)[0]),
        )
        bus.on(source.outputs["rounds"], self._on_marker, "state", history=2)
        # On the bus as a stage: the source holds while a stage it is fed back by is off it.
        bus.declare_token(keys.alive_key("fstest", "local", "tester"))
        self.progress = bus.publisher("test/progress", "stream")
        self.ready = bus.publisher(READY, "state")
        self.proc: Running | None = None

    def _on_marker(self, _key, payload) -> None:
        marker = decode(payload, schemas.ROUND)
        if marker["event"] == "end":
            self.ends.append(marker["round"])

    def feedback(self, through_round: int) -> None:
        ready = make.ready(stage="tester", through_round=through_round, version=through_round + 1)
        self.ready.put(encode(schemas.READY, **ready))

    def start(self) -> None:
        self.proc = start_stage("source", topology_file=self.path)

    def took(self, r: int, seq: int) -> None:
        """The consumer's prediction of frame (r, seq): it has taken every frame up to it."""
        prediction = make.prediction(
            round=r, seq=seq, label=0, conf=b"", embedding=b"", model_version=r, truth=None
        )
        self.progress.put(encode(schemas.PREDICTION, **prediction))

    def of_round(self, r: int) -> int:
        return sum(1 for q, _ in self.frames if q == r)

    def wait_frames(self, r: int, n: int) -> None:
        assert wait_for(lambda: self.of_round(r) >= n, timeout=30), (self.frames, self.out)
        time.sleep(0.5)  # and no more come: the window is full
        assert self.of_round(r) == n, (self.frames, self.out)

    @property
    def out(self) -> str:
        return self.proc.out if self.proc else ""

    def close(self) -> None:
        if self.proc:
            self.proc.kill()


def _round_seq(frame: dict) -> tuple[int, int]:
    return frame["round"], frame["seq"]


@pytest.fixture
def consumer(tmp_path, bus):
    c = Consumer(tmp_path, bus)
    try:
        yield c
    finally:
        c.close()


def test_the_window_bounds_the_frames_in_flight_and_a_pause_between_rounds_is_no_stall(consumer):
    consumer.feedback(-1)  # holds f^0: round 0 may start
    consumer.start()
    consumer.wait_frames(0, WINDOW)
    consumer.took(
        0, 3
    )  # a consumer's last frame counts, not how many messages it sent: 4 more may go
    consumer.wait_frames(0, WINDOW + 4)
    consumer.took(0, 3)  # a repeat frees nothing
    consumer.wait_frames(0, WINDOW + 4)
    consumer.took(0, 2**62)  # a seq never sent (forged): it frees what is in flight, no more
    consumer.wait_frames(0, 2 * WINDOW + 4)
    assert FRAMES > 2 * WINDOW + 4, "else the round's end, not the window, would stop it"
    consumer.took(0, 2 * WINDOW + 3)  # all sent so far: the rest of the round may go
    consumer.wait_frames(0, FRAMES)
    consumer.took(0, FRAMES - 1)
    assert wait_for(lambda: 0 in consumer.ends, timeout=10), consumer.out
    assert consumer.of_round(0) == FRAMES

    # Round 1 starts only on the feedback, long after round 0's last progress: its first window
    # fills and the source waits for the consumer (a stall clock counting from the last progress
    # took this for lost frames and sent a second window).
    time.sleep(2.5)
    consumer.feedback(0)
    consumer.wait_frames(1, WINDOW)
    assert "window has been full" not in consumer.out
    # A consumer that takes nothing for 2 s with the window full has lost frames: the source goes on
    # (for each window: the round's last one too waits to be taken before its end marker).
    assert wait_for(lambda: 1 in consumer.ends, timeout=15), (consumer.frames, consumer.out)
    stalls = consumer.out.count("window has been full for 2 s; taking its 8 frames as lost")
    assert stalls == FRAMES // WINDOW, consumer.out
    assert consumer.frames == [(r, s) for r in range(2) for s in range(FRAMES)]


def test_check_refuses_a_source_path_that_is_not_there_at_its_line(tmp_path):
    text = (ROOT / "topology.yaml").read_text()
    text = text.replace("{source: {kind: builtin},", "{source: {kind: video, path: drive.mp4},")
    (tmp_path / "topo.yaml").write_text(text)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "drive.mp4" in t)
    run = launch(str(tmp_path / "topo.yaml"), "--check", timeout=120)
    assert run.returncode == 2
    assert run.stderr == (
        f"error: {tmp_path / 'topo.yaml'}:{line}: stages.source.params.source.path: "
        f"no such file or folder {tmp_path / 'drive.mp4'}\n"
    )


LIVE = """
pipeline: fstest
zenoh:
  mode: peer
  router: {{embedded: true, listen: ["{endpoint}"]}}
hosts: {{local: {{}}}}
storage: {{root: "{root}"}}
rounds: {{count: 1, frames_per_round: 60, mode: live}}
stages:
  source:
    kind: frame_source
    params: {{source: {{kind: builtin}}, fps: 30}}
"""


def test_a_source_at_a_set_rate_keeps_it(tmp_path, bus):
    # Each slot follows the last one's: scheduled from when a tick noticed the slot, a slot between
    # two 10 ms ticks added the tick's lateness to every interval (30 fps sent 25, 25 fps at 720p 21.5).
    path = tmp_path / "topology.yaml"
    path.write_text(LIVE.format(endpoint=bus.endpoint, root=tmp_path / "run"))
    sent: dict[int, int] = {}
    key = topology.load(path).stages["source"].outputs["frames"]
    bus.on(
        key,
        lambda k, p: sent.update({f["seq"]: f["t_ns"] for f in decode_all(p, schemas.FRAME)[0]}),
        "frames",
    )
    proc = start_stage("source", topology_file=path)
    try:
        assert wait_for(lambda: 59 in sent, timeout=60), proc.out
        first, last = min(sent), max(sent)
        interval_ms = (sent[last] - sent[first]) / (last - first) / 1e6
        assert interval_ms == pytest.approx(1000 / 30, abs=1.0), (interval_ms, sorted(sent))
    finally:
        proc.kill()
