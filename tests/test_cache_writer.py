"""The cache_writer stage: evictions, joins in either order, restarts, lost markers, a full disk.

The test plays the frame source and the sampler: it feeds frames, decisions and end markers to the
writer (the sampler is declared in the topology, so the writer files its caches under the sampler's
name and takes its N_cache, but it is never started). Most tests run the writer with the stage test
kit (no bus; a restart is a new stage on the same disk); the full disk needs a file size limit, so
it runs the writer as a real process on a real router.
"""

import resource
import signal

import pytest
from conftest import start_stage, wait_for
from mcap.reader import make_reader

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import encode
from harvestnet.stages.testing import StageKit, frame_id, make
from harvestnet.storage.layout import cache_dir, journal_path, round_cache_path
from harvestnet.storage.round_cache import read_journal, read_round_cache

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


def topology_text(tmp_path, endpoint: str = "tcp/127.0.0.1:7447") -> str:
    return TOPOLOGY.format(
        endpoint=endpoint, root=tmp_path / "run", cache_size=CACHE_SIZE, frames=FRAMES_KEY
    )


def fid(r: int, seq: int) -> str:
    return frame_id("local", r, seq)


class Writer:
    """The cache writer run by the kit, and the test playing its source and sampler."""

    def __init__(self, tmp_path):
        self.kit = StageKit(topology_text(tmp_path), "cache", tmp_path)
        self.caches = cache_dir(self.kit.topo.storage_root, "local")
        self.kit.start()

    def frame(self, r: int, seq: int) -> None:
        self.kit.feed("frames", make.frame(round=r, seq=seq))

    def decide(
        self, r: int, seq: int, cached: bool = True, evicts: int | None = None, **more
    ) -> None:
        self.kit.feed(
            "decisions", make.decision(round=r, seq=seq, cached=cached, evicts=evicts, **more)
        )

    def item(self, r: int, seq: int, evicts: int | None = None) -> None:
        self.decide(r, seq, evicts=evicts)
        self.frame(r, seq)

    def end(self, r: int, frames: int, cached: int, decided: int) -> None:
        self.kit.feed(
            "rounds", make.marker(round=r, frames=frames, cached=cached, decided=decided, lost=0)
        )

    def closed(self) -> list[dict]:
        return self.kit.published("closed")

    def closed_round(self, r: int) -> dict:
        closed = [c for c in self.closed() if c["round"] == r]
        assert len(closed) == 1, (self.closed(), self.kit.counters(), self.kit.logs())
        return closed[0]

    def journal(self, r: int) -> tuple[list[str], set[str]]:
        """Frame ids written to round r's open journal so far, and those evicted."""
        part = journal_path(round_cache_path(self.caches, "sampler", r))
        if not part.exists():
            return [], set()
        items, evicted = read_journal(part)
        return [item.frame_id for item in items], evicted

    def cached_ids(self, r: int) -> list[str]:
        return [
            item.frame_id for item in read_round_cache(round_cache_path(self.caches, "sampler", r))
        ]


@pytest.fixture
def writer(tmp_path):
    w = Writer(tmp_path)
    try:
        yield w
    finally:
        w.kit.close()


def test_priority_queue_evictions_in_either_order_leave_the_evicted_frames_out(writer):
    writer.decide(0, 0)
    writer.frame(0, 0)
    writer.decide(0, 1)
    writer.decide(0, 2, cached=False)
    writer.frame(0, 1)
    writer.frame(0, 2)
    assert tuple(map(len, writer.journal(0))) == (2, 0)
    writer.decide(0, 3, evicts=1)  # frame 1 is written: it comes out at compaction
    writer.decide(0, 4)  # cached now: 0, 3, 4
    writer.decide(0, 5, evicts=4)  # frame 4 is not here yet: it must never be written
    assert tuple(map(len, writer.journal(0))) == (2, 2)
    for seq in (3, 4, 5):
        writer.frame(0, seq)
    writer.end(0, frames=6, cached=3, decided=5)

    closed = writer.closed_round(0)
    assert (closed["items"], closed["targets"]) == (3, 1)  # truth = seq % 4: frame 3 is the target
    assert writer.cached_ids(0) == [fid(0, s) for s in (0, 3, 5)]
    with open(closed["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and "/evicted" not in {c.topic for c in summary.channels.values()}
    counters = writer.kit.counters()
    assert counters["in.frames"] == 6
    assert counters["cached"] == 4  # 0, 1, 3 and 5: frame 4 came after its eviction and was dropped
    assert "frames_missing" not in counters
    writer.kit.stop()


def test_decisions_a_restarted_sampler_sends_again_bring_back_only_the_one_it_never_sent(writer):
    """The flaky kill test's race (issue 24): the priority sampler noted a cached decision that evicts
    a frame, and was killed before sending it. Its restart sends the round's cached decisions again;
    the writer takes the lost one (its eviction too) and leaves the rest, so a later eviction of that
    frame never finds the cache over N_cache."""
    for seq in range(CACHE_SIZE):
        writer.item(0, seq)
    writer.item(0, 6, evicts=0)
    writer.frame(0, 7)  # its decision (cached, evicting 1) was noted, then the sampler was killed
    sent = [(s, None) for s in range(CACHE_SIZE)] + [(6, 0), (7, 1)]
    for seq, evicts in sent:  # the restart
        writer.decide(0, seq, evicts=evicts, resent=True)
    assert writer.kit.counters()["resent_had"] == len(sent) - 1
    assert writer.journal(0)[1] == {fid(0, 0), fid(0, 1)}
    writer.item(0, 8, evicts=7)  # the queue drops the frame the lost decision cached
    writer.end(0, frames=9, cached=CACHE_SIZE, decided=len(sent) + 1)

    assert writer.closed_round(0)["items"] == CACHE_SIZE
    assert writer.cached_ids(0) == [fid(0, s) for s in (2, 3, 4, 5, 6, 8)]
    counters = writer.kit.counters()
    assert "over_max_items" not in counters and "frames_missing" not in counters, counters
    assert counters["evicted"] == 3  # each eviction once, however often it was sent
    writer.kit.stop()


def test_a_writer_restarted_mid_round_resumes_the_round_and_loses_nothing_it_wrote(writer):
    for seq in range(4):
        writer.item(0, seq)
    assert tuple(map(len, writer.journal(0))) == (4, 0)
    writer.kit.restart()  # killed: no teardown; frame 4 is published while it is down, and lost
    writer.kit.stage.closer.grace_s = 0.05  # not the 5 s of a live link: the test waits it out
    writer.item(0, 5)
    writer.item(0, 6)
    writer.item(0, 7, evicts=1)  # displaces a frame written before the kill
    writer.end(0, frames=8, cached=7, decided=8)
    assert not writer.closed()  # frame 4 is waited for, for the grace period ...
    assert wait_for(lambda: writer.kit.tick() or writer.closed(), timeout=5)  # ... not forever

    closed = writer.closed_round(0)
    assert writer.cached_ids(0) == [fid(0, s) for s in (0, 2, 3, 5, 6, 7)]
    assert closed["items"] == 6
    assert not journal_path(round_cache_path(writer.caches, "sampler", 0)).exists()
    counters = writer.kit.counters()
    assert counters["frames_missing"] == 1 and counters["rounds_resumed"] == 1
    assert "round 0: resumed from a previous run with 4 items (0 evicted); continuing it" in (
        writer.kit.logs()
    )
    writer.kit.stop()


def test_a_round_whose_end_marker_was_lost_closes_when_the_next_round_or_done_comes(writer):
    for seq in range(3):
        writer.item(0, seq)
    writer.kit.restart()  # killed; round 0's end marker goes out while it is down: nobody hears it
    writer.frame(1, 0)  # a live source runs ahead of the sampler: round 0 may still be deciding
    writer.kit.tick()
    assert not writer.closed()
    writer.decide(1, 0)  # the sampler has moved on: round 0 is over

    assert writer.closed_round(0)["items"] == 3  # at once, not after the grace period
    assert writer.cached_ids(0) == [fid(0, s) for s in range(3)]
    # Killed again in round 1, the last: its end marker is lost too, and the source's "done" closes it.
    assert tuple(map(len, writer.journal(1))) == (1, 0)
    writer.kit.restart()
    writer.kit.feed("rounds", make.marker(round=1, event="done"))
    assert writer.closed_round(1)["items"] == 1
    assert writer.cached_ids(1) == [fid(1, 0)]
    counters = writer.kit.counters()
    assert counters["rounds_ended_without_marker"] == 1  # this start's count: round 1
    assert "frames_missing" not in counters
    writer.kit.stop()


def test_an_end_marker_that_overtakes_its_rounds_first_item_still_closes_the_round(writer):
    # Markers and items travel on different keys (and, while a peer link comes up, on different
    # routes): a fresh writer's first message may be the marker of the round it is about to get.
    writer.end(0, frames=3, cached=3, decided=3)
    assert writer.kit.counters()["in.rounds"] == 1
    for seq in range(3):
        writer.item(0, seq)
    writer.kit.tick()  # the held marker is taken at the first tick after an item came

    assert writer.closed_round(0)["items"] == 3
    assert "markers_from_before_start" not in writer.kit.counters()
    writer.kit.stop()


@pytest.mark.integration
def test_a_robot_or_sampler_that_is_no_plain_name_leads_nowhere(writer, tmp_path):
    """Issue 24: a forged decision with robot "../../../../x" made the writer create a journal
    outside the storage root. A name is checked at the port (every stage's): counted, dropped."""
    for forged in (
        {"robot": "../../../../x"},
        {"sampler": "../escape"},
        {"robot": "a/b"},
        {"robot": ".."},
    ):
        writer.kit.feed("decisions", make.decision(round=77, seq=0, **forged))
        writer.kit.feed("frames", make.frame(round=77, seq=0, **forged))
    writer.item(0, 0)
    writer.kit.drain()
    escape = (writer.kit.topo.storage_root / "robots" / "../../../../x").resolve()
    assert not escape.exists(), escape
    assert not list(tmp_path.rglob("*round-00077*"))
    counters = writer.kit.counters()
    assert counters["malformed.decisions.bad_name"] == 4, counters
    assert counters["malformed.frames.bad_name"] == 4, counters
    assert writer.journal(0)[0] == [fid(0, 0)], "the good item went on"
    warned = [m for m in writer.kit.logs() if "bad_name" in m]
    assert len(warned) == 2 and "robot '../../../../x' is no plain name" in warned[0], warned
    with pytest.raises(ValueError, match="no robot name"):
        cache_dir(tmp_path, "../x")


def test_a_full_disk_drops_the_frames_it_cannot_write_and_the_writer_keeps_going(tmp_path, bus):
    path = tmp_path / "topology.yaml"
    path.write_text(topology_text(tmp_path, bus.endpoint))
    sampler, cache = (topology.load(path).stages[name] for name in ("sampler", "cache"))
    beats = bus.listen(keys.heartbeat_key("cwtest", "local", "cache"), schemas.HEARTBEAT, "state")
    closed = bus.listen(cache.outputs["closed"], schemas.CACHE_CLOSED)
    tokens = bus.tokens(keys.alive_key("cwtest", "local", "cache"))
    frames, decisions = bus.publisher(FRAMES_KEY), bus.publisher(sampler.outputs["decisions"])
    markers = bus.publisher(sampler.outputs["rounds"], "state")

    def limit() -> None:  # a full disk without root: writes past the limit fail (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))

    # room for three or four ~17 KB items in the journal
    with start_stage("cache", topology_file=path, preexec_fn=limit) as proc:
        # The token is declared after the subscribers: once it is up, what the test publishes is heard.
        assert wait_for(lambda: tokens and tokens[-1].endswith("PUT")), proc.out
        for seq in range(CACHE_SIZE):
            decisions.put(encode(schemas.DECISION, **make.decision(seq=seq)))
            frames.put(encode(schemas.FRAME, **make.frame(seq=seq, side=64)))
        marker = make.marker(frames=CACHE_SIZE, cached=CACHE_SIZE, decided=CACHE_SIZE, lost=0)
        markers.put(encode(schemas.ROUND, **marker))

        # at once: a frame that could not be written has arrived all the same
        assert wait_for(lambda: closed, timeout=15), proc.out

        def mine() -> list[dict]:
            return [b["counters"] for b in beats if b["pid"] == proc.proc.pid]

        assert wait_for(lambda: mine() and mine()[-1].get("in.frames") == CACHE_SIZE), proc.out
        counters = mine()[-1]
        assert counters["cached"] >= 1 and counters["write_failed"] >= 1, counters
        assert counters["cached"] + counters["write_failed"] == CACHE_SIZE
        assert "frames_missing" not in counters
        cached = read_round_cache(
            round_cache_path(cache_dir(tmp_path / "run", "local"), "sampler", 0)
        )
        assert closed[0]["items"] == counters["cached"] == len(cached)
        assert proc.out.count("cannot write to ") == 1, proc.out  # once per round, not per frame
        assert proc.stop(sig=signal.SIGTERM, timeout=10) == 0, (
            proc.out
        )  # still running, stops cleanly
