"""The cache_writer stage as a real process on a real Zenoh router on loopback: evictions, kill -9, lost markers.

The test plays the frame source and the sampler: it publishes frames, decisions and end markers on
the keys the writer subscribes to (the sampler is declared in the topology, so the writer files its
caches under the sampler's name and takes its N_cache, but it is never started).
"""

import os
import resource
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import ROOT, wait_for
from mcap.reader import make_reader

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, encode
from harvestnet.bus.session import Publisher, open_router, open_session, subscribe
from harvestnet.images import encode_image
from harvestnet.storage.layout import cache_dir, journal_path, round_cache_path
from harvestnet.storage.round_cache import read_journal, read_round_cache

pytestmark = pytest.mark.integration

FRAMES_KEY = "test/frames"
CACHE_SIZE = 6
TOPOLOGY = """
pipeline: cwtest
zenoh:
  mode: peer
  router: {{embedded: true, listen: ["{endpoint}"]}}
hosts: {{local: {{}}}}
storage: {{root: "{root}"}}
stages:
  sampler:  # never started: the test publishes its decisions and markers
    kind: sampler
    params: {{targets: [3], cache_size: {cache_size}}}
    inputs: {{predictions: test/predictions, rounds: test/rounds}}
  cache:
    kind: cache_writer
    inputs: {{frames: {frames}, decisions: sampler.decisions, rounds: sampler.rounds}}
"""
CONF = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32).tobytes()


def frame_id(r: int, seq: int) -> str:
    return f"local-r{r}-{seq:06d}"


class Bench:
    """A router, the test's session with its publishers and listeners, and the writer process."""

    def __init__(self, tmp_path, endpoint: str):
        path = tmp_path / "topology.yaml"
        path.write_text(
            TOPOLOGY.format(
                endpoint=endpoint, root=tmp_path / "run", cache_size=CACHE_SIZE, frames=FRAMES_KEY
            )
        )
        self.path = path
        self.topo = topology.load(path)
        self.router = open_router(self.topo)
        self.session = open_session(self.topo, "local")
        sampler, cache = self.topo.stages["sampler"], self.topo.stages["cache"]
        self.frames = Publisher(self.session, FRAMES_KEY, "stream")
        self.decisions = Publisher(self.session, sampler.outputs["decisions"], "stream")
        self.markers = Publisher(self.session, sampler.outputs["rounds"], "stream")
        self.beats: list[dict] = []
        self.closed: list[dict] = []
        self.subs = [
            subscribe(
                self.session,
                keys.heartbeat_key("cwtest", "local", "cache"),
                "state",
                lambda k, p: self.beats.append(decode(p, schemas.HEARTBEAT)),
            ),
            subscribe(
                self.session,
                cache.outputs["closed"],
                "stream",
                lambda k, p: self.closed.append(decode(p, schemas.CACHE_CLOSED)),
            ),
        ]
        self.tokens: list[
            str
        ] = []  # the writer's liveliness token: PUT when it is up, DELETE when gone
        self.subs.append(
            self.session.liveliness().declare_subscriber(
                keys.alive_key("cwtest", "local", "cache"),
                lambda s: self.tokens.append(str(s.kind)),
                history=True,
            )
        )
        self.caches = cache_dir(self.topo.storage_root, "local")
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []

    def start(self, file_size_limit: int | None = None) -> None:
        def limit() -> None:  # a full disk without root: writes past the limit fail (EFBIG)
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, resource.RLIM_INFINITY))

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "harvestnet.stages", str(self.path), "cache"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=limit if file_size_limit else None,
        )
        threading.Thread(target=self.lines.extend, args=(self.proc.stdout,), daemon=True).start()
        # The token is declared after the subscribers: once it is up, what the test publishes is heard.
        assert wait_for(lambda: self.tokens and self.tokens[-1].endswith("PUT")), self.out

    def kill(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        assert self.proc.wait(timeout=10) == -signal.SIGKILL
        assert wait_for(lambda: self.tokens[-1].endswith("DELETE")), (
            "the router did not see the writer go"
        )

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=10) == 0, self.out

    def _beat(self) -> dict | None:
        mine = [b for b in self.beats if self.proc and b["pid"] == self.proc.pid]
        return mine[-1] if mine else None

    def counters(self) -> dict | None:
        beat = self._beat()
        return None if beat is None else beat["counters"]

    def wait_counter(self, name: str, value: int) -> None:
        assert wait_for(lambda: (self.counters() or {}).get(name) == value), (
            name,
            self.counters(),
            self.out,
        )

    @property
    def out(self) -> str:
        return "".join(self.lines)

    # ---- playing the source and the sampler ----
    def frame(self, r: int, seq: int, side: int = 8) -> None:
        rgb = np.random.default_rng(1000 * r + seq).integers(
            0, 256, (side, side, 3), dtype=np.uint8
        )
        self.frames.put(
            encode(
                schemas.FRAME,
                robot="local",
                round=r,
                seq=seq,
                frame_id=frame_id(r, seq),
                t_ns=1_700_000_000_000_000_000 + seq,
                image=encode_image(rgb, "png"),
                format="png",
                shape=[side, side, 3],
                truth=seq % 4,
            )
        )

    def decide(self, r: int, seq: int, cached: bool = True, evicts: int | None = None) -> None:
        self.decisions.put(
            encode(
                schemas.DECISION,
                robot="local",
                sampler="sampler",
                round=r,
                seq=seq,
                frame_id=frame_id(r, seq),
                cached=cached,
                score=0.5 + seq / 100,
                threshold=0.5,
                params_version=1,
                model_version=0,
                policy="priority",
                label=3,
                conf=CONF,
                evicts=None if evicts is None else frame_id(r, evicts),
            )
        )

    def item(self, r: int, seq: int, evicts: int | None = None) -> None:
        self.decide(r, seq, evicts=evicts)
        self.frame(r, seq)

    def end(self, r: int, frames: int, cached: int, decided: int) -> None:
        self.markers.put(
            encode(
                schemas.ROUND,
                robot="local",
                round=r,
                event="end",
                frames=frames,
                cached=cached,
                decided=decided,
                lost=0,
            )
        )

    def closed_round(self, r: int, timeout: float = 15.0) -> dict:
        assert wait_for(lambda: any(c["round"] == r for c in self.closed), timeout), (
            self.closed,
            self.counters(),
            self.out,
        )
        return next(c for c in self.closed if c["round"] == r)

    def journal(self, r: int) -> tuple[list[str], set[str]]:
        """Frame ids written to round r's open journal so far, and those evicted."""
        part = journal_path(round_cache_path(self.caches, "sampler", r))
        if not part.exists():
            return [], set()
        items, evicted = read_journal(part)
        return [item.frame_id for item in items], evicted

    def wait_journal(self, r: int, written: int, evicted: int = 0) -> None:
        assert wait_for(lambda: tuple(map(len, self.journal(r))) == (written, evicted)), (
            self.journal(r),
            self.out,
        )

    def cached_ids(self, r: int) -> list[str]:
        return [
            item.frame_id for item in read_round_cache(round_cache_path(self.caches, "sampler", r))
        ]

    def close(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
        for sub in self.subs:
            sub.undeclare()
        self.session.close()
        self.router.close()


@pytest.fixture
def bench(tmp_path, router_endpoint):
    b = Bench(tmp_path, router_endpoint)
    try:
        yield b
    finally:
        b.close()


def test_priority_queue_evictions_in_either_order_leave_the_evicted_frames_out(bench):
    bench.start()
    bench.decide(0, 0)
    bench.frame(0, 0)
    bench.decide(0, 1)
    bench.decide(0, 2, cached=False)
    bench.frame(0, 1)
    bench.frame(0, 2)
    bench.wait_journal(0, written=2)
    bench.decide(0, 3, evicts=1)  # frame 1 is written: it comes out at compaction
    bench.decide(0, 4)  # cached now: 0, 3, 4
    bench.decide(0, 5, evicts=4)  # frame 4 is not here yet: it must never be written
    bench.wait_journal(0, written=2, evicted=2)
    for seq in (3, 4, 5):
        bench.frame(0, seq)
    bench.end(0, frames=6, cached=3, decided=5)

    closed = bench.closed_round(0)
    assert (closed["items"], closed["targets"]) == (3, 1)  # truth = seq % 4: frame 3 is the target
    assert bench.cached_ids(0) == [frame_id(0, s) for s in (0, 3, 5)]
    with open(closed["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and "/evicted" not in {c.topic for c in summary.channels.values()}
    bench.wait_counter("in.frames", 6)
    assert (
        bench.counters()["cached"] == 4
    )  # 0, 1, 3 and 5: frame 4 came after its eviction and was dropped
    assert "frames_missing" not in bench.counters()
    bench.stop()


def test_a_writer_killed_mid_round_resumes_the_round_and_loses_nothing_it_wrote(bench):
    bench.start()
    for seq in range(4):
        bench.item(0, seq)
    bench.wait_journal(0, written=4)
    bench.kill()
    bench.item(0, 4)  # published while the writer is down: lost
    bench.start()
    bench.item(0, 5)
    bench.item(0, 6)
    bench.item(0, 7, evicts=1)  # displaces a frame written before the kill
    bench.end(0, frames=8, cached=7, decided=8)

    closed = bench.closed_round(0)  # after the grace period: frame 4 is not waited for forever
    assert bench.cached_ids(0) == [frame_id(0, s) for s in (0, 2, 3, 5, 6, 7)]
    assert closed["items"] == 6
    assert not journal_path(round_cache_path(bench.caches, "sampler", 0)).exists()
    bench.wait_counter("frames_missing", 1)
    assert bench.counters()["rounds_resumed"] == 1
    assert "round 0: resumed from a previous run with 4 items (0 evicted)" in bench.out
    bench.stop()


def test_a_round_whose_end_marker_was_lost_closes_when_the_next_round_or_done_comes(bench):
    bench.start()
    for seq in range(3):
        bench.item(0, seq)
    bench.wait_journal(0, written=3)
    bench.kill()
    bench.end(0, frames=3, cached=3, decided=3)  # nobody hears it
    bench.start()
    bench.frame(1, 0)  # a live source runs ahead of the sampler: round 0 may still be deciding
    time.sleep(1.0)
    assert not bench.closed
    bench.decide(1, 0)  # the sampler has moved on: round 0 is over

    assert bench.closed_round(0, timeout=3)["items"] == 3  # at once, not after the grace period
    assert bench.cached_ids(0) == [frame_id(0, s) for s in range(3)]
    # Killed again in round 1, the last: its end marker is lost too, and the source's "done" closes it.
    bench.wait_journal(1, written=1)
    bench.kill()
    bench.end(1, frames=1, cached=1, decided=1)
    bench.start()
    bench.markers.put(encode(schemas.ROUND, robot="local", round=1, event="done", frames=0))
    assert bench.closed_round(1, timeout=3)["items"] == 1
    assert bench.cached_ids(1) == [frame_id(1, 0)]
    bench.wait_counter("rounds_ended_without_marker", 1)  # this run's count: round 1
    assert "frames_missing" not in bench.counters()
    bench.stop()


def test_an_end_marker_that_overtakes_its_rounds_first_item_still_closes_the_round(bench):
    # Markers and items travel on different keys (and, while a peer link comes up, on different
    # routes): a fresh writer's first message may be the marker of the round it is about to get.
    bench.start()
    bench.end(0, frames=3, cached=3, decided=3)
    bench.wait_counter("in.rounds", 1)
    for seq in range(3):
        bench.item(0, seq)

    assert bench.closed_round(0, timeout=5)["items"] == 3
    assert "markers_from_before_start" not in bench.counters()
    bench.stop()


def test_a_full_disk_drops_the_frames_it_cannot_write_and_the_writer_keeps_going(bench):
    bench.start(file_size_limit=64 * 1024)  # room for three or four ~17 KB items in the journal
    for seq in range(CACHE_SIZE):
        bench.decide(0, seq)
        bench.frame(0, seq, side=64)
    bench.end(0, frames=CACHE_SIZE, cached=CACHE_SIZE, decided=CACHE_SIZE)

    closed = bench.closed_round(
        0
    )  # at once: a frame that could not be written has arrived all the same
    bench.wait_counter("in.frames", CACHE_SIZE)
    counters = bench.counters()
    assert counters["cached"] >= 1 and counters["write_failed"] >= 1, counters
    assert (
        counters["cached"] + counters["write_failed"] == CACHE_SIZE
        and "frames_missing" not in counters
    )
    assert closed["items"] == counters["cached"] == len(bench.cached_ids(0))
    assert bench.out.count("cannot write to ") == 1, bench.out  # once per round, not per frame
    bench.stop()  # still running, and stops cleanly
