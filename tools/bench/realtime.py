"""Real time, measured in one run: a generated video played at its native rate through the robot's
stages at camera sizes, with Zenoh's shared memory on and off, against the model alone.

    python -m harvestnet.tools.bench.realtime [--sizes 320x240,640x480,1280x720] [--seconds S]
        [--arch resnet20|small_cnn] [--shm both|on|off] [--modes camera,replay] [--no-probe]
        [--json FILE]

For each size: an mp4v video (OpenCV's VideoWriter, 25 fps, a panning texture and a moving box, so
frames differ) in a temporary folder, played by a `video` source at `size: null`, `fps: native`,
`encoding: jpeg` with no `progress` input (the camera case: real time, latest-wins frames) through
source -> inference -> sampler -> cache writer, each a real `python -m harvestnet.stages` process,
on a robot-only topology (rounds.mode live, one round) against a router this process opens on
loopback. Every other param is the stage's default; the model a local state dict with random
weights (ResNet-20 unless told). Mode `replay` plays the same video as the default topology plays
its frames: `fps: 0`, paced by the sampler's decisions, so the frames go reliably (stream QoS):
the case where Zenoh's shared memory carries reliable messages of 3 KB and more.

Printed per size and shm setting:
- frames/s: the source's send rate and the decisions' rate over the measured span (after
  `--warmup-s`); frames sent vs predicted vs decided; each stage's `dropped.<port>`;
- frame -> decision latency p50/p99: a decision's arrival here minus its frame's t_ns (the source's
  wall clock as it encodes the frame), read by a probe in this process that subscribes to the frames;
- CPU ms per frame of each stage (utime+stime from /proc over the measured span) and of this
  process (router + probe); the inference's split (its decode_cpu_us and model_cpu_us counters)
  and its CPU outside the model; RSS per stage;
- the model alone at the same input, in this process after the stages stop: the same frames
  JPEG-encoded as the source does, decoded straight to the model's input as the stage does, and
  predicted in batches of the size the stage ran, back to back and one batch per frame interval
  (as a camera's frames come); and the source's parts alone (video decode, JPEG encode);
- reliable (stream) messages lost: predictions the inference sent vs the sampler took, decisions
  the sampler sent vs this process got; in replay mode the frames too (sent vs the inference's
  and the cache writer's), and the source's stalls (a window full for 2 s: frames taken as lost).

The goals (issue 19, 2 cores, ResNet-20, JPEG) are printed against the figures. Not a test: absolute
times depend on the machine and its load (the header line gives it); compare within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from harvestnet import perception, topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all
from harvestnet.bus.session import open_router, open_session, subscribe
from harvestnet.images import decode_image, encode_image
from harvestnet.stages import frame_source, inference
from harvestnet.tools.bench.common import (
    cpu_s,
    free_endpoint,
    log_tails,
    machine_line,
    memory_kb,
    percentiles,
    start_stage,
    stop_stages,
    thread_cpu_s,
    write_robot_topology,
)

ROBOT = ["cache", "sampler", "inference", "source"]  # start order: consumers first
SIZES = ((320, 240), (640, 480), (1280, 720))
FPS = 25
ALONE_FRAMES = 250  # the model alone runs on the video's first frames (10 s at 25 fps)
# the product's defaults, read from the stages' params so the bench cannot drift from them
JPEG_QUALITY = frame_source.Params.model_fields["jpeg_quality"].default
BATCH_MAX = inference.Params.model_fields["batch_max"].default
THREADS = inference.Params.model_fields["threads"].default
NUM_CLASSES = 4  # the sampler's default target is class 3
# issue 19's goals, checked at the largest size
GOAL_FPS, GOAL_P99_MS, GOAL_NON_MODEL_CORE = 25, 100.0, 0.25


# ---- the video -----------------------------------------------------------------------------------
def make_video(path: Path, width: int, height: int, fps: int, seconds: float) -> int:
    """An mp4v clip of a smooth random texture panning under a moving box: every frame differs, and
    JPEG sizes come out near a camera's (~150 KB at 720p, quality 90). Returns its frame count."""
    rng = np.random.default_rng(0)
    cell = max(4, height // 22)  # blobs of a few dozen pixels at 720p, and a little grain
    coarse = rng.integers(0, 256, (height // cell + 1, 2 * width // cell + 1, 3), dtype=np.uint8)
    scene = cv2.resize(coarse, (2 * width, height), interpolation=cv2.INTER_CUBIC)
    scene = np.clip(scene.astype(np.int16) + rng.integers(-3, 4, scene.shape), 0, 255)
    scene = scene.astype(np.uint8)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4v video at {path}")
    frames = max(1, round(fps * seconds))
    side = max(4, height // 5)
    try:
        for i in range(frames):
            x = (i * max(1, width // 100)) % width
            frame = np.ascontiguousarray(scene[:, x : x + width])
            bx = (i * max(1, width // 60)) % max(1, width - side)
            by = (height - side) // 2
            cv2.rectangle(frame, (bx, by), (bx + side, by + side), (40, 200, 250), -1)
            writer.write(frame)
    finally:
        writer.release()
    return frames


def video_rgb(path: Path, most: int) -> list[np.ndarray]:
    """The video's first `most` frames, RGB, decoded as the video source does."""
    capture = cv2.VideoCapture(str(path))
    out = []
    while len(out) < most:
        ok, bgr = capture.read()
        if not ok:
            break
        out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    capture.release()
    return out


# ---- the topology --------------------------------------------------------------------------------
def realtime_topology(
    folder: Path, endpoint: str, video: Path, frames: int, weights: Path, arch: str, shm, mode: str
) -> Path:
    """mode "camera": the source at the video's own rate, no progress input, latest-wins frames;
    "replay": as fast as the sampler's decisions allow (fps 0), frames sent reliably."""
    source = {
        "params": {
            "source": {"kind": "video", "path": str(video), "size": None},
            "encoding": "jpeg",
            "fps": "native" if mode == "camera" else 0,
        },
    }
    if mode == "replay":
        source["inputs"] = {"progress": "sampler.decisions"}
    return write_robot_topology(
        folder / "realtime.yaml",
        pipeline="realtime",
        endpoint=endpoint,
        shm=shm,
        rounds=1,
        frames=frames,
        source=source,
        inference_params={
            "model": {"weights": str(weights), "num_classes": NUM_CLASSES, "arch": arch}
        },
    )


# ---- one run of the stages -----------------------------------------------------------------------
def run_stages(
    topo_path: Path, warmup: int, frames: int, timeout_s: float, probe: bool = True
) -> dict:
    """Plays the topology's video once; the probe's readings, the marks and the final heartbeats."""
    topo = topology.load(topo_path)
    router = open_router(topo)
    session = open_session(topo, "local")
    procs: dict[str, subprocess.Popen] = {}
    beats: dict[str, dict] = {}
    lock = threading.Lock()
    sent_ns: dict[int, int] = {}  # seq -> the frame's t_ns, as the probe got it
    decided_ns: dict[int, int] = {}  # seq -> when its decision arrived here
    # "start"/"end": (monotonic s, decisions so far, {stage: CPU s}, this process's CPU s)
    marks: dict[str, tuple] = {}
    count = {"decisions": 0, "probe_frames": 0}
    threads: dict[str, dict] = {}
    inference_beats: list[dict] = []  # its counters, a heartbeat at a time

    def snapshot():
        return (
            time.monotonic(),
            count["decisions"],
            {n: cpu_s(p.pid) for n, p in procs.items()},
            cpu_s(),
        )

    def on_frame(_k, payload):
        # a paced source's frames that answer a batch of decisions go out as one batch
        messages, _ = decode_all(payload, schemas.FRAME)
        with lock:
            for msg in messages:
                sent_ns[msg["seq"]] = msg["t_ns"]
                count["probe_frames"] += 1

    def on_decision(_k, payload):
        now = time.time_ns()
        messages, _ = decode_all(payload, schemas.DECISION)
        with lock:
            last = False
            for msg in messages:
                decided_ns[msg["seq"]] = now
                last = last or msg["seq"] == frames - 1
                if msg["seq"] >= warmup and "start" not in marks:
                    marks["start"] = marks["end"] = snapshot()
                    threads["start"] = {n: thread_cpu_s(p.pid) for n, p in procs.items()}
                count["decisions"] += 1
            # /proc read at most every 50 ms: at a replay's hundreds of decisions a second, reading it
            # for every one would make this process the bottleneck and the arrival times late
            if "start" in marks and (last or time.monotonic() - marks["end"][0] >= 0.05):
                marks["end"] = snapshot()

    def on_beat(_k, payload):
        b = decode(payload, schemas.HEARTBEAT)
        beats[b["stage"]] = b
        if b["stage"] == "inference":
            inference_beats.append(b["counters"])

    stages = topo.stages
    subs = [subscribe(session, stages["sampler"].outputs["decisions"], "stream", on_decision)]
    if probe:  # a third reader of the frames: the source sends each once more
        subs.append(subscribe(session, stages["source"].outputs["frames"], "frames", on_frame))
    for name in ROBOT:
        subs.append(
            subscribe(session, keys.heartbeat_key(topo.pipeline, "local", name), "state", on_beat)
        )
    logs: dict = {}
    try:
        for name in ROBOT:
            if name == "source":  # every consumer running first: a live source never waits
                end = time.monotonic() + timeout_s
                while not all(
                    beats.get(n, {}).get("state", "starting") != "starting" for n in procs
                ):
                    if time.monotonic() > end or any(p.poll() is not None for p in procs.values()):
                        raise RuntimeError(f"stages did not come up: {log_tails(logs)}")
                    time.sleep(0.05)
                time.sleep(0.5)
            procs[name] = start_stage(topo_path, name, logs)
        end = time.monotonic() + timeout_s
        last_change, seen = time.monotonic(), -1
        # done: the source has sent its round and no decision came for 2 s
        while time.monotonic() < end:
            if any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"a stage exited: {log_tails(logs)}")
            if count["decisions"] != seen:
                seen, last_change = count["decisions"], time.monotonic()
            source_done = beats.get("source", {}).get("state") == "done"
            if source_done and time.monotonic() - last_change > 2.0:
                break
            time.sleep(0.05)
        else:
            raise RuntimeError(f"timed out after {timeout_s:.0f} s: {log_tails(logs)}")
        if "start" not in marks:
            raise RuntimeError(f"no decision past the warm-up (frame {warmup}): {log_tails(logs)}")
        threads["end"] = {n: thread_cpu_s(p.pid) for n, p in procs.items()}
        memory = {n: memory_kb(p.pid) for n, p in procs.items()}
        time.sleep(1.2)  # one more heartbeat with the final counters
        result = {
            "marks": dict(marks),
            "beats": dict(beats),
            "sent_ns": dict(sent_ns),
            "decided_ns": dict(decided_ns),
            "probe_frames": count["probe_frames"],
            "decisions": count["decisions"],
            "threads": threads,
            "memory": memory,
            "inference_beats": list(inference_beats),
        }
    finally:
        stop_stages(procs, list(reversed(ROBOT)))  # source first, as the launcher stops them
        for s in subs:
            s.undeclare()
        session.close()
        router.close()
    return result


# ---- the model alone -----------------------------------------------------------------------------
def best_of(repeats: int, fn) -> float:
    """The least CPU seconds fn() took over `repeats` runs (after one warm-up run)."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        best = min(best, time.process_time() - c0)
    return best


def paced_predict(model, batches: list[np.ndarray], interval_s: float, most: int = 50) -> float:
    """CPU s of predict per call, one call per `interval_s` as a camera's frames come (between calls
    the other stages run and the model's weights leave the caches), over the first `most` batches."""
    spent, calls = 0.0, batches[:most]
    for b in calls:
        c0, t0 = time.thread_time(), time.monotonic()
        perception.predict(model, b)
        spent += time.thread_time() - c0
        time.sleep(max(0.0, interval_s - (time.monotonic() - t0)))
    return spent / len(calls)


def model_alone(
    video: Path, weights: Path, arch: str, batch: int, repeats: int, interval_s: float
) -> dict:
    """CPU ms per frame of what the inference and the source do around the bus, each alone, in this
    process: the source's video decode and JPEG encode, the inference's decode to the model's input
    and its predict (in batches of `batch`, the stage's thread count; back to back, and one batch
    per `interval_s`)."""
    torch.set_num_threads(THREADS)
    model = perception.load_model(arch, NUM_CLASSES, weights, head="load")
    images = video_rgb(video, ALONE_FRAMES)
    n = len(images)
    encoded = [encode_image(im, "jpeg", JPEG_QUALITY) for im in images]
    shape = images[0].shape
    size = model.input_size
    inputs = [decode_image(data, "jpeg", shape, size) for data in encoded]
    batches = [np.stack(inputs[i : i + batch]) for i in range(0, n, batch)]

    def decode_all_frames():
        for i in range(0, n, batch):
            np.stack([decode_image(d, "jpeg", shape, size) for d in encoded[i : i + batch]])

    out = {
        "video_decode": best_of(repeats, lambda: video_rgb(video, ALONE_FRAMES)),
        "jpeg_encode": best_of(
            repeats, lambda: [encode_image(im, "jpeg", JPEG_QUALITY) for im in images]
        ),
        "jpeg_decode": best_of(repeats, decode_all_frames),
        "predict": best_of(repeats, lambda: [perception.predict(model, b) for b in batches]),
    }
    ms = {k: v / n * 1e3 for k, v in out.items()}
    ms["predict_paced"] = paced_predict(model, batches, interval_s) / batch * 1e3
    ms["jpeg_bytes"] = float(np.mean([len(d) for d in encoded]))
    ms["input"] = list(size)
    return ms


# ---- figures -------------------------------------------------------------------------------------
def figures(res: dict, warmup: int, frames: int, mode: str) -> dict:
    (t0, n0, cpu0, me0), (t1, n1, cpu1, me1) = res["marks"]["start"], res["marks"]["end"]
    span = t1 - t0
    decided = n1 - n0
    counters = {n: res["beats"].get(n, {}).get("counters", {}) for n in ROBOT}
    src, inf, smp, cache = (counters[n] for n in ("source", "inference", "sampler", "cache"))
    sent_ns = res["sent_ns"]
    measured = sorted(s for s in sent_ns if s >= warmup)
    send_fps = (
        (measured[-1] - measured[0]) / ((sent_ns[measured[-1]] - sent_ns[measured[0]]) / 1e9)
        if len(measured) > 1
        else float("nan")
    )
    by_seq = {
        s: round((t - sent_ns[s]) / 1e6, 2)
        for s, t in sorted(res["decided_ns"].items())
        if s >= warmup and s in sent_ns
    }
    latencies = list(by_seq.values())
    cpu_ms = {n: (cpu1[n] - cpu0[n]) / max(decided, 1) * 1e3 for n in cpu1}
    cpu_ms["router + probe (this process)"] = (me1 - me0) / max(decided, 1) * 1e3
    t0s, t1s = res["threads"].get("start", {}), res["threads"].get("end", {})
    per_thread = {
        n: {g: round(c - t0s.get(n, {}).get(g, 0.0), 3) for g, c in t1s.get(n, {}).items()}
        for n in t1s
    }
    batches = inf.get("batches", 0)
    # the inference's own split of its CPU (its decode_cpu_us and model_cpu_us counters), between
    # its first heartbeat past the warm-up and its last
    span_beats = [b for b in res["inference_beats"] if b.get("out.predictions", 0) >= warmup]
    in_stage = {}
    if len(span_beats) > 1 and "model_cpu_us" in span_beats[0]:
        first, last = span_beats[0], span_beats[-1]
        n = last["out.predictions"] - first["out.predictions"]
        if n > 0:
            in_stage = {
                k: (last[f"{k}_cpu_us"] - first[f"{k}_cpu_us"]) / n / 1e3
                for k in ("decode", "model")
            }
    dropped = {
        f"{n}.{k}": v for n, c in counters.items() for k, v in c.items() if k.startswith("dropped.")
    }
    return {
        "frames": frames,
        "warmup": warmup,
        "span_s": span,
        "decisions_in_span": decided,
        "fps_decided": decided / span if span > 0 else float("nan"),
        "fps_sent": send_fps,
        "sent": src.get("frames", 0),
        "inference_in": inf.get("in.frames", 0),
        "predicted": inf.get("out.predictions", 0),
        "sampler_in": smp.get("in.predictions", 0),
        "decided": smp.get("out.decisions", 0),
        "decisions_here": res["decisions"],
        "cache_in": cache.get("in.frames", 0),
        "probe_frames": res["probe_frames"],
        "dropped": dropped,
        "lost_predictions": inf.get("out.predictions", 0) - smp.get("in.predictions", 0),
        "lost_decisions": smp.get("out.decisions", 0) - res["decisions"],
        "stalls": src.get("stalls", 0),
        # reliable in replay mode only: a camera's frames are latest-wins
        **(
            {
                "lost_frames": (src.get("frames", 0) - inf.get("in.frames", 0))
                + (src.get("frames", 0) - cache.get("in.frames", 0))
            }
            if mode == "replay"
            else {}
        ),
        "latency_ms": percentiles(latencies),
        "latency_samples": len(latencies),
        "latency_ms_by_frame": by_seq,
        "cpu_ms": cpu_ms,
        "thread_cpu_s": per_thread,
        "mean_batch": inf.get("out.predictions", 0) / batches if batches else float("nan"),
        "inference_split_ms": in_stage,
        "rss_mb": {
            n: {k: round(v / 1024, 1) for k, v in (m or {}).items()}
            for n, m in res["memory"].items()
        },
    }


def goals(fig: dict, alone: dict) -> dict:
    """Issue 19's goals against one run: what was missed is False. Non-model work: every stage's
    CPU but the model's forward pass (the JPEG decode to its input included), the forward pass as
    the inference counted it (else as it ran alone at the camera's pace: one call a frame, where
    cold caches cost it more than back to back)."""
    stages = sum(v for k, v in fig["cpu_ms"].items() if k in ROBOT)
    model = fig["inference_split_ms"].get("model", alone["predict_paced"])
    non_model_core = (stages - model) / 1e3 * fig["fps_decided"]
    back_to_back_core = (stages - alone["predict"]) / 1e3 * fig["fps_decided"]
    # what a camera would not do: decode a video file (it hands over pixels)
    no_video_core = non_model_core - alone["video_decode"] / 1e3 * fig["fps_decided"]
    # a frame lost on the way to a decision, or to the cache writer (which could not store it)
    lost = (fig["sent"] - fig["decided"]) + (fig["sent"] - fig["cache_in"])
    return {
        "fps": fig["fps_decided"] >= GOAL_FPS * 0.98,  # 2 %: the span's edges are one frame each
        "dropped": lost == 0,
        "p99": fig["latency_ms"][1] <= GOAL_P99_MS,
        "non_model": non_model_core <= GOAL_NON_MODEL_CORE,
        "non_model_core": non_model_core,
        "non_model_core_back_to_back": back_to_back_core,
        "non_model_core_without_video_decode": no_video_core,
        "frames_lost": lost,
    }


def print_run(label: str, fig: dict, alone: dict, goal: dict | None) -> None:
    print(f"\n## {label}")
    print(
        f"frames/s: sent {fig['fps_sent']:.1f}, decided {fig['fps_decided']:.1f} over "
        f"{fig['span_s']:.1f} s ({fig['decisions_in_span']} decisions after frame {fig['warmup']})"
    )
    print(
        f"frames: {fig['frames']} in the video, sent {fig['sent']}, inference took "
        f"{fig['inference_in']}, predicted {fig['predicted']}, sampler took {fig['sampler_in']}, "
        f"decided {fig['decided']}, decisions here {fig['decisions_here']}; cache took "
        f"{fig['cache_in']}, probe got {fig['probe_frames']}"
    )
    print(f"dropped (heartbeat counters): {fig['dropped'] or 'none'}")
    frames = (
        f", frames {fig['lost_frames']} (source stalls {fig['stalls']})"
        if "lost_frames" in fig
        else ""
    )
    print(
        f"reliable messages lost: predictions {fig['lost_predictions']}, decisions "
        f"{fig['lost_decisions']}{frames}"
    )
    p50, p99 = fig["latency_ms"]
    print(
        f"frame -> decision latency: p50 {p50:.1f} ms, p99 {p99:.1f} ms "
        f"({fig['latency_samples']} frames)"
    )
    print(
        f"{'process':30s} {'CPU ms/frame':>12s} {'% of a core':>12s} {'RSS MB':>7s} {'peak MB':>8s}"
    )
    for name, ms in fig["cpu_ms"].items():
        rss = fig["rss_mb"].get(name, {})
        print(
            f"{name:30s} {ms:12.2f} {ms * fig['fps_decided'] / 10:12.1f} "
            f"{rss.get('VmRSS', float('nan')):7.0f} {rss.get('VmHWM', float('nan')):8.0f}"
        )
    model = alone["jpeg_decode"] + alone["predict"]
    print(
        f"   model alone at {alone['input'][0]}x{alone['input'][1]}, batch {alone['batch']}: "
        f"decode {alone['jpeg_decode']:.2f} + predict {alone['predict']:.2f} = {model:.2f} ms/frame; "
        f"inference outside it {fig['cpu_ms']['inference'] - model:.2f} ms/frame "
        f"(mean batch {fig['mean_batch']:.1f}); predict one batch per {alone['batch']} frame "
        f"interval(s): {alone['predict_paced']:.2f} ms/frame"
    )
    print(
        f"   source parts alone: video decode {alone['video_decode']:.2f} + JPEG encode "
        f"{alone['jpeg_encode']:.2f} ms/frame ({alone['jpeg_bytes'] / 1e3:.0f} KB a frame)"
    )
    split = fig["inference_split_ms"]
    if split:
        print(
            f"   in the inference (its counters): decode {split['decode']:.2f} + model "
            f"{split['model']:.2f} ms/frame, the rest of the stage "
            f"{fig['cpu_ms']['inference'] - split['decode'] - split['model']:.2f}"
        )
    for name, groups in fig["thread_cpu_s"].items():
        top = sorted(groups.items(), key=lambda x: -x[1])
        print(
            f"   {name:10s} threads, CPU s: "
            + ", ".join(f"{g} {c:.2f}" for g, c in top if c >= 0.01)
        )
    if goal is None:
        return
    mark = {True: "met", False: "MISSED"}
    print(
        f"goals: {GOAL_FPS} fps {mark[goal['fps']]}; 0 dropped {mark[goal['dropped']]} "
        f"({goal['frames_lost']} lost); p99 <= {GOAL_P99_MS:.0f} ms {mark[goal['p99']]}; "
        f"non-model work {goal['non_model_core'] * 100:.0f} % of a core (<= "
        f"{GOAL_NON_MODEL_CORE * 100:.0f} %) {mark[goal['non_model']]}; "
        f"{goal['non_model_core_without_video_decode'] * 100:.0f} % without the video decode, "
        f"{goal['non_model_core_back_to_back'] * 100:.0f} % less the model's back-to-back cost"
    )


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size is WIDTHxHEIGHT, got {text!r}") from None
    return w, h


def summary(runs: list[dict]) -> None:
    print("\n## summary")
    print(
        f"{'size':>9s} {'mode':>6s} {'shm':>3s} {'fps':>5s} {'sent':>5s} {'decided':>7s} "
        f"{'lost':>4s} {'p50 ms':>6s} {'p99 ms':>6s} {'CPU ms/frame':>12s} "
        f"{'non-model %core':>15s} {'model alone ms':>14s} {'reliable lost':>13s}"
    )
    for r in runs:
        stages = sum(v for k, v in r["cpu_ms"].items() if k in ROBOT)
        goal = r["goals"]
        reliable = r["lost_predictions"] + r["lost_decisions"] + r.get("lost_frames", 0)
        print(
            f"{r['size'][0]:>4d}x{r['size'][1]:<4d} {r['mode']:>6s} {'on' if r['shm'] else 'off':>3s} "
            f"{r['fps_decided']:5.1f} {r['sent']:5d} {r['decided']:7d} "
            f"{goal['frames_lost'] if goal else r['sent'] - r['decided']:4d} "
            f"{r['latency_ms'][0]:6.1f} {r['latency_ms'][1]:6.1f} {stages:12.2f} "
            f"{goal['non_model_core'] * 100 if goal else float('nan'):15.0f} "
            f"{r['alone']['jpeg_decode'] + r['alone']['predict']:14.2f} {reliable:13d}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.realtime", description=__doc__.splitlines()[0]
    )
    ap.add_argument(
        "--sizes",
        type=lambda s: [parse_size(v) for v in s.split(",")],
        default=list(SIZES),
        help="WxH,WxH,... (default 320x240,640x480,1280x720)",
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the camera's video")
    ap.add_argument(
        "--replay-seconds",
        type=float,
        default=40.0,
        help="length of the replay's video (it plays at hundreds of frames/s)",
    )
    ap.add_argument("--fps", type=int, default=FPS, help="the video's rate")
    ap.add_argument(
        "--warmup-s", type=float, default=2.0, help="video seconds before the measured span"
    )
    ap.add_argument("--arch", choices=sorted(perception.ARCHITECTURES), default="resnet20")
    ap.add_argument("--shm", choices=["both", "on", "off"], default="both")
    ap.add_argument(
        "--modes",
        type=lambda s: s.split(","),
        default=["camera", "replay"],
        help="camera (real time, latest-wins), replay (paced, reliable frames), or both",
    )
    ap.add_argument("--repeats", type=int, default=3, help="model-alone runs (least CPU of)")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds per run of the stages")
    ap.add_argument(
        "--no-probe",
        action="store_true",
        help="no frame reader here: no latency, and the source sends each frame to two readers",
    )
    ap.add_argument("--json", type=Path, help="also write every figure to this file")
    args = ap.parse_args(argv)
    if not args.modes or set(args.modes) - {"camera", "replay"}:
        ap.error(f"--modes: camera, replay or both, got {','.join(args.modes)}")
    print(
        f"# {machine_line()}; {args.arch} (random weights), {THREADS} torch thread(s); video "
        f"{args.fps} fps x {args.seconds:g} s (replay {args.replay_seconds:g} s), JPEG quality "
        f"{JPEG_QUALITY}, warm-up "
        f"{args.warmup_s:g} s; shm {args.shm}; modes {','.join(args.modes)}"
    )
    shms = {"both": [True, False], "on": [True], "off": [False]}[args.shm]
    folder = Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    weights = folder / f"{args.arch}.pt"
    torch.manual_seed(0)
    torch.save(perception.build(args.arch, NUM_CLASSES).state_dict(), weights)
    warmup = round(args.warmup_s * args.fps)
    runs = []
    try:
        for width, height in args.sizes:
            alone_at: dict[int, dict] = {}  # by batch
            for mode in args.modes:
                seconds = args.seconds if mode == "camera" else args.replay_seconds
                video = folder / f"clip-{width}x{height}-{seconds:g}s.mp4"
                frames = make_video(video, width, height, args.fps, seconds)
                for shm in shms:
                    topo_path = realtime_topology(
                        folder / f"{width}x{height}-{mode}-shm-{shm}",
                        free_endpoint(),
                        video,
                        frames,
                        weights,
                        args.arch,
                        shm,
                        mode,
                    )
                    load_before = os.getloadavg()[0]
                    res = run_stages(topo_path, warmup, frames, args.timeout, not args.no_probe)
                    fig = figures(res, warmup, frames, mode)
                    mean = fig["mean_batch"]
                    batch = min(BATCH_MAX, max(1, round(mean))) if mean == mean else 1
                    if batch not in alone_at:
                        alone_at[batch] = model_alone(
                            video, weights, args.arch, batch, args.repeats, batch / args.fps
                        )
                        alone_at[batch]["batch"] = batch
                    alone = alone_at[batch]
                    goal = goals(fig, alone) if mode == "camera" else None
                    label = (
                        f"{width}x{height} {mode}, shm {'on' if shm else 'off'} (load "
                        f"{load_before:.1f} before, {os.getloadavg()[0]:.1f} after)"
                    )
                    print_run(label, fig, alone, goal)
                    runs.append(
                        {
                            "size": [width, height],
                            "mode": mode,
                            "shm": shm,
                            **fig,
                            "alone": alone,
                            "goals": goal,
                        }
                    )
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    summary(runs)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine_line(), "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
