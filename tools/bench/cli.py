"""harvestnet-bench: every sampler arm through the real pipeline, on the same stream, round by round.

    harvestnet-bench SPEC.yaml [--seeds 0 1 2] [--arms harvestnet random ...] [--rounds R]
                     [--frames-per-round N] [--cache-size N] [--data DIR --target NAME] [--set k=v] [--out DIR]

For each seed, f^0 is trained once on D^0 (Algorithm 1, line 2) and every arm starts from it; each
arm then runs `harvestnet-launch` on its own topology (spec.py): eight stage processes over
Zenoh in lockstep rounds, its own cache, dataset, models and thresholds. The bench listens on each
run's bus for what the paper's figures need (every frame's score and truth, the bytes seen) and
reads the rest from the run's report and storage. Finished runs are kept: run the command again
and it goes on with what is missing. Output in OUT (default bench-out/<name>): results.json,
report.md, PNG plots (report.py).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sqlite3
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import MalformedMessage, decode_all
from harvestnet.bus.session import open_router, subscribe, zenoh_config
from harvestnet.storage import layout
from harvestnet.storage.models import ModelRegistry
from harvestnet.tools.bench import report as bench_report
from harvestnet.tools.bench import retrain as bench_retrain
from harvestnet.tools.bench import spec as bench_spec
from harvestnet.tools.bench.common import free_endpoint, write_topology
from harvestnet.tools.console import add_version

BOOTSTRAP_POLL_S = 0.5
PORT_ATTEMPTS = 3


def say(line: str) -> None:
    print(f"[bench] {line}", flush=True)


def _holds_f0(storage: Path) -> bool:
    """The storage root's cloud database holds model v0 (the trainer saved f^0)."""
    if not layout.database_path(storage).is_file():
        return False
    registry = ModelRegistry(layout.database_path(storage))
    try:
        return 0 in registry.versions()
    finally:
        registry.close()


class Bench:
    def __init__(
        self, spec: bench_spec.BenchSpec, base: Path, out: Path, f0_root: Path | None = None
    ):
        """`f0_root`: where each seed's f^0 lives (default `out`); a budget sweep shares one."""
        self.spec, self.base, self.out = spec, base, out
        self.f0_root = f0_root or out
        self.classes = bench_spec.class_names(spec, base)
        self.targets = bench_spec.target_indices(spec, self.classes)

    def _topology(self, seed: int, arm: str, folder: Path) -> Path:
        topo = bench_spec.topology_for(
            self.spec,
            self.base,
            self.targets,
            seed=seed,
            arm=arm,
            storage=folder / "storage",
            endpoint=free_endpoint(),
        )
        return write_topology(folder / "topology.yaml", topo, "written by harvestnet-bench")

    def run(self) -> dict:
        runs: dict[int, dict[str, dict]] = {}
        total, done = len(self.spec.seeds) * len(self.spec.arms), 0
        for seed in self.spec.seeds:
            runs[seed] = {}
            for arm in self.spec.arms:
                folder = self.out / "runs" / f"seed-{seed}" / arm
                result = folder / "result.json"
                if result.exists():
                    runs[seed][arm] = json.loads(result.read_text())
                    say(f"seed {seed} {arm}: kept from an earlier run ({result})")
                else:
                    f0 = self._bootstrap(seed)
                    say(
                        f"seed {seed} {arm} ({done + 1}/{total}): running {self.spec.rounds} rounds "
                        f"of {self.spec.frames_per_round} frames"
                    )
                    runs[seed][arm] = self._run_arm(seed, arm, folder, f0)
                    result.write_text(json.dumps(runs[seed][arm]))
                if self._retrain(seed, arm, folder, runs[seed][arm]):
                    result.write_text(json.dumps(runs[seed][arm]))
                done += 1
        return runs

    def _retrain(self, seed: int, arm: str, folder: Path, result: dict) -> bool:
        """Add the retrainings of the final model the spec asks for and the run lacks; True if any."""
        have = result.get("retrained", [])
        missing = self.spec.retrain_seeds - len(have)
        if missing <= 0:
            return False
        say(f"seed {seed} {arm}: retraining the final model {missing} more time(s)")
        have = result["retrained"] = have + bench_retrain.retrain_final(
            folder / "topology.yaml", missing, first=len(have), storage=folder / "storage"
        )
        f1 = [m["target_f1"] for m in [result["metrics"][-1], *have]]
        say(
            f"seed {seed} {arm}: final target F1 {f1[0]:.3f}; retrained {', '.join(f'{x:.3f}' for x in f1[1:])}"
        )
        return True

    # ---- f^0, once per seed ----
    def _bootstrap(self, seed: int) -> Path:
        """Train f^0 on D^0 with the trainer stage alone; every arm of the seed starts from a copy."""
        folder = self.f0_root / "runs" / f"seed-{seed}" / "f0"
        storage = folder / "storage"
        if _holds_f0(storage):
            return storage
        shutil.rmtree(folder, ignore_errors=True)
        path = self._topology(seed, "harvestnet", folder)
        topo = topology.load(path)
        say(f"seed {seed}: training f^0 on D^0 (shared by every arm)")
        started = time.monotonic()
        router = open_router(topo)
        log = open(folder / "trainer.log", "w")
        proc = subprocess.Popen(
            [sys.executable, "-m", "harvestnet.stages", str(path), "trainer"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            while not _holds_f0(storage):
                if proc.poll() is not None:
                    raise RuntimeError(
                        f"the trainer exited with {proc.returncode} before f^0; see {log.name}"
                    )
                time.sleep(BOOTSTRAP_POLL_S)
        finally:
            proc.terminate()
            proc.wait(timeout=60)
            log.close()
            router.close()
        say(f"seed {seed}: f^0 ready in {time.monotonic() - started:.0f} s")
        return storage

    # ---- one arm ----
    def _run_arm(self, seed: int, arm: str, folder: Path, f0: Path) -> dict:
        for attempt in range(1, PORT_ATTEMPTS + 1):
            shutil.rmtree(folder, ignore_errors=True)
            path = self._topology(seed, arm, folder)
            topo = topology.load(path)
            storage = topo.storage_root
            _copy_cloud(f0, storage)
            tap = Tap(topo, self.targets)
            started = time.monotonic()
            with open(folder / "launch.log", "w") as log:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "harvestnet.tools.launch", str(path)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
                tap.start(lambda line: say(f"seed {seed} {arm}: {line}"))
                try:
                    code = proc.wait(timeout=self.spec.rounds * self.spec.deadline_s + 600)
                finally:
                    if proc.poll() is None:
                        proc.terminate()
                        proc.wait(timeout=60)
                    tap.stop()
            # the free port we picked was taken before the router bound it (a busy machine): another one
            if (
                code != 0
                and "the port is taken" in (folder / "launch.log").read_text()
                and attempt < PORT_ATTEMPTS
            ):
                say(f"seed {seed} {arm}: the router's port was taken meanwhile; again on another")
                continue
            break
        if code != 0 or not (storage / "report.json").exists():
            raise RuntimeError(
                f"seed {seed} {arm}: the pipeline exited with {code}; see {folder / 'launch.log'}"
            )
        result = collect(storage, tap, self.targets)
        result["wall_s"] = round(time.monotonic() - started, 1)
        last = result["metrics"][-1]
        say(
            f"seed {seed} {arm}: done in {result['wall_s']:.0f} s; target F1 {result['metrics'][0]['target_f1']:.3f} "
            f"(f^0) -> {last['target_f1']:.3f}, {sum(r['cached'] for r in result['rounds'])} cached, "
            f"{sum(r['targets_cached'] for r in result['rounds'])} targets"
        )
        return result


def _copy_cloud(f0: Path, storage: Path) -> None:
    """D^0, the test set and f^0 of the seed (the f0 run's whole cloud database), by SQLite's
    backup: consistent even if a WAL is left."""
    layout.database_path(storage).parent.mkdir(parents=True, exist_ok=True)
    src, dst = (
        sqlite3.connect(layout.database_path(f0)),
        sqlite3.connect(layout.database_path(storage)),
    )
    try:
        src.backup(dst)
    finally:
        src.close()
        dst.close()


class Tap:
    """What the figures need from a run's bus: per round, each frame's score (as the arm's sampler
    scored it), its truth, and the bytes of every frame the source sent."""

    def __init__(self, topo, targets: list[int]):
        self.topo, self.targets = topo, targets
        self.truth: dict[str, int | None] = {}
        self.scores: dict[int, list[tuple[str, float, bool]]] = defaultdict(
            list
        )  # round -> (frame, score, cached)
        self.frame_bytes: dict[int, int] = defaultdict(int)
        self.frames: dict[int, int] = defaultdict(int)
        self.malformed = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def start(self, progress) -> None:
        self._thread = threading.Thread(target=self._listen, args=(progress,), daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _listen(self, progress) -> None:
        import zenoh

        cfg = zenoh_config(self.topo, "local")
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("listen/endpoints", "[]")
        session = None
        while session is None and not self._stop.is_set():
            try:
                session = zenoh.open(cfg)
            except zenoh.ZError:  # the launcher's router is not up yet
                self._stop.wait(0.1)
        if session is None:
            return
        st = self.topo.stages
        handlers = [
            (st["source"].outputs["frames"], schemas.FRAME, self._on_frame),
            (st["inference"].outputs["predictions"], schemas.PREDICTION, self._on_prediction),
            (st["sampler"].outputs["decisions"], schemas.DECISION, self._on_decision),
            (
                st["trainer"].outputs["metrics"],
                schemas.METRICS,
                lambda m: progress(
                    f"model v{m['model_version']} (through round {m['through_round']}): "
                    f"target F1 {m['values']['target_f1']:.3f}, "
                    f"accuracy {m['values']['accuracy']:.3f}"
                ),
            ),
        ]
        subs = [
            subscribe(session, key, "stream", self._decoding(schema, handler))
            for key, schema, handler in handlers
        ]
        self._stop.wait()
        for sub in subs:
            sub.undeclare()
        session.close()

    def _decoding(self, schema, handler):
        def on_payload(_key: str, payload: bytes) -> None:
            try:
                messages, malformed = decode_all(payload, schema)
            except MalformedMessage as exc:
                messages, malformed = [], [exc]
            with self._lock:
                self.malformed += len(malformed)
                for msg in messages:
                    handler(msg)

        return on_payload

    def _on_frame(self, m: dict) -> None:
        self.frames[m["round"]] += 1
        self.frame_bytes[m["round"]] += len(m["image"])

    def _on_prediction(self, m: dict) -> None:
        self.truth[m["frame_id"]] = m["truth"]

    def _on_decision(self, m: dict) -> None:
        self.scores[m["round"]].append((m["frame_id"], float(m["score"]), bool(m["cached"])))

    def per_round(self, rounds: int) -> list[dict]:
        with self._lock:
            out = []
            for r in range(rounds):
                rows = [(s, c, self.truth.get(f)) for f, s, c in self.scores[r]]
                target = [t is not None and t in self.targets for _, _, t in rows]
                out.append(
                    {
                        "frames_tapped": self.frames[r],
                        "frame_bytes": self.frame_bytes[r],
                        "scores": [s for s, _, _ in rows],
                        "is_target": target,
                        "score_cached": [c for _, c, _ in rows],
                    }
                )
            return out


def collect(storage: Path, tap: Tap, targets: list[int]) -> dict:
    """One run's numbers: per round what the robot saw, cached and uploaded, and the test scores of
    the model trained after it (metrics[0] is f^0's)."""
    report = json.loads((storage / "report.json").read_text())
    rows = {int(r): row for r, row in report["rows"].items()}
    registry = ModelRegistry(layout.database_path(storage))
    metrics = [registry.load(v)[1]["metrics"] for v in registry.versions()]
    registry.close()
    tapped = tap.per_round(report["rounds"])
    db = sqlite3.connect(layout.database_path(storage))
    try:
        stored = dict(
            db.execute(
                "SELECT round, SUM(LENGTH(image)) FROM items WHERE round >= 0 GROUP BY round"
            )
        )
        labelled = dict(
            db.execute("SELECT round, COUNT(*) FROM items WHERE round >= 0 GROUP BY round")
        )
    finally:
        db.close()
    rounds = []
    for r in range(report["rounds"]):
        sampler = next(iter(rows[r]["sampler"].values()))
        cache = next(iter(rows[r]["caches"].values()))
        rounds.append(
            {
                "round": r,
                "seen": sampler["seen"],
                "cached": cache["items"],
                "targets_cached": cache["targets"] or 0,
                "cache_bytes": cache["bytes"],
                "threshold": sampler["threshold"],
                "params_version": sampler["params_version"],
                "labelled": labelled.get(r, 0),
                "stored_bytes": stored.get(r, 0),
                **tapped[r],
            }
        )
    return {"metrics": metrics, "rounds": rounds, "tap_malformed": tap.malformed}


def keep_only_runs_of(out: Path, spec: bench_spec.BenchSpec, free: tuple[str, ...] = ()) -> None:
    """Finished runs are reused only under the spec that made them: any change but the seeds and
    arms asked for (and the retrainings, which only add to a run) would mix two experiments in one
    table. `free`: more fields that may change (a sweep's shared f^0 does not depend on N_cache)."""
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "spec.json"
    mine = json.loads(spec.model_dump_json())
    if saved.exists():
        theirs = json.loads(saved.read_text())
        changed = sorted(
            k
            for k in mine.keys() | theirs.keys()
            if k not in ("seeds", "arms", "retrain_seeds", *free) and mine.get(k) != theirs.get(k)
        )
        if changed:
            raise ValueError(
                f"{out} holds runs of another spec (it differs in {', '.join(changed)}); "
                "give another --out, or delete the folder"
            )
    saved.write_text(json.dumps(mine, indent=2))


def overrides_from(args) -> list[str]:
    """The common fields' flags, as --set assignments on the spec."""
    sets = []
    for flag, field in (("seeds", "seeds"), ("arms", "arms")):
        if getattr(args, flag):
            sets.append(f"{field}={json.dumps(getattr(args, flag))}")
    for flag in ("rounds", "frames_per_round"):
        if getattr(args, flag) is not None:
            sets.append(f"{flag}={getattr(args, flag)}")
    if args.cache_size and len(args.cache_size) == 1:  # several: a sweep, one spec each
        sets.append(f"cache_size={args.cache_size[0]}")
    if args.data:
        sets.append(
            "data=" + json.dumps({"kind": "folder", "root": str(Path(args.data).resolve())})
        )
    if args.target:
        sets.append(f"targets={json.dumps(args.target)}")
    return sets + args.set


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-bench", description=__doc__.split("\n\n")[0])
    add_version(ap)
    ap.add_argument("spec", help="the bench spec (docs/bench.md)")
    ap.add_argument("--seeds", type=int, nargs="+")
    ap.add_argument("--arms", nargs="+", choices=bench_spec.ARMS)
    ap.add_argument("--rounds", type=int)
    ap.add_argument("--frames-per-round", type=int)
    ap.add_argument(
        "--cache-size",
        type=int,
        nargs="+",
        help="N_cache; several: a budget sweep, one bench each in OUT/cache-N and sweep.md",
    )
    ap.add_argument("--data", help="a class-per-folder tree to replay instead of the spec's data")
    ap.add_argument("--target", nargs="+", help="the target class folder name(s)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="any spec field, as YAML"
    )
    ap.add_argument("--out", type=Path, help="output folder (default bench-out/<name>)")
    args = ap.parse_args(argv)
    sizes = args.cache_size if args.cache_size and len(args.cache_size) > 1 else [None]
    try:
        spec, base = bench_spec.load(args.spec, overrides_from(args))
        out = (args.out or Path("bench-out") / spec.name).resolve()
        benches = []
        for size in sizes:
            each = spec if size is None else spec.model_copy(update={"cache_size": size})
            each = bench_spec.BenchSpec.model_validate(each.model_dump())  # checks the size
            folder = out if size is None else out / f"cache-{size}"
            benches.append(Bench(each, base, folder, f0_root=out))
        if len(benches) > 1:
            keep_only_runs_of(out, spec, free=("cache_size",))  # the shared f^0
        for bench in benches:
            keep_only_runs_of(bench.out, bench.spec)
    except (topology.TopologyError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    say(
        f"{spec.name}: {len(spec.seeds)} seed(s) x {len(spec.arms)} arms ({', '.join(spec.arms)}), "
        f"{spec.rounds} rounds of {spec.frames_per_round} frames, N_cache "
        f"{', '.join(str(b.spec.cache_size) for b in benches)}; output in {out}"
    )
    started = time.monotonic()
    summaries = {}
    for bench in benches:
        try:
            runs = bench.run()
        except (RuntimeError, topology.TopologyError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            say("interrupted; finished runs are kept, run the same command to go on")
            return 130
        summaries[bench.spec.cache_size] = bench_report.write(
            bench.out, bench.spec, bench.targets, bench.classes, runs
        )
    say(f"done in {time.monotonic() - started:.0f} s")
    if len(benches) == 1:
        print(summaries[spec.cache_size], flush=True)
    else:
        print(bench_report.write_sweep(out, spec, [b.out for b in benches]), flush=True)
    return 0
