"""The robot pipeline's frames/s, measured in one run: four stage processes vs the model alone.

    python -m harvestnet.tools.bench.pipeline [--frames N] [--rounds R] [--threads T] [--repeats R]

Pipeline: source -> inference -> sampler -> cache writer, each a real `python -m harvestnet.stages`
process, on a robot-only topology (written to a temporary folder: rounds.mode live, the source
paced by `--progress`, the sampler's decisions or the inference's predictions; a local small_cnn
state dict as the inference's model, no cloud inputs), against an embedded router this process
opens on loopback. Frames/s is counted from the sampler's decisions, after a warm-up. Model
alone: the same model and frames (PNG-decoded the same way, in batches of the size the
pipeline's inference ran, same torch thread count) in a loop in this process.

Where the rest goes: each stage's CPU time per frame (utime+stime from /proc/<pid>/stat over the
measured span), the router's (this process), and the inference's heartbeat counters.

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
from pathlib import Path

import numpy as np
import torch

from harvestnet import perception, sources, topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all
from harvestnet.bus.session import open_router, open_session, subscribe
from harvestnet.images import decode_image, encode_image
from harvestnet.initial_data import builtin_scenario
from harvestnet.stages import frame_source, inference
from harvestnet.tools.bench.common import (
    cpu_s,
    free_endpoint,
    log_tails,
    machine_line,
    start_stage,
    stop_stages,
    thread_cpu_s,
    write_robot_topology,
)

ROBOT = ["cache", "sampler", "inference", "source"]  # start order: consumers first


def robot_topology(
    folder: Path,
    endpoint: str,
    frames: int,
    rounds: int,
    threads: int,
    batch_max: int,
    window: int,
    shm: bool | None,
    batch_wait_ms: float,
    progress: str = "sampler.decisions",
) -> Path:
    weights = folder / "small_cnn.pt"
    torch.manual_seed(0)
    torch.save(perception.build("small_cnn", 4).state_dict(), weights)
    return write_robot_topology(
        folder / "robot.yaml",
        pipeline="bench",
        endpoint=endpoint,
        shm=shm,
        rounds=rounds,
        frames=frames,
        source={
            "params": {
                "source": {"kind": "builtin"},
                "seed": 0,
                "encoding": "png",
                "window": window,
            },
            "inputs": {"progress": progress},
        },
        inference_params={
            "model": {"weights": str(weights), "num_classes": 4, "arch": "small_cnn"},
            "batch_max": batch_max,
            "batch_wait_ms": batch_wait_ms,
            "threads": threads,
        },
        sampler_params={"policy": "threshold", "targets": [3], "cache_size": 40, "threshold": 0.5},
    )


# ---- the pipeline --------------------------------------------------------------------------------
def run_pipeline(topo_path: Path, warmup: int, timeout_s: float) -> dict:
    topo = topology.load(topo_path)
    router = open_router(topo)
    session = open_session(topo, "local")
    total = topo.model.rounds.count * topo.model.rounds.frames_per_round
    procs: dict[str, subprocess.Popen] = {}
    beats: dict[str, dict] = {}
    lock = threading.Lock()
    marks: dict[str, tuple] = {}  # "start"/"end": (time, decisions, {stage: cpu s}, router cpu s)
    state = {"decisions": 0, "closed": [], "round_times": {}}
    threads: dict[int, dict] = {}  # 0: at the start mark, 1: at the end mark

    def snapshot():
        threads[len(threads)] = {n: thread_cpu_s(p.pid) for n, p in procs.items()}
        return (
            time.monotonic(),
            state["decisions"],
            {n: cpu_s(p.pid) for n, p in procs.items()},
            cpu_s(),
        )

    def on_decision(_k, payload):
        messages, _ = decode_all(payload, schemas.DECISION)
        with lock:
            for msg in messages:
                state["decisions"] += 1
                n = state["decisions"]
                rt = state["round_times"].setdefault(msg["round"], [time.monotonic(), 0, 0])
                rt[1], rt[2] = time.monotonic(), rt[2] + 1
                if n == warmup:
                    marks["start"] = snapshot()
                if n == total:
                    marks["end"] = snapshot()

    def on_beat(_k, payload):
        b = decode(payload, schemas.HEARTBEAT)
        beats[b["stage"]] = b

    subs = [
        subscribe(session, topo.stages["sampler"].outputs["decisions"], "stream", on_decision),
        subscribe(
            session,
            topo.stages["cache"].outputs["closed"],
            "stream",
            lambda k, p: state["closed"].append(decode(p, schemas.CACHE_CLOSED)),
        ),
    ]
    for name in ROBOT:
        subs.append(
            subscribe(session, keys.heartbeat_key(topo.pipeline, "local", name), "state", on_beat)
        )
    logs = {}
    try:
        for name in ROBOT:
            if name == "source":  # every consumer subscribed first: live mode never waits for them
                end = time.monotonic() + timeout_s
                while not all(
                    beats.get(n, {}).get("state", "starting") not in ("starting",) for n in procs
                ):
                    if time.monotonic() > end or any(p.poll() is not None for p in procs.values()):
                        raise RuntimeError(f"stages did not come up: {log_tails(logs)}")
                    time.sleep(0.05)
                time.sleep(0.5)
            procs[name] = start_stage(topo_path, name, logs)
        started = time.monotonic()
        end = started + timeout_s
        while (
            "end" not in marks or len(state["closed"]) < topo.model.rounds.count
        ) and time.monotonic() < end:
            if any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"a stage exited: {log_tails(logs)}")
            time.sleep(0.05)
        time.sleep(1.2)  # one more heartbeat with the final counters
        if "end" not in marks:
            marks["end"] = snapshot()
        result = {
            "total": total,
            "marks": marks,
            "beats": dict(beats),
            "closed": list(state["closed"]),
            "rounds": dict(state["round_times"]),
            "decisions": state["decisions"],
            "elapsed": time.monotonic() - started,
            "threads": threads,
        }
    finally:
        stop_stages(procs, list(reversed(ROBOT)))  # source first, as the launcher stops them
        for s in subs:
            s.undeclare()
        session.close()
        router.close()
    return result


# ---- the model alone -----------------------------------------------------------------------------
def model_alone(topo_path: Path, batch: int, repeats: int, threads: int) -> tuple[float, float]:
    """frames/s and CPU s per frame of decode + predict over the pipeline's frames, in batches of `batch`."""
    topo = topology.load(topo_path)
    spec = topo.stages["source"].params
    src = sources.open_source(
        spec.source,
        frames_per_round=topo.model.rounds.frames_per_round,
        rounds=topo.model.rounds.count,
        seed=spec.seed,
        builtin=builtin_scenario(topo),
        base_dir=topo.path.parent,
    )
    encoded = []
    for r in range(topo.model.rounds.count):
        encoded += [
            (encode_image(f.image, "png"), tuple(f.image.shape)) for f in src.round_frames(r)
        ]
    local = topo.stages["inference"].params.model
    model = perception.load_model(
        local.arch, local.num_classes, local.weights, local.format, head="load"
    )
    torch.set_num_threads(threads)

    def run():
        for start in range(0, len(encoded), batch):
            chunk = encoded[start : start + batch]
            images = np.stack([decode_image(data, "png", shape) for data, shape in chunk])
            perception.predict(model, images)

    run()  # warm-up
    best, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        run()
        t, c = time.perf_counter() - t0, time.process_time() - c0
        if t < best:
            best, cpu = t, c
    return len(encoded) / best, cpu / len(encoded)


def codec_cost(topo_path: Path, repeats: int, batch: int) -> float:
    """CPU s per frame of the inference stage's codec work around the model: decode the Frame message,
    encode the Predictions, `batch` to a payload as the stage sends them (the bytes conversions
    included), without the bus."""
    from harvestnet.bus.codec import encode, encode_batch

    topo = topology.load(topo_path)
    spec = topo.stages["source"].params
    src = sources.open_source(
        spec.source,
        frames_per_round=min(256, topo.model.rounds.frames_per_round),
        rounds=1,
        seed=spec.seed,
        builtin=builtin_scenario(topo),
        base_dir=topo.path.parent,
    )
    payloads = [
        encode(
            schemas.FRAME,
            robot="local",
            round=0,
            seq=i,
            frame_id=f"local-r0-{i:06d}",
            t_ns=0,
            image=encode_image(f.image, "png"),
            format="png",
            shape=list(f.image.shape),
            truth=f.truth,
        )
        for i, f in enumerate(src.round_frames(0))
    ]
    conf, emb = np.full(4, 0.25, np.float64), np.zeros(64, np.float64)
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        for first in range(0, len(payloads), batch):
            fields = []
            for p in payloads[first : first + batch]:
                m = decode(p, schemas.FRAME)
                fields.append(
                    dict(
                        robot=m["robot"],
                        round=m["round"],
                        seq=m["seq"],
                        frame_id=m["frame_id"],
                        label=3,
                        conf=conf.astype(np.float32).tobytes(),
                        embedding=emb.astype(np.float32).tobytes(),
                        model_version=-1,
                        truth=m["truth"],
                    )
                )
            encode(schemas.PREDICTION, **fields[0]) if len(fields) == 1 else encode_batch(
                schemas.PREDICTION, fields
            )
        best = min(best, time.process_time() - c0)
    return best / len(payloads)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.pipeline", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--frames", type=int, default=2000, help="frames per round")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument(
        "--warmup", type=int, default=200, help="decisions before the measured span starts"
    )
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads, the inference stage's and the loop's"
    )
    # the stages' own defaults, from their Params: a bench run at its defaults is a product run
    stage, source = inference.Params(), frame_source.Params()
    ap.add_argument(
        "--batch-max",
        type=int,
        default=stage.batch_max,
        help="the inference stage's batch_max (its default: %(default)s)",
    )
    ap.add_argument(
        "--batch-wait-ms",
        type=float,
        default=stage.batch_wait_ms,
        help="the inference stage's batch_wait_ms (its default: %(default)s)",
    )
    ap.add_argument(
        "--window",
        type=int,
        default=source.window,
        help="the source's frames in flight (its default: %(default)s)",
    )
    ap.add_argument(
        "--progress",
        choices=["sampler.decisions", "inference.predictions"],
        default="sampler.decisions",
        help="the output the source is paced by (the window bounds the frames in flight up to it)",
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="model-alone runs (best of); the pipeline runs once"
    )
    ap.add_argument("--shm", choices=["default", "on", "off"], default="default")
    ap.add_argument("--timeout", type=float, default=90.0)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    print(
        f"# {machine_line()}, {args.threads} thread(s), small_cnn, 32x32 PNG frames; "
        f"inference batch_max {args.batch_max}, batch_wait_ms {args.batch_wait_ms:g}; "
        f"source window {args.window} up to {args.progress}; shm {args.shm}"
    )
    folder = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    shm = {"default": None, "on": True, "off": False}[args.shm]
    topo_path = robot_topology(
        folder,
        free_endpoint(),
        args.frames,
        args.rounds,
        args.threads,
        args.batch_max,
        args.window,
        shm,
        args.batch_wait_ms,
        args.progress,
    )

    res = run_pipeline(topo_path, args.warmup, args.timeout)
    load_after = os.getloadavg()
    (t0, n0, cpu0, r0), (t1, n1, cpu1, r1) = res["marks"]["start"], res["marks"]["end"]
    frames = n1 - n0
    fps = frames / (t1 - t0)
    inf = res["beats"].get("inference", {}).get("counters", {})
    batches = inf.get("batches", 0)
    mean_batch = inf.get("out.predictions", 0) / batches if batches else float("nan")
    batch = max(1, round(mean_batch)) if batches else args.batch_max

    alone_fps, alone_cpu = model_alone(topo_path, batch, args.repeats, args.threads)
    alone_max_fps, _ = model_alone(topo_path, args.batch_max, args.repeats, args.threads)

    print(
        f"\n## frames/s ({res['decisions']}/{res['total']} decisions; measured from decision {n0} to {n1})"
    )
    print(f"{'what':44s} {'frames/s':>9s} {'x alone':>8s}")
    print(f"{'pipeline: source->inference->sampler->cache':44s} {fps:9,.0f} {fps / alone_fps:8.2f}")
    print(f"{f'model alone, decode + predict, batch {batch}':44s} {alone_fps:9,.0f} {1.0:8.2f}")
    print(
        f"{f'model alone, decode + predict, batch {args.batch_max}':44s} {alone_max_fps:9,.0f} "
        f"{alone_max_fps / alone_fps:8.2f}"
    )
    for r, (first, last, n) in sorted(res["rounds"].items()):
        print(
            f"   round {r}: {n} decisions in {last - first:.2f} s = {n / max(last - first, 1e-9):,.0f} frames/s "
            "(includes the warm-up)"
        )

    print(
        f"\n## where the time goes: CPU per frame over the measured span ({t1 - t0:.2f} s wall, {os.cpu_count()} cpus)"
    )
    print(f"{'process':34s} {'CPU ms/frame':>12s} {'CPU share':>10s} {'cores busy':>11s}")
    per = {name: (cpu1[name] - cpu0[name]) / frames for name in cpu1}
    per["router + probe (this process)"] = (r1 - r0) / frames
    total = sum(per.values())
    for name, c in per.items():
        print(f"{name:34s} {c * 1e3:12.3f} {c / total:10.2f} {c * fps:11.2f}")
    print(f"{'all':34s} {total * 1e3:12.3f} {1.0:10.2f} {total * fps:11.2f}")
    print(f"{'model alone (decode + predict)':34s} {alone_cpu * 1e3:12.3f}")
    codec = codec_cost(topo_path, args.repeats, batch)
    print(f"{'inference codec work alone (no bus)':34s} {codec * 1e3:12.3f}")
    rest = per["inference"] - alone_cpu - codec
    print(
        f"   inference stage = model {alone_cpu * 1e3:.3f} + codec {codec * 1e3:.3f} "
        f"+ the rest {rest * 1e3:.3f} ms/frame "
        "(the rest: Zenoh puts/receives, the Inbox hand-over between threads, the GIL, round bookkeeping)"
    )
    print(
        f"   inference stage CPU / model-alone CPU per frame: {per['inference'] / alone_cpu:.2f}; "
        f"CPU-bound ceiling with {os.cpu_count()} cpus: {os.cpu_count() / total:,.0f} frames/s"
    )
    print(
        f"   inference mean batch {mean_batch:.1f} ({batches} batches); load after the pipeline "
        f"{load_after[0]:.1f}"
    )
    th0, th1 = res["threads"].get(0, {}), res["threads"].get(1, {})
    print(
        "   per thread, CPU ms/frame (python main = the stage's worker loop; the rest: Zenoh's runtime, heartbeat):"
    )
    for name in ROBOT:
        a, b = th0.get(name, {}), th1.get(name, {})
        parts = sorted(((g, (b[g] - a.get(g, 0.0)) / frames) for g in b), key=lambda x: -x[1])
        print(
            f"   {name:10s} "
            + ", ".join(f"{g} {c * 1e3:.3f}" for g, c in parts if c * 1e3 >= 0.005)
        )
    for name in ROBOT:
        c = res["beats"].get(name, {}).get("counters", {})
        print(f"   {name} counters: {c}")
    for c in res["closed"]:
        print(
            f"   cache closed: round {c['round']}, {c['items']} items ({c['targets']} targets), {c['bytes']} bytes"
        )
    shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
