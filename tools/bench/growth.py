"""Growth, measured in one run: cost vs frames per round, and N robot pipelines sharing one cloud.

    python -m harvestnet.tools.bench.growth [--frames-per-round 250,500,1000,2000] [--total N] [--repeats R]
                                            [--robots 1,2,4,8] [--robot-frames F] [--skip-rounds] [--skip-robots]

(a) Frames per round: the robot pipeline of pipeline.py (source -> inference -> sampler -> cache,
    live mode, a local small_cnn, the inference's default batch_wait_ms 2; the source's window 32,
    its default when docs/benchmarks.md's figures were taken, 64 now) plays the same
    number of frames (--total) cut into rounds of F frames, for each F, `--repeats` times
    interleaved (the run with the least wall time per frame is shown). Per frame over the measured
    span (decision #200 to the last): wall time and CPU of all processes, and the ratio to the
    smallest F; 1.00 everywhere would be linear growth. Also the gap at each round boundary (last
    decision of round r -> first of r+1).

(b) Robots: N robot pipelines (source, inference, sampler, cache, uploader; one host each,
    `r1`..`rN`, so each has its own robot name, frame seed and storage folder
    robots/<robot>/caches) and one cloud (annotator, trainer, tuner on host `cloud`), all as
    `python -m harvestnet.stages` processes on this machine, against one router. The script writes
    each robot's stages out (a topology could say them once: `robots:` and `{robot}` templates,
    docs/fleet.md), and the annotator's two inputs are raw key expressions with wildcards
    (harvestnet/<pipeline>/*/*/manifests, .../items), which the topology accepts; every uploader
    hears only its own robot's acks (the annotator sends each on its robot's key); the trainer
    waits for every cache writer's cache of a round. Robots never wait for the cloud (rounds.mode
    lockstep, but no source has a `ready` input: the sources only wait for every stage to be up before round 0, so all
    robots start together; otherwise as live mode). The cloud bootstraps first (a short bootstrap:
    `--bootstrap-epochs`, not measured), the robots start once model v0 and θ v1 are out. Per
    robot: frames/s from its decision #100 to its last; the CPU of each group of processes over
    the robots' span; then how long the cloud takes to answer the last round (its last cache
    closed -> θ published), with `--cloud-epochs` per round.

Takes about 5 min for (a) and 8-9 min for (b) on 2 cores at load 8-20, most of (b) in starting
5N + 3 processes that each import torch; `--repeats 1`, `--robots 1,2,4` or `--skip-*` for less.

Not a test: it prints figures. Absolute times depend on the machine and its load; compare the
ratios printed in one run, not figures across machines.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all
from harvestnet.bus.session import open_router, open_session, subscribe
from harvestnet.tools.bench.common import (
    cpu_s,
    free_endpoint,
    machine_line,
    start_stage,
    stop_stages,
    wait_until,
    write_topology,
)
from harvestnet.tools.bench.pipeline import ROBOT as PIPELINE_STAGES
from harvestnet.tools.bench.pipeline import robot_topology, run_pipeline

ROBOT_KINDS = [
    "cache",
    "sampler",
    "inference",
    "uploader",
    "source",
]  # start order: consumers first
CLOUD = ["annotator", "trainer", "tuner"]


# ---- (a) frames per round -----------------------------------------------------------------------
def rounds_growth(
    sizes: list[int], total: int, warmup: int, timeout: float, repeats: int
) -> list[dict]:
    """One row per round size: the run with the least wall time per frame of `repeats`, the sizes
    interleaved (250, 500, ..., 250, 500, ...) so a change in the machine's load hits every size alike."""
    rows = []
    for f in [f for _ in range(repeats) for f in sizes]:
        folder = Path(tempfile.mkdtemp(prefix="bench-growth-"))
        try:
            topo_path = robot_topology(
                folder,
                free_endpoint(),
                f,
                max(1, total // f),
                threads=1,
                batch_max=32,
                window=32,  # the figures in docs/benchmarks.md were taken at 32 (the default then)
                shm=None,
                batch_wait_ms=2.0,  # the inference's default
            )
            res = run_pipeline(topo_path, warmup, timeout)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        (t0, n0, cpu0, r0), (t1, n1, cpu1, r1) = res["marks"]["start"], res["marks"]["end"]
        frames = n1 - n0
        cpu = {name: (cpu1[name] - cpu0[name]) / frames for name in cpu1}
        cpu["router"] = (r1 - r0) / frames
        spans = sorted(res["rounds"].items())  # round -> [first decision, last decision, count]
        gaps = [spans[i + 1][1][0] - spans[i][1][1] for i in range(len(spans) - 1)]
        rows.append(
            {
                "f": f,
                "rounds": len(spans),
                "frames": frames,
                "wall": (t1 - t0) / frames,
                "cpu": cpu,
                "fps": frames / (t1 - t0),
                "gap": sum(gaps) / len(gaps) if gaps else float("nan"),
                "gaps_share": sum(gaps) / (t1 - t0) if gaps else 0.0,
                "load": os.getloadavg()[0],
            }
        )
    best = {}
    for r in rows:
        if r["f"] not in best or r["wall"] < best[r["f"]]["wall"]:
            best[r["f"]] = {**r, "walls": [x["wall"] for x in rows if x["f"] == r["f"]]}
    return [best[f] for f in sizes]


# ---- (b) robots sharing one cloud ---------------------------------------------------------------
def fleet_topology(
    folder: Path,
    endpoint: str,
    robots: int,
    frames: int,
    rounds: int,
    bootstrap_epochs: int,
    epochs: int,
) -> Path:
    # Written out robot by robot, from before fleets could be templated. `robots: [r1, ...]` with
    # `{robot}` stages and host (docs/fleet.md) would build the same stages and names in one entry
    # each, the annotator's inputs then `uploader-{robot}.manifests` and `.items`.
    p = "fleet"
    stages = {}
    for i in range(1, robots + 1):
        h = f"r{i}"
        stages[f"source-{h}"] = {
            "kind": "frame_source",
            "host": h,
            "params": {"source": {"kind": "builtin"}, "seed": i - 1, "encoding": "png"},
            "inputs": {"progress": f"inference-{h}.predictions"},
        }
        stages[f"inference-{h}"] = {
            "kind": "inference",
            "host": h,
            "inputs": {
                "frames": f"source-{h}.frames",
                "rounds": f"source-{h}.rounds",
                "model": "trainer.model",
            },
        }
        stages[f"sampler-{h}"] = {
            "kind": "sampler",
            "host": h,
            "params": {"policy": "threshold", "targets": [3], "cache_size": 40, "threshold": 0.5},
            "inputs": {
                "predictions": f"inference-{h}.predictions",
                "rounds": f"inference-{h}.rounds",
                "params": "tuner.params",
            },
        }
        stages[f"cache-{h}"] = {
            "kind": "cache_writer",
            "host": h,
            "inputs": {
                "frames": f"source-{h}.frames",
                "decisions": f"sampler-{h}.decisions",
                "rounds": f"sampler-{h}.rounds",
            },
        }
        stages[f"uploader-{h}"] = {
            "kind": "uploader",
            "host": h,
            "inputs": {"caches": f"cache-{h}.closed", "acks": "annotator.acks"},
        }
    stages["annotator"] = {
        "kind": "annotator",
        "host": "cloud",
        "params": {"mode": "ground_truth"},
        # every robot's uploader, as a key expression (a fleet template would list them by name)
        "inputs": {
            "manifests": f"harvestnet/{p}/*/*/manifests",
            "items": f"harvestnet/{p}/*/*/items",
        },
    }
    stages["trainer"] = {
        "kind": "trainer",
        "host": "cloud",
        "params": {
            "arch": "small_cnn",
            "targets": [3],
            "fine_tune": "all",
            "epochs_bootstrap": bootstrap_epochs,
            "epochs": epochs,
        },
        "inputs": {"labelled": "annotator.labelled"},
    }
    stages["tuner"] = {
        "kind": "threshold_tuner",
        "host": "cloud",
        "params": {"method": "logistic", "class_weight": "balanced", "targets": [3]},
        "inputs": {"model": "trainer.model"},
    }
    topo = {
        "pipeline": p,
        "zenoh": {
            "mode": "peer",
            "router": {"embedded": True, "listen": [endpoint]},
        },
        "hosts": {**{f"r{i}": {} for i in range(1, robots + 1)}, "cloud": {}},
        # lockstep with no `ready` inputs: each source waits only, before round 0, for every stage's
        # liveliness token (all robots start together) and never for feedback, as in live mode
        "rounds": {"count": rounds, "frames_per_round": frames, "mode": "lockstep"},
        "storage": {"root": str(folder / "run")},
        "stages": stages,
    }
    return write_topology(folder / "fleet.yaml", topo)


def threads_in(pids) -> int:
    n = 0
    for pid in pids:
        try:
            n += len(os.listdir(f"/proc/{pid}/task"))
        except FileNotFoundError:
            pass
    return n


def run_fleet(
    robots: int,
    frames: int,
    rounds: int,
    warmup: int,
    bootstrap_epochs: int,
    epochs: int,
    timeout: float,
) -> dict:
    folder = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    topo_path = fleet_topology(
        folder, free_endpoint(), robots, frames, rounds, bootstrap_epochs, epochs
    )
    topo = topology.load(topo_path)
    router = open_router(topo)
    session = open_session(topo, "cloud")
    names = [f"r{i}" for i in range(1, robots + 1)]
    total = frames * rounds
    lock = threading.Lock()
    dec = Counter()
    marks: dict[str, dict[str, float]] = {"warm": {}, "last": {}}
    closed: dict[tuple[str, int], float] = {}
    labelled: dict[tuple[str, int], dict] = {}
    params: dict[int, float] = {}
    metrics: dict[int, dict] = {}
    beats: dict[str, dict] = {}

    def on_decision(robot):
        def cb(_k, p):
            now = time.monotonic()
            messages, _ = decode_all(p, schemas.DECISION)
            with lock:
                for _ in messages:
                    dec[robot] += 1
                    if dec[robot] == warmup:
                        marks["warm"][robot] = now
                    if dec[robot] == total:
                        marks["last"][robot] = now

        return cb

    def on_closed(_k, p):
        m = decode(p, schemas.CACHE_CLOSED)
        closed[(m["robot"], m["round"])] = time.monotonic()

    def on_labelled(_k, p):
        m = decode(p, schemas.LABELLED)
        labelled[(m["robot"], m["round"])] = m

    def on_params(_k, p):
        params.setdefault(decode(p, schemas.PARAMS)["through_round"], time.monotonic())

    def on_metrics(_k, p):
        m = decode(p, schemas.METRICS)
        metrics[m["through_round"]] = m["values"]

    st = topo.stages
    subs = [
        subscribe(session, st["tuner"].outputs["params"], "state", on_params),
        subscribe(session, st["trainer"].outputs["metrics"], "stream", on_metrics),
        subscribe(session, st["annotator"].outputs["labelled"], "stream", on_labelled),
        subscribe(
            session,
            keys.pipeline_wildcard(topo.pipeline, "heartbeat"),
            "stream",
            lambda k, p: beats.__setitem__(keys.parse(k)[2], decode(p, schemas.HEARTBEAT)),
        ),
    ]
    for h in names:
        subs.append(
            subscribe(session, st[f"sampler-{h}"].outputs["decisions"], "stream", on_decision(h))
        )
        subs.append(subscribe(session, st[f"cache-{h}"].outputs["closed"], "stream", on_closed))
    procs: dict[str, subprocess.Popen] = {}
    logs: dict = {}
    order = [f"{k}-{h}" for k in ROBOT_KINDS for h in names]
    try:
        for name in CLOUD:
            procs[name] = start_stage(topo_path, name, logs)
        wait_until(
            lambda: -1 in params, "the cloud's bootstrap (model v0, θ v1)", timeout, procs, logs
        )
        consumers = [n for n in order if not n.startswith("source-")]
        t_start = time.monotonic()
        for name in consumers:
            procs[name] = start_stage(topo_path, name, logs)
        # from the heartbeats (every second), not the one-off `ready` replies, which a subscriber
        # whose route to a just-started peer is not yet in place can miss
        wait_until(
            lambda: (
                all(beats.get(n, {}).get("state", "starting") != "starting" for n in consumers)
                and all(
                    beats.get(f"{k}-{h}", {}).get("counters", {}).get("out.ready", 0) >= 1
                    for k in ("inference", "sampler")
                    for h in names
                )
            ),
            "the robots' consumers (running, holding model v0 and θ v1)",
            timeout * max(1, robots / 2),
            procs,
            logs,
        )  # 4N processes import torch on 2 cores
        started_s = time.monotonic() - t_start
        time.sleep(0.5)
        for h in names:
            procs[f"source-{h}"] = start_stage(topo_path, f"source-{h}", logs)

        def snapshot():
            return time.monotonic(), {n: cpu_s(p.pid) for n, p in procs.items()}, cpu_s()

        wait_until(
            lambda: len(marks["warm"]) == robots, "every robot's warm-up", timeout, procs, logs
        )
        s0 = snapshot()
        wait_until(
            lambda: len(marks["last"]) == robots,
            "every robot's last decision",
            timeout,
            procs,
            logs,
        )
        s1 = snapshot()
        n_threads = threads_in([p.pid for p in procs.values()] + [os.getpid()])
        wait_until(
            lambda: all((h, r) in closed for h in names for r in range(rounds)),
            "every cache closed",
            timeout,
            procs,
            logs,
        )
        wait_until(
            lambda: rounds - 1 in params,
            "the cloud's answer to the last round",
            timeout,
            procs,
            logs,
        )
        s2 = snapshot()
        time.sleep(1.2)  # one more heartbeat with the final counters
        last_closed = max(closed[(h, rounds - 1)] for h in names)
        return {
            "robots": robots,
            "frames": total - warmup,
            "s0": s0,
            "s1": s1,
            "s2": s2,
            "marks": marks,
            "started_s": started_s,
            "threads": n_threads,
            "turnaround": params[rounds - 1] - last_closed,
            "labelled": dict(labelled),
            "metrics": dict(metrics),
            "beats": dict(beats),
            "load": os.getloadavg()[0],
            "expected": {(h, r) for h in names for r in range(rounds)},
        }
    finally:
        stop_stages(
            procs,
            [f"source-{h}" for h in names]
            + [n for n in order if not n.startswith("source-")]
            + CLOUD,
        )
        for s in subs:
            s.undeclare()
        session.close()
        router.close()
        shutil.rmtree(folder, ignore_errors=True)


def group_of(stage: str) -> str:
    return stage.split("-")[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.growth", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--frames-per-round", default="250,500,1000,2000", help="(a) the round sizes")
    ap.add_argument("--total", type=int, default=4000, help="(a) frames per run, cut into rounds")
    ap.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="(a) runs per round size, interleaved; the best is shown",
    )
    ap.add_argument("--robots", default="1,2,4,8", help="(b) the fleet sizes")
    ap.add_argument("--robot-frames", type=int, default=1000, help="(b) frames per round per robot")
    ap.add_argument("--robot-rounds", type=int, default=2, help="(b) rounds")
    ap.add_argument(
        "--bootstrap-epochs",
        type=int,
        default=3,
        help="(b) the trainer's epochs_bootstrap (not measured)",
    )
    ap.add_argument(
        "--cloud-epochs",
        type=int,
        default=3,
        help="(b) the trainer's epochs per round (default 15 would add ~15 s a round here)",
    )
    ap.add_argument("--skip-rounds", action="store_true")
    ap.add_argument("--skip-robots", action="store_true")
    ap.add_argument("--timeout", type=float, default=180.0)
    args = ap.parse_args(argv)
    print(
        f"# {machine_line()}; small_cnn, 32x32 PNG frames, 1 torch thread per robot stage; "
        "stage defaults, (a) at window 32"
    )

    if not args.skip_rounds:
        sizes = [int(x) for x in args.frames_per_round.split(",")]
        rows = rounds_growth(sizes, args.total, 200, args.timeout, args.repeats)
        print(
            f"\n## (a) frames per round: {args.total} frames each run, robot pipeline "
            f"({', '.join(reversed(PIPELINE_STAGES))}); best of {args.repeats} by wall ms/frame"
        )
        print(
            f"{'F':>5s} {'rounds':>6s} {'frames/s':>9s} {'wall ms/frame':>13s} {'x F0':>6s} {'CPU ms/frame':>12s} "
            f"{'x F0':>6s} {'boundary gap ms':>15s} {'gaps share':>10s} {'load':>5s}   CPU ms/frame per process"
        )
        base = rows[0]
        for r in rows:
            cpu = sum(r["cpu"].values())
            per = ", ".join(f"{n} {c * 1e3:.3f}" for n, c in r["cpu"].items())
            print(
                f"{r['f']:5d} {r['rounds']:6d} {r['fps']:9,.0f} {r['wall'] * 1e3:13.3f} "
                f"{r['wall'] / base['wall']:6.2f} "
                f"{cpu * 1e3:12.3f} {cpu / sum(base['cpu'].values()):6.2f} {r['gap'] * 1e3:15.1f} "
                f"{r['gaps_share']:10.2f} {r['load']:5.1f}   {per}"
            )
        print(
            "   boundary gap: last decision of a round -> first decision of the next (mean); gaps share: of the "
            "measured wall time; load: 1-minute load average after the run"
        )
        print(
            "   every run's wall ms/frame: "
            + "; ".join(
                f"F {r['f']}: " + ", ".join(f"{w * 1e3:.3f}" for w in r["walls"]) for r in rows
            )
        )

    if not args.skip_robots:
        print(
            f"\n## (b) robots sharing one cloud: {args.robot_rounds} rounds x {args.robot_frames} frames per robot, "
            f"robots never wait for the cloud; trainer epochs {args.cloud_epochs} per round; {os.cpu_count()} cpus"
        )
        results = []
        for n in [int(x) for x in args.robots.split(",")]:
            try:
                results.append(
                    run_fleet(
                        n,
                        args.robot_frames,
                        args.robot_rounds,
                        100,
                        args.bootstrap_epochs,
                        args.cloud_epochs,
                        args.timeout,
                    )
                )
            except RuntimeError as exc:  # say which size failed and why, keep the others' figures
                print(
                    f"   {n} robots: FAILED: {str(exc).splitlines()[0]} (load {os.getloadavg()[0]:.1f})"
                )
        if not results:
            return 1
        print(
            f"{'robots':>6s} {'per robot frames/s (min-max)':>28s} {'all frames/s':>12s} {'x 1 robot':>9s} "
            f"{'cores busy':>10s} {'cloud answer s':>14s} {'threads':>7s} {'start s':>7s} {'load':>5s}"
        )
        base_all = None
        for res in results:
            m = res["marks"]
            per = [res["frames"] / (m["last"][h] - m["warm"][h]) for h in m["last"]]
            (t0, c0, r0), (t1, c1, r1) = res["s0"], res["s1"]
            all_fps = (
                res["frames"] * res["robots"] / (max(m["last"].values()) - min(m["warm"].values()))
            )
            base_all = base_all or all_fps
            busy = (sum(c1[k] - c0[k] for k in c1) + r1 - r0) / (t1 - t0)
            print(
                f"{res['robots']:6d} {sum(per) / len(per):12,.0f} ({min(per):,.0f}-{max(per):,.0f}){'':>4s} "
                f"{all_fps:12,.0f} {all_fps / base_all:9.2f} {busy:10.2f} {res['turnaround']:14.1f} "
                f"{res['threads']:7d} {res['started_s']:7.1f} {res['load']:5.1f}"
            )
        print(
            "   cores busy: all processes (robots, cloud, router) over the robots' measured span; cloud answer: the "
            "last round's last cache closed -> its θ published; threads: in all processes; start s: the robots' "
            "consumers from spawn to running"
        )
        print(
            "\n   CPU over the robots' span, cores busy by group (robot stages summed over robots):"
        )
        groups = [
            "source",
            "inference",
            "sampler",
            "cache",
            "uploader",
            "annotator",
            "trainer",
            "tuner",
            "router",
        ]
        print(f"   {'robots':>6s} " + " ".join(f"{g:>9s}" for g in groups))
        for res in results:
            (t0, c0, r0), (t1, c1, r1) = res["s0"], res["s1"]
            busy = Counter()
            for k in c1:
                busy[group_of(k)] += (c1[k] - c0[k]) / (t1 - t0)
            busy["router"] = (r1 - r0) / (t1 - t0)
            print(f"   {res['robots']:6d} " + " ".join(f"{busy[g]:9.2f}" for g in groups))
        print(
            f"\n   the cloud: caches labelled / expected, items, trainer's train_s and n_train per round (epochs "
            f"{args.cloud_epochs}), stored/duplicate items"
        )
        for res in results:
            lab = res["labelled"]
            got = {k for k in lab if k in res["expected"]}
            items = sum(v["items"] for v in lab.values())
            robots_seen = sorted({k[0] for k in lab})
            trains = ", ".join(
                f"r{r}: {v.get('train_s', 0):.1f} s on {v.get('n_train', 0)}"
                for r, v in sorted(res["metrics"].items())
                if r >= 0
            )
            (_, c1, _), (_, c2, _) = res["s1"], res["s2"]
            after = {g: c2[g] - c1[g] for g in CLOUD}
            ann = res["beats"].get("annotator", {}).get("counters", {})
            print(
                f"   {res['robots']} robots: {len(got)}/{len(res['expected'])} caches labelled from "
                f"{len(robots_seen)} robots, {items} items ({ann.get('stored', 0)} stored, "
                f"{ann.get('duplicates', 0)} duplicates); training {trains}; cloud CPU after the robots "
                f"finished: " + ", ".join(f"{g} {c:.1f} s" for g, c in after.items())
            )
        print("   in the last run, heartbeat counters of robot r1 and the cloud:")
        last = results[-1]["beats"]
        for name in ["inference-r1", "sampler-r1", "uploader-r1", "annotator", "trainer"]:
            c = {
                k: v
                for k, v in last.get(name, {}).get("counters", {}).items()
                if not k.startswith("loop")
            }
            print(f"   {name}: {c}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
