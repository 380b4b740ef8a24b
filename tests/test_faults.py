"""Faults through the real launcher: kill -9 of every stage in the middle of a round (and of each kind
of sampler, to check it goes on with the round's budget), and a router that goes away and comes back.
Each run must complete, lose nothing a cache holds, and store every item once. And a tuner killed and
restarted by itself must answer a model again with the θ it published. The figures (restart times,
frames lost) are printed (run with -s to see them) and held to the bounds docs/design.md quotes."""

import json
import os
import re
import signal
import sqlite3
import time
from collections import Counter, defaultdict

import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    Client,
    Running,
    free_port,
    log_line,
    logged,
    start_launcher,
    start_router,
    start_stage,
    wait_for,
)

from harvestnet import perception, topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode_all, encode
from harvestnet.stages.inference import Inference
from harvestnet.stages.testing import make
from harvestnet.storage import layout
from harvestnet.storage.database import Database
from harvestnet.storage.dataset import Dataset, content_hash
from harvestnet.storage.round_cache import read_journal, read_round_cache

# per round: long enough that a kill at a third of it lands well inside the frame phase
FRAMES = 900
N_CACHE = 40
SMALL_TRAINER = [
    "stages.trainer.params.epochs_bootstrap=3",
    "stages.trainer.params.bootstrap_per_class=40",
    "stages.trainer.params.test_per_class=20",
]
SMALL = [
    *SMALL_TRAINER,
    f"stages.sampler.params.cache_size={N_CACHE}",
    # ~130 KB a round at 40 KB/s: the upload spans seconds, so a kill can land in the middle of it
    "stages.uploader.params.max_bytes_per_s=40000",
    "stages.uploader.params.resend_s=0.5",
]


# Bounds on the figures docs/design.md quotes ("Faults (tested, measured)"), with room for a loaded
# 2-core machine: the doc's figures are ranges of runs at a load average of 5-9.
# "Kill to `up` again ... 3.8–7.9 s ...; under a load average of 10–36 ... 8–32 s"
RESTART_MAX_S = 60.0
RUN_MAX_S = 600.0  # the runs take 31–114 s; one that waits out rounds.deadline_s (600 s) fails


def launcher(overrides: list[str], topology_file="topology.yaml") -> Running:
    return start_launcher(str(topology_file), overrides=overrides)


def pid(run: Running, stage: str) -> int:
    assert wait_for(lambda: run.ups(stage), timeout=60), (
        f"{stage} never came up:\n{run.out[-3000:]}"
    )
    return run.ups(stage)[-1][1]


def kill(run: Running, stage: str, then=None) -> float:
    """SIGKILL the stage's current process and, once it is dead, call then(); returns how long
    until the stage was up again (s)."""
    starts = len(run.ups(stage))
    victim = pid(run, stage)
    os.kill(victim, signal.SIGKILL)
    killed = time.monotonic()
    assert wait_for(lambda: dead(victim), timeout=10)
    if then is not None:
        then()
    # generous: on a loaded 2-core machine a fresh python + torch takes tens of seconds to start
    assert wait_for(lambda: len(run.ups(stage)) > starts, timeout=240), (
        f"{stage} was not restarted:\n{run.out[-3000:]}"
    )
    return run.ups(stage)[-1][0] - killed


def every_victim_restarted_once(run: Running, code: int, victims) -> str:
    """The run ended well and the launcher restarted each killed stage once; its output."""
    out = run.out
    assert code == 0, out[-4000:]
    for victim in victims:
        assert f"[launch] stage {victim} exited with -9; restart 1/3 in 1.0 s" in out
    return out


def dead(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"  # the launcher has not reaped it yet
    except FileNotFoundError:
        return True


class Tap(Client):
    """Our own client session on the pipeline's router: what the stages publish, as it happens."""

    def __init__(self, endpoint: str, topo: topology.Topology):
        super().__init__(endpoint)  # waits for the launcher's router
        self.seq: dict[int, int] = defaultdict(lambda: -1)  # round -> the highest prediction seq
        self.acks: Counter = Counter()  # round -> items the cloud acknowledged
        st = topo.stages
        self.on(st["inference"].outputs["predictions"], self._on_prediction)
        self.on(keys.robot_key(st["annotator"].outputs["acks"], "*"), self._on_ack)
        self._decisions = self.listen(st["sampler"].outputs["decisions"], schemas.DECISION)

    @property
    def decisions(self) -> list[dict]:
        """Each decision as first sent (a restarted sampler sends its round's again, `resent`)."""
        return [d for d in list(self._decisions) if not d.get("resent")]

    def _on_prediction(self, _key, payload) -> None:
        for msg in decode_all(payload, schemas.PREDICTION)[0]:
            self.seq[msg["round"]] = max(self.seq[msg["round"]], msg["seq"])

    def _on_ack(self, _key, payload) -> None:
        for msg in decode_all(payload, schemas.ACK)[0]:
            if msg["item_id"]:
                self.acks[msg["round"]] += 1


def mid_frames(tap: Tap, r: int) -> bool:
    """Round r's frames are flowing: a third of them predicted."""
    return tap.seq[r] >= FRAMES // 3


def check_the_harvest(storage, rounds: int, tap: Tap, out: str) -> dict[int, set[str]]:
    """Every round's cache closed, uploaded and labelled; the dataset holds exactly the union of the
    caches' items, each once; no frame was decided twice; round r ran model v r and θ v r+1."""
    report = json.loads((storage / "report.json").read_text())
    assert sorted(int(r) for r in report["rows"]) == list(range(-1, rounds)), out[-3000:]
    caches = layout.round_caches(layout.cache_dir(storage, "local") / "sampler")
    assert [c.name for c in caches] == [f"round-{r:05d}.mcap" for r in range(rounds)]
    cached: dict[int, set[str]] = {}
    frame_ids = []
    for r, path in enumerate(caches):
        items = read_round_cache(path)
        assert len(items) <= N_CACHE
        assert report["rows"][str(r)]["caches"]["sampler"]["items"] == len(items)  # as announced
        assert layout.uploaded_path(path).exists(), f"round {r} was never fully uploaded"
        cached[r] = {content_hash(it.image) for it in items}
        frame_ids += [it.frame_id for it in items]
    assert len(frame_ids) == len(set(frame_ids)), "a frame is in the caches twice"
    db = sqlite3.connect(layout.database_path(storage))
    rows = db.execute("SELECT id, round FROM items WHERE round >= 0").fetchall()
    db.close()
    harvested = set().union(*cached.values())
    assert len(rows) == len({i for i, _ in rows}) == len(harvested), (
        "an item is stored twice, or one is missing"
    )
    assert {i for i, _ in rows} == harvested
    decided = Counter((d["round"], d["frame_id"]) for d in tap.decisions)
    assert max(decided.values()) == 1, [k for k, n in decided.items() if n > 1][:5]
    versions = defaultdict(set)
    for d in tap.decisions:
        versions[d["round"]].add((d["model_version"], d["params_version"]))
    assert {r: versions[r] for r in range(rounds)} == {r: {(r, r + 1)} for r in range(rounds)}
    return cached


def frames_lost(tap: Tap, rounds: int) -> list[int]:
    """Per round, frames the source sent that the sampler never decided on (lost in a killed stage)."""
    decided = Counter(d["round"] for d in tap.decisions)
    return [FRAMES - decided[r] for r in range(rounds)]


def not_in_cache(tap: Tap, storage, rounds: int) -> list[int]:
    """Per round, frames the sampler decided to cache that are not in the round's cache (lost with
    a killed cache writer; refused over N_cache, which a restarted sampler once caused)."""
    caches = layout.cache_dir(storage, "local") / "sampler"
    out = []
    for r in range(rounds):
        held = {it.frame_id for it in read_round_cache(caches / f"round-{r:05d}.mcap")}
        out.append(
            len({d["frame_id"] for d in tap.decisions if d["round"] == r and d["cached"]} - held)
        )
    return out


def figures(name: str, restart_s: dict, run_s: float, lost: list[int], uncached: list[int]) -> None:
    print(
        f"\n[{name}] run {run_s:.0f} s; restart (kill -9 to 'up' again): "
        + ", ".join(f"{s} {t:.1f} s" for s, t in restart_s.items())
        + f"; per round, frames never decided: {lost}, cached decisions not in the cache: {uncached}"
    )


@pytest.mark.integration
def test_kill_9_of_each_stage_mid_round(tmp_path, router_endpoint):
    """One run, one kill per round: the robot's stages in rounds 0-4, then the cloud's. In the
    cache writer's round the sampler is killed first, and the writer as soon as the sampler is up
    again: the restarted sampler's re-closes of replayed rounds once pushed the round's own end
    marker out of the history the restarted writer is handed (issue 24, item 2)."""
    robot = ["source", "inference", "sampler", "cache", "uploader"]
    cloud = ["annotator", "trainer", "tuner"]
    victims = robot + cloud  # round r kills victims[r]
    rounds = len(victims)
    overrides = [
        f"storage.root={tmp_path}",
        f"zenoh.router.listen=[{router_endpoint}]",
        f"rounds.count={rounds}",
        f"rounds.frames_per_round={FRAMES}",
        "stages.trainer.params.epochs=4",  # a fine-tune long enough to be killed in the middle
        *SMALL,
    ]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    started = time.monotonic()
    run = launcher(overrides)
    tap = Tap(router_endpoint, topo)
    restart_s, at_kill, journal_before = {}, {}, set()
    cache_round, trainer_round = victims.index("cache"), victims.index("trainer")
    part = layout.cache_dir(tmp_path, "local") / "sampler" / f"round-{cache_round:05d}.mcap.part"

    def snapshot_journal() -> None:
        """What the killed writer had journaled, before its successor writes."""
        if part.exists():
            journal_before.update(it.frame_id for it in read_journal(part)[0])

    try:
        for r, victim in enumerate(victims):
            if victim in ("uploader", "annotator"):  # mid-upload of the round's cache
                assert wait_for(lambda: tap.acks[r] >= 5, timeout=300), run.out[-3000:]
            elif victim == "trainer":  # while it fine-tunes on the round before's harvest
                fine_tune = f"v{r + 1} [#####"  # its first epoch is logged
                assert wait_for(lambda: logged(run.out, "trainer", "INFO", fine_tune), 300), (
                    run.out[-3000:]
                )
            else:  # during the round's frames
                assert wait_for(lambda: mid_frames(tap, r), timeout=300), run.out[-3000:]
            at_kill[victim] = tap.seq[r]
            if victim == "cache":  # restarts in quick succession
                restart_s["sampler again"] = kill(run, "sampler")
            restart_s[victim] = kill(
                run, victim, then=snapshot_journal if victim == "cache" else None
            )
            if victim in ("source", "inference", "sampler", "cache"):
                assert at_kill[victim] < FRAMES - 1, (
                    f"{victim}: round {r}'s frames were over at the kill"
                )
        code = run.wait(timeout=900)
        run_s = time.monotonic() - started
    finally:
        tap.close()
        run.kill()
    out = every_victim_restarted_once(run, code, victims)
    resumed = log_line("source", "WARNING", r"restarted: resuming round 0 at frame (\d+)").search(
        out
    )
    # not round 0's frame 0 again: the frame it was at ("killed at frame ~450 ..., it resumed there")
    assert resumed and int(resumed.group(1)) >= max(FRAMES // 3, at_kill["source"]), (
        at_kill,
        out[-3000:],
    )
    assert (
        f"round {cache_round}: resumed from a previous run with {len(journal_before)} items" in out
        or not journal_before
    )
    # the fine-tune was cut short: the restarted trainer took up the model before it
    resumed_model = f"resumed model v{trainer_round} (through round {trainer_round - 1})"
    assert logged(out, "trainer", "INFO", resumed_model), out[-3000:]
    check_the_harvest(tmp_path, rounds, tap, out)
    final = layout.round_cache_path(layout.cache_dir(tmp_path, "local"), "sampler", cache_round)
    assert journal_before <= {it.frame_id for it in read_round_cache(final)}, (
        "the kill lost journaled items"
    )
    # The source holds while a stage of the frame path is down, and is paced by the sampler's
    # decisions: a kill loses at most the window in flight, not the two thirds of the round to come.
    lost, uncached = frames_lost(tap, rounds), not_in_cache(tap, tmp_path, rounds)
    figures("kills", restart_s, run_s, lost, uncached)
    window = topo.stages["source"].params.window
    assert max(lost) <= window, lost
    # docs/design.md: "Lost: only what was in flight to the killed stage — for the source, the
    # frames it had noted but not yet sent ..., at most one pacing window for inference and for the
    # sampler ..., 5–8 cached frames for the cache writer". The source's frames that answer one
    # batch of decisions go out together after it, so a kill can take up to a window of them too.
    assert uncached[cache_round] <= 20, uncached
    # "... every cached decision of its round is in the cache" (the sampler's round included)
    assert [n for r, n in enumerate(uncached) if r != cache_round] == [0] * (rounds - 1), uncached
    # "... nothing on the cloud side": the robot never noticed the cloud's kills
    assert lost[len(robot) :] == [0] * len(cloud), lost
    assert max(restart_s.values()) <= RESTART_MAX_S, restart_s
    assert "missed the deadline" not in out, out[-3000:]  # no round waited out deadline_s
    assert run_s <= RUN_MAX_S, run_s  # "Runtime: 60–93 s for the eight rounds"


def with_a_priority_sampler(tmp_path, budget: int, queue: int):
    """The default topology with its sampler caching every frame until its N_cache (`budget`) is spent
    (θ = 0 on the entropy score: every frame passes, so only the budget says no), and a priority-queue
    sampler `pq` (the `queue` most uncertain frames) with a cache writer of its own."""
    text = (ROOT / "topology.yaml").read_text()
    for old, new in [
        (
            "ready: [inference.ready, sampler.ready]",
            "ready: [inference.ready, sampler.ready, pq.ready]",
        ),
        (
            "params: {policy: threshold, targets: [3], cache_size: 40, threshold: 0.5}",
            f"params: {{policy: threshold, score: entropy, targets: [3], cache_size: {budget}, threshold: 0}}",
        ),
    ]:
        assert old in text
        text = text.replace(old, new)
    text += f"""  pq:
    kind: sampler
    params: {{policy: priority, score: entropy, targets: [3], cache_size: {queue}}}
    inputs: {{predictions: inference.predictions, rounds: inference.rounds, params: tuner.params}}
  pq_cache:
    kind: cache_writer
    inputs: {{frames: source.frames, decisions: pq.decisions, rounds: pq.rounds}}
"""
    path = tmp_path / "two-samplers.yaml"
    path.write_text(text)
    return path


def most_held(decisions: list[dict]) -> int:
    """The most frames a round's cache was asked to hold at once: cached decisions less evictions, in order."""
    held = most = 0
    for d in sorted(decisions, key=lambda d: d["seq"]):
        held += d["cached"] - (d["evicts"] is not None)
        most = max(most, held)
    return most


@pytest.mark.integration
def test_a_sampler_killed_mid_round_goes_on_with_the_rounds_budget(tmp_path, router_endpoint):
    """kill -9 of the threshold sampler with part of its budget spent (round 0), then of the priority
    sampler with its queue full (round 1): each restart goes on with the round's N_cache as noted, so
    the round's cached decisions before and after the kill never ask for more than N_cache frames."""
    # The threshold sampler's budget spans half the round: the kill, a third into it as the tap sees
    # it, lands before it is spent although the sampler runs on while the tap catches up.
    frames, size = 600, {"sampler": 300, "pq": 100}
    path = with_a_priority_sampler(tmp_path, size["sampler"], size["pq"])
    overrides = [
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{router_endpoint}]",
        "rounds.count=2",
        f"rounds.frames_per_round={frames}",
        "stages.trainer.params.epochs=2",
        *SMALL_TRAINER,
    ]
    topo = topology.load(path, overrides)
    started = time.monotonic()
    run = launcher(overrides, path)
    tap = Client(router_endpoint)  # waits for the launcher's router
    decisions = tap.listen(keys.pipeline_wildcard(topo.pipeline, "decisions"), schemas.DECISION)

    def of(arm: str, r: int, resent: bool = False) -> list[dict]:
        return [
            d
            for d in list(decisions)
            if d["sampler"] == arm and d["round"] == r and d.get("resent", False) == resent
        ]

    restart_s = {}
    try:
        for arm, due in (
            ("sampler", lambda: sum(d["cached"] for d in of("sampler", 0)) >= size["sampler"] // 3),
            ("pq", lambda: len(of("pq", 1)) >= frames // 3),
        ):
            assert wait_for(due, timeout=300), run.out[-3000:]
            restart_s[arm] = kill(run, arm)
        code = run.wait(timeout=600)
        run_s = time.monotonic() - started
    finally:
        tap.close()
        run.kill()
    out = run.out
    assert code == 0, out[-4000:]
    resumed = {
        arm: tuple(int(g) for g in m.groups())
        for arm in ("sampler", "pq")
        if (
            m := log_line(
                arm,
                "WARNING",
                r"restarted: round (\d+) goes on after (\d+) frames decided, "
                r"(\d+) cached \((\d+) evicted\)",
            ).search(out)
        )
    }
    assert set(resumed) == {"sampler", "pq"}, out[-3000:]
    for arm, (_, seen, _, _) in resumed.items():
        assert seen < frames - 1, f"{arm}: its round's frames were over at the kill"
    r0, seen, cached, evicted = resumed["sampler"]
    assert r0 == 0 and 0 < cached < size["sampler"] and evicted == 0, (
        resumed
    )  # killed with budget to spend
    r1, seen, cached, evicted = resumed["pq"]
    assert r1 == 1 and cached - evicted == size["pq"] and evicted > 0, (
        resumed
    )  # ... and with the queue full

    report = json.loads((tmp_path / "run" / "report.json").read_text())
    caches = layout.cache_dir(tmp_path / "run", "local")
    overspent, in_flight, caught = {}, {}, {}
    for arm, writer, r in (("sampler", "cache", 0), ("pq", "pq_cache", 1)):
        assert f"[launch] stage {arm} exited with -9; restart 1/3 in 1.0 s" in out
        mine = of(arm, r)
        assert len({d["frame_id"] for d in mine}) == len(mine), "a frame decided twice"
        overspent[arm] = most_held(mine) - size[arm]
        assert overspent[arm] <= 0, (
            f"{arm} asked round {r}'s cache for {overspent[arm]} frames over N_cache"
        )
        # The restart sent the round's cached decisions again, those the kill caught unsent among them
        resent = {d["frame_id"] for d in of(arm, r, resent=True)}
        assert len(resent) == resumed[arm][2], (arm, len(resent), resumed[arm])
        caught[arm] = len(resent - {d["frame_id"] for d in mine})
        # The marker counts the whole round, the frames decided before the kill included. A decision
        # noted but still in the killed process's send queue went out again with the restart.
        info = report["rows"][str(r)]["sampler"][arm]
        assert info["seen"] + info["lost"] == frames and info["cached"] == size[arm], info
        items = read_round_cache(layout.round_cache_path(caches, arm, r))
        missing = log_line(writer, "WARNING", rf"round {r}: (\d+) cached frames never arrived")
        missing = missing.search(out)
        in_flight[arm] = int(missing.group(1)) if missing else 0
        assert (len(items), in_flight[arm]) == (size[arm], 0), arm
    print(
        f"\n[sampler kills] run {run_s:.0f} s; restart (kill -9 to 'up' again): "
        + ", ".join(f"{s} {t:.1f} s" for s, t in restart_s.items())
        + f"; at the restart (round, frames decided, cached, evicted): {resumed}; frames over N_cache: "
        f"{overspent}; cached decisions the kill caught unsent: {caught}"
    )
    # docs/design.md, kill -9 of a sampler: "the writer refused nothing, and every cache came out
    # full (43–46 s a run ...). A decision still in the killed process's send queue is lost to
    # everyone ... at most one batch (inference's `batch_max`, 32)"
    assert "over_max_items" not in out, "the cache writer refused frames over N_cache"
    # one put carries the decisions of one batch of predictions: at most that is in flight
    assert max(caught.values()) <= Inference.Params().batch_max, caught
    assert max(restart_s.values()) <= RESTART_MAX_S, restart_s
    assert "missed the deadline" not in out, out[-3000:]  # no round waited out deadline_s
    assert run_s <= RUN_MAX_S, run_s


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_the_router_restarts_mid_round_and_the_loop_goes_on(tmp_path, mode):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rounds, outage_s = 3, 3.0
    overrides = [
        f"storage.root={tmp_path}",
        "zenoh.router.embedded=false",
        f"zenoh.connect=[{endpoint}]",
        f"zenoh.mode={mode}",
        f"rounds.count={rounds}",
        f"rounds.frames_per_round={FRAMES}",
        "stages.trainer.params.epochs=2",
        *SMALL,
    ]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    router = start_router(endpoint)
    started = time.monotonic()
    run = launcher(overrides)
    tap = Tap(endpoint, topo)
    try:
        assert wait_for(lambda: mid_frames(tap, 1), timeout=300), run.out[-3000:]
        router.kill()  # kill -9: no goodbye to anyone
        router.wait()
        down_at = time.monotonic()
        time.sleep(outage_s)
        router = start_router(endpoint)
        code = run.wait(timeout=900)
        run_s = time.monotonic() - started
    finally:
        tap.close()
        run.kill()
        router.terminate()
        router.wait(timeout=10)
    out = run.out
    assert code == 0, out[-4000:]
    assert " exited with " not in out, "a stage died with the router"
    report = json.loads((tmp_path / "report.json").read_text())
    assert sorted(int(r) for r in report["rows"]) == list(range(-1, rounds)), out[-3000:]
    caches = layout.round_caches(layout.cache_dir(tmp_path, "local") / "sampler")
    harvested = {content_hash(it.image) for c in caches for it in read_round_cache(c)}
    db = sqlite3.connect(layout.database_path(tmp_path))
    stored = [i for (i,) in db.execute("SELECT id FROM items WHERE round >= 0")]
    db.close()
    assert len(caches) == rounds and sorted(stored) == sorted(harvested)
    holding = log_line("source", "WARNING", r"round 1: holding at frame \d+: .*not on the bus")
    held = re.search(r"round 1: .* back after ([\d.]+) s", out)
    seen = int(log_line("sampler", "INFO", r"round 1: (\d+) frames seen").search(out).group(1))
    print(
        f"\n[router restart, {mode}] run {run_s:.0f} s; router down {outage_s:.0f} s in round 1;"
        f" the source held {held.group(1) if held else 0} s; round 1 lost {FRAMES - seen} frames; the run "
        f"finished {time.monotonic() - down_at:.0f} s after the router went down"
    )
    # docs/design.md, the router restarts: "In peer mode nothing notices ... In client mode ... the
    # source held for 7.0 s (3 s down, ~4 s to reconnect ...), round 1 lost 64–88 frames in flight
    # ... (31–49 s peer, 47–77 s client)"
    if mode == "client":  # every link went through the router: the source noticed, held, went on
        assert holding.search(out), out[-3000:]
        assert held and outage_s <= float(held.group(1)) <= 30, out[-3000:]
        assert FRAMES - seen <= 2 * topo.stages["source"].params.window, seen
    else:
        assert not holding.search(out) and seen == FRAMES, (seen, out[-3000:])
    assert run_s <= RUN_MAX_S, run_s


def test_a_restarted_tuner_answers_a_model_again_with_the_theta_it_published(tmp_path, bus):
    """θ v(k+1) answers model v k. Samplers ignore a version they already hold, so a tuner restarted
    after the dataset grew must not refit model v k and put another θ under v(k+1): a sampler that
    (re)starts later would get that one. Killed and restarted within the run, it publishes the same."""
    overrides = [
        f"storage.root={tmp_path}",
        *bus.overrides,
        "stages.tuner.params.min_per_class=1000",
    ]  # fit on train + val: every item counts
    topo = topology.load(ROOT / "topology.yaml", overrides)
    torch.manual_seed(0)
    model = perception.build("small_cnn", 4)
    with torch.no_grad():
        model.head.weight.mul_(20)  # confidences spread wider than an untrained model's
    rng = np.random.default_rng(0)
    brightness = rng.integers(0, 256, size=(120, 1, 1, 1))
    images = np.clip(brightness + rng.integers(-10, 11, size=(120, 32, 32, 3)), 0, 255).astype(
        np.uint8
    )
    conf = perception.predict(model, images)[1][:, 3]
    order = np.argsort(conf)
    dataset = Dataset(layout.database_path(tmp_path))
    # labelled so that the targets are the frames the model is surest of: a fit with a clear boundary
    first = order[::2]
    dataset.bootstrap(images[first], np.where(conf[first] > np.median(conf), 3, 0))

    def start_tuner(run_id: str, *more: str) -> Running:
        return start_stage("tuner", overrides, "--run-id", run_id, *more)

    params_key = topo.stages["tuner"].outputs["params"]
    got = bus.listen(params_key, schemas.PARAMS, "state")
    model_pub = bus.publisher(topo.stages["trainer"].outputs["model"], "state")
    payload = perception.model_to_bytes(model, "small_cnn", {"num_classes": 4}, {})
    model_pub.put(encode(schemas.MODEL, **make.model(version=1, payload=payload)))
    tuner = start_tuner("one-run")
    try:
        assert wait_for(lambda: got, timeout=120), "no θ for model v1"
        published = got[0]
        assert published["version"] == 2 and published["fit"]["fallback"] is None, published
        # the dataset grows before the next model (a round harvested): more targets, less sure ones
        rest = order[1::2]
        dataset.bootstrap(images[rest], np.where(conf[rest] > np.quantile(conf, 0.2), 3, 0))
        tuner.kill()
        tuner = start_tuner("one-run", "--restart", "1")
        assert wait_for(lambda: len(got) > 1, timeout=120), "the restarted tuner published nothing"
        time.sleep(1.0)  # anything else it would publish for the replayed model v1
        late = bus.listen(params_key, schemas.PARAMS, "state")  # as a sampler starting now
        assert wait_for(lambda: late, timeout=10)
        for msg in got[1:] + late:
            assert (msg["version"], msg["threshold"]) == (2, published["threshold"]), (
                published,
                msg,
            )
        tuner.kill()
        out = tuner.out
        assert (
            f"model v1 answered before: published θ v2 = {published['threshold']:.4f} again" in out
        ), out[-3000:]

        # Another run on the same database (its model registry resumed) answers alike: θ v2 is
        # recorded beside the models, not in the run.
        answered = len(got)
        tuner = start_tuner("another-run")
        assert wait_for(lambda: len(got) > answered, timeout=120), (
            "the new run's tuner published nothing"
        )
        assert got[-1]["threshold"] == published["threshold"]
        tuner.kill()
        # With no θ recorded, a fit on the grown dataset is another θ: what the restart above would
        # have published without the record.
        db = Database(layout.database_path(tmp_path))
        db.execute("DELETE FROM thresholds")
        db.close()
        answered = len(got)
        tuner = start_tuner("a-third-run")
        assert wait_for(lambda: len(got) > answered, timeout=120), "the refit published nothing"
        refit = got[-1]
        assert refit["version"] == 2 and refit["threshold"] != published["threshold"], (
            published,
            refit,
        )
    finally:
        tuner.kill()
        dataset.close()
    print(
        f"\n[tuner restart] θ v2 = {published['threshold']:.4f} before and after the restart; "
        f"a refit on the grown dataset: {refit['threshold']:.4f}"
    )
    # docs/design.md, the tuner restarts: "the restart published θ v2 = 0.2090 again; a fresh fit
    # on the grown dataset gives 0.2046"
    assert round(published["threshold"], 4) == 0.2090, published
    assert round(refit["threshold"], 4) == 0.2046, refit
