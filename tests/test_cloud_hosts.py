"""The cloud spread over hosts with no shared files (docs/examples/cloud-hosts.yaml): two labelling
hosts with a person at each page, a trainer's host, a tuner's host and the robot, each a network
namespace with its own launcher and storage root, sharing a real PostgreSQL server and the Zenoh
router on labels-1. The trainer and the tuner are killed (-9) mid-round and the trainer's host is
cut off for 30 s; the run completes with every round, each cached item labelled once by one of the
two people and in the training set once, and every model version saved once."""

import functools
import os
import re
import signal
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import LAUNCHER, ROOT, Running, sets, wait_for
from netns import Hosts
from pgserver import PostgresServer
from test_faults import dead

from harvestnet.storage import layout
from harvestnet.storage.database import Database
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.models import ModelRegistry
from harvestnet.storage.round_cache import read_round_cache

EXAMPLE = ROOT / "docs" / "examples" / "cloud-hosts.yaml"
HOSTS = ["labels-1", "labels-2", "robot", "gpu", "tuning"]  # labels-1: the bridge, router, database
ROUNDS = 4
CUT_S = 30
SMALL = [
    f"rounds.count={ROUNDS}",
    "rounds.frames_per_round=200",
    "stages.sampler.params.cache_size=8",
    "stages.trainer.params.epochs_bootstrap=3",
    "stages.trainer.params.epochs=2",
    "stages.trainer.params.bootstrap_per_class=40",
    "stages.trainer.params.test_per_class=30",
]


def harvest(robot_root: Path) -> dict[str, int]:
    """Every cached item on the robot: content hash -> round."""
    caches = layout.cache_dir(robot_root, "robot") / "sampler"
    return {
        content_hash(it.image): layout.round_of(path)
        for path in layout.round_caches(caches)
        for it in read_round_cache(path)
    }


def first_line(running: Running, text: str) -> float:
    """When the first line holding `text` was read (time.monotonic())."""
    return next(t for t, line in list(running.lines) if text in line)


def kill_stage(launcher: Running, stage: str) -> None:
    """SIGKILL the stage's process (the namespaces share this machine's pids); wait for its restart."""
    victim = launcher.pids()[stage]
    starts = len(launcher.ups(stage))
    os.kill(victim, signal.SIGKILL)
    assert wait_for(lambda: dead(victim), timeout=10)
    assert wait_for(lambda: len(launcher.ups(stage)) > starts, timeout=240), launcher.out[-3000:]


@pytest.mark.integration
def test_cloud_stages_on_hosts_of_their_own_survive_kills_and_a_partition(tmp_path):
    with Hosts(HOSTS) as hosts:
        hub = hosts.addr["labels-1"]
        server = PostgresServer(host=hub, prefix=["ip", "netns", "exec", hosts.ns["labels-1"]])
        try:
            url = server.new_database()
            roots = {h: tmp_path / h for h in HOSTS}
            more = [*SMALL, f"zenoh.router.listen=[tcp/{hub}:7447]", f"storage.database={url}"]

            def start(host: str) -> Running:
                argv = [*LAUNCHER, str(EXAMPLE), "--host", host]
                argv += sets([*more, f"storage.root={roots[host]}"])
                return Running(*argv, python=functools.partial(hosts.python, host))

            started = time.monotonic()
            launchers = {"labels-1": start("labels-1")}
            launchers["labels-1"].expect("embedded Zenoh router listening", 60)
            for host in HOSTS[1:]:
                launchers[host] = start(host)
            people = {
                host: hosts.python(
                    host,
                    str(ROOT / "tests" / "web_person.py"),
                    str(roots[host] / "cloud" / f"annotator-{host[-1]}.url"),
                    str(tmp_path / f"{host}.labelled"),
                )
                for host in ("labels-1", "labels-2")
            }
            gpu, tuning = launchers["gpu"], launchers["tuning"]
            try:
                # the trainer killed in round 1 (model v1 out), the tuner in round 2
                gpu.expect("model v1 (through round 0)", 300)
                kill_stage(gpu, "trainer")
                gpu.expect("resumed model v1 (through round 0) from postgresql://", 120)
                gpu.expect("model v2 (through round 1)", 300)
                tuning.expect("θ v3 = ", 120)
                # the trainer's host cut off before round 2's harvest is labelled: its labels wait
                # on the bus; meanwhile the tuner is killed: restarted, it is handed model v2 again
                # once the trainer is back, and answers with the θ v3 recorded, never a second fit
                hosts.cut("gpu")
                cut_at = time.monotonic()
                kill_stage(tuning, "tuner")
                time.sleep(max(0.0, CUT_S - (time.monotonic() - cut_at)))
                hosts.heal("gpu")
                healed_at = time.monotonic()
                assert gpu.proc.wait(timeout=400) == 0, gpu.out[-4000:]
                for host in ("labels-1", "labels-2", "tuning"):
                    assert launchers[host].proc.wait(timeout=60) == 0, launchers[host].out[-3000:]
                run_s = time.monotonic() - started
            finally:
                for running in launchers.values():
                    running.stop()
                for person in people.values():
                    person.kill()
            robot_items = harvest(roots["robot"])
            # the server through its socket: this process is outside the namespaces
            where = server.socket_url(url.rsplit("/", 1)[1])
            db = Database(where)
            rows = db.execute(
                "SELECT id, round, annotator FROM items WHERE source = 'harvest'"
            ).fetchall()
            thresholds = db.execute("SELECT model_version FROM thresholds ORDER BY 1").fetchall()
            train_count = db.execute("SELECT COUNT(*) FROM items WHERE split = 'train'").fetchone()[
                0
            ]
            db.close()
            registry = ModelRegistry(where)
            versions = registry.versions()
            last_meta = registry.load(versions[-1])[1]
            registry.close()
        finally:
            server.close()

    out = {h: r.out for h, r in launchers.items()}
    assert "all rounds complete" in out["gpu"], out["gpu"][-3000:]
    assert "[launch] stage trainer exited with -9; restart 1/3" in out["gpu"]
    assert "[launch] stage tuner exited with -9; restart 1/3" in out["tuning"]
    fits = Counter(m.group(1) for m in re.finditer(r"for model v(\d+) \(fitted", out["tuning"]))
    assert set(fits.values()) == {1}, fits  # each model fitted once, whatever the kill met
    again = "model v2 answered before: published θ v3" in out["tuning"]
    # the trainer heard round 2's labels, sent while it was cut off, once back
    assert first_line(gpu, "model v3 (through round 2)") > healed_at
    assert not (roots["gpu"] / "cloud").exists(), "the trainer's host keeps no model or dataset"
    # every round, as on one host; each model version saved once, none reused after the kill
    assert versions == list(range(ROUNDS + 1)), versions
    assert [v for (v,) in thresholds] == list(range(ROUNDS + 1))
    # each cached item labelled once, by one of the two people, and in the dataset once
    ids = [i for i, *_ in rows]
    assert len(ids) == len(set(ids)) and set(ids) == set(robot_items), (
        len(ids),
        len(robot_items),
    )
    assert {i: r for i, r, *_ in rows} == robot_items
    by_person = {h: (tmp_path / f"{h}.labelled").read_text().split() for h in people}
    assert set(by_person["labels-1"]).isdisjoint(by_person["labels-2"])
    assert set(by_person["labels-1"]) | set(by_person["labels-2"]) == set(ids)
    annotators = Counter(a for _, _, a in rows)
    assert set(annotators) == {"web:annotator-1", "web:annotator-2"}, annotators
    # the last model trained on the whole training split (D^0 and every harvested train item)
    assert last_meta["metrics"]["n_train"] == train_count
    print(
        f"\n[cloud hosts] {ROUNDS} rounds on 5 hosts in {run_s:.0f} s; {len(ids)} items, each once, "
        f"labelled {annotators['web:annotator-1']} at labels-1 and {annotators['web:annotator-2']} "
        f"at labels-2; trainer and tuner killed, the trainer's host cut {CUT_S} s "
        f"(model v3 {first_line(gpu, 'model v3 (') - healed_at:.1f} s after the heal), "
        f"models v0-v{versions[-1]} each once; the restarted tuner "
        f"{'answered model v2 again with its θ v3' if again else 'was handed model v3 first'}"
    )
