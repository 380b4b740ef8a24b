"""Feedback latency, measured in one run: a new θ or model published -> the first decision or prediction using it.

    python -m harvestnet.tools.bench.feedback [--frames N] [--updates N] [--lockstep-rounds N] [--seed S]

The robot's stages (source -> inference -> sampler, the topology's defaults otherwise) run as real
`python -m harvestnet.stages` processes. Their `model` and `params` inputs are raw keys that this
process publishes on, playing the cloud: Model messages as the trainer sends them (a small_cnn
payload from perception.model_to_bytes, state QoS) and Params messages as the tuner sends them.
The cache writer is left out: it is not on the feedback path.

1. live mode (the source never waits): after a warm-up, θ and model updates are published one at a
   time, each after a random pause of up to one round, so they land at random points of a round.
   Both take effect only at a round boundary (stages/sampler.py `_start_round`, stages/inference.py
   `on_frames`), so the latency to first use is mostly the rest of the round in progress. Also
   timed: publish -> the stage's `ready` reply, i.e. what the latency would be if the stage used the
   new value on receipt. The version shows in Decision.params_version (and .threshold) and in
   Prediction.model_version (copied into Decision.model_version).
2. lockstep: this process publishes model v(r+1) and θ v(r+2) as soon as the sampler's end marker
   of round r arrives; the source starts round r+1 once inference and sampler reply `ready`. Timed
   from publish: each `ready`, the source's round-start marker, the first prediction and decision
   of round r+1 (they carry the new versions).

Baseline in the same run, on the same router: the raw Zenoh round trip (publish -> a plain echo
process -> back here) for a Params-sized and a Model-sized payload, before the stages start and
again while the live pipeline runs.

Not a test: it prints figures. Absolute times depend on the machine and its load; compare the
ratios printed in one run, not figures across machines.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from harvestnet import perception, topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all, encode
from harvestnet.bus.session import Publisher, open_router, open_session, subscribe
from harvestnet.stages import frame_source, inference
from harvestnet.tools.bench.bus import echo_worker, raw_publisher
from harvestnet.tools.bench.common import (
    free_endpoint,
    log_tails,
    machine_line,
    percentiles,
    start_stage,
    stop_stages,
    wait_until,
    write_topology,
)

ROBOT = ["sampler", "inference", "source"]  # start order: consumers first


def model_key(pipeline: str) -> str:  # where a trainer on host `cloud` would publish
    return keys.port_key(pipeline, "cloud", "trainer", "model")


def params_key(pipeline: str) -> str:
    return keys.port_key(pipeline, "cloud", "tuner", "params")


def feedback_topology(
    folder: Path, pipeline: str, endpoint: str, mode: str, frames: int, rounds: int
) -> Path:
    source_inputs = {"progress": "inference.predictions"}
    if mode == "lockstep":
        source_inputs["ready"] = ["inference.ready", "sampler.ready"]
    topo = {
        "pipeline": pipeline,
        "zenoh": {
            "mode": "peer",
            "router": {"embedded": True, "listen": [endpoint]},
        },
        "hosts": {"local": {}},
        "rounds": {"count": rounds, "frames_per_round": frames, "mode": mode},
        "storage": {"root": str(folder / "run")},
        "stages": {
            "source": {
                "kind": "frame_source",
                "params": {"source": {"kind": "builtin"}, "seed": 0, "encoding": "png"},
                "inputs": source_inputs,
            },
            "inference": {
                "kind": "inference",
                "inputs": {
                    "frames": "source.frames",
                    "rounds": "source.rounds",
                    "model": model_key(pipeline),
                },
            },
            "sampler": {
                "kind": "sampler",
                "params": {
                    "policy": "threshold",
                    "targets": [3],
                    "cache_size": 40,
                    "threshold": 0.5,
                },
                "inputs": {
                    "predictions": "inference.predictions",
                    "rounds": "inference.rounds",
                    "params": params_key(pipeline),
                },
            },
        },
    }
    return write_topology(folder / f"{pipeline}.yaml", topo)


# ---- the cloud's messages, in the trainer's and the tuner's schema ------------------------------
def model_payloads(n: int) -> list[bytes]:
    """n small_cnn Model messages, version i at index i, each with its own weights (as after a retrain)."""
    out = []
    for v in range(n):
        torch.manual_seed(v)
        model = perception.build("small_cnn", 4)
        meta = {
            "version": v,
            "through_round": v - 1,
            "dataset_version": v,
            "classes": ["road", "vehicle", "pedestrian", "road_work"],
            "metrics": {"accuracy": 0.0, "target_f1": 0.0},
        }
        payload = perception.model_to_bytes(model, "small_cnn", {"num_classes": 4}, meta)
        out.append(
            encode(
                schemas.MODEL,
                version=v,
                through_round=v - 1,
                arch="small_cnn",
                payload=payload,
                dataset_version=v,
                metrics=meta["metrics"],
            )
        )
    return out


def params_message(version: int, through_round: int, model_version: int, threshold: float) -> bytes:
    fit = {
        "on": "val",
        "auc": 1.0,
        "n_pos": 4,
        "n_neg": 62,
        "coef": 1.0,
        "intercept": -threshold,
        "fallback": None,
    }
    return encode(
        schemas.PARAMS,
        version=version,
        through_round=through_round,
        model_version=model_version,
        targets=[3],
        threshold=threshold,
        method="logistic",
        fit=fit,
        score="confidence",
        references=None,
    )


# ---- what comes back ----------------------------------------------------------------------------
class Watch:
    """Stamps (monotonic ns, on arrival in Zenoh's callback) the first prediction/decision carrying
    each version, each stage's ready reply per version, and round markers."""

    def __init__(self, session, topo):
        self.lock = threading.Lock()
        self.pred_model: dict[int, int] = {}  # model version -> first prediction carrying it
        self.dec_params: dict[
            int, tuple[int, int]
        ] = {}  # params version -> (t, round) of the first decision
        self.dec_model: dict[int, int] = {}
        self.first_dec_round: dict[int, int] = {}  # round -> its first decision
        self.ready: dict[tuple[str, int], int] = {}  # (stage, version) -> t
        self.source_start: dict[int, int] = {}
        self.sampler_end: dict[int, int] = {}
        self.decisions = 0
        st = topo.stages
        self.subs = [
            subscribe(
                session, st["inference"].outputs["predictions"], "stream", self._on_prediction
            ),
            subscribe(session, st["sampler"].outputs["decisions"], "stream", self._on_decision),
            subscribe(session, st["source"].outputs["rounds"], "stream", self._on_source_round),
            subscribe(session, st["sampler"].outputs["rounds"], "stream", self._on_sampler_round),
            subscribe(session, st["inference"].outputs["ready"], "state", self._on_ready),
            subscribe(session, st["sampler"].outputs["ready"], "state", self._on_ready),
        ]

    def _on_prediction(self, _k, payload):
        now = time.monotonic_ns()
        messages, _ = decode_all(payload, schemas.PREDICTION)
        with self.lock:
            for m in messages:
                self.pred_model.setdefault(m["model_version"], now)

    def _on_decision(self, _k, payload):
        now = time.monotonic_ns()
        messages, _ = decode_all(payload, schemas.DECISION)
        with self.lock:
            for m in messages:
                self.decisions += 1
                self.dec_params.setdefault(m["params_version"], (now, m["round"]))
                self.dec_model.setdefault(m["model_version"], now)
                self.first_dec_round.setdefault(m["round"], now)

    def _on_source_round(self, _k, payload):
        now = time.monotonic_ns()
        m = decode(payload, schemas.ROUND)
        if m["event"] == "start":
            with self.lock:
                self.source_start[m["round"]] = now

    def _on_sampler_round(self, _k, payload):
        now = time.monotonic_ns()
        m = decode(payload, schemas.ROUND)
        if m["event"] == "end":
            with self.lock:
                self.sampler_end[m["round"]] = now

    def _on_ready(self, _k, payload):
        now = time.monotonic_ns()
        m = decode(payload, schemas.READY)
        with self.lock:
            self.ready.setdefault((m["stage"], m["version"]), now)

    def get(self, table: str, key, timeout: float):
        end = time.monotonic() + timeout
        while True:
            with self.lock:
                if key in getattr(self, table):
                    return getattr(self, table)[key]
            if time.monotonic() > end:
                return None
            time.sleep(0.001)

    def close(self):
        for s in self.subs:
            s.undeclare()


# ---- the raw bus round trip ---------------------------------------------------------------------
class Echo:
    """A plain Zenoh echo process (bus.py's, spawned) and a ping-pong timer against it."""

    def __init__(self, session, topo_path: Path):
        tag = f"bench/{os.getpid()}/echo"
        self.key_in, self.key_out = f"{tag}/in", f"{tag}/out"
        ctx = mp.get_context("spawn")  # a Zenoh session is never carried across a fork
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(
            target=echo_worker,
            args=(child, str(topo_path), [], self.key_in, self.key_out),
            daemon=True,
        )
        self.proc.start()
        assert self.conn.recv() == "up"
        self.got: dict[int, int] = {}
        self.cv = threading.Condition()
        self.pub = raw_publisher(session, self.key_in, "stream")

        def back(sample):
            now = time.monotonic_ns()
            seq = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            with self.cv:
                self.got[seq] = now
                self.cv.notify()

        self.sub = session.declare_subscriber(self.key_out, back)
        self.seq = 0
        time.sleep(0.5)  # let the routes settle

    def rtt_ms(self, size: int, n: int, gap_s: float = 0.01) -> np.ndarray:
        out = []
        pad = bytes(max(0, size - 8))
        for _ in range(n):
            self.seq += 1
            t0 = time.monotonic_ns()
            self.pub.put(self.seq.to_bytes(8, "little") + pad)
            with self.cv:
                self.cv.wait_for(lambda: self.seq in self.got, timeout=2.0)
            if self.seq in self.got:
                out.append((self.got[self.seq] - t0) / 1e6)
            time.sleep(gap_s)
        return np.array(out)

    def close(self):
        self.sub.undeclare()
        self.pub.undeclare()
        try:
            self.conn.send("stop")
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()


# ---- the runs -----------------------------------------------------------------------------------
def start_robot(
    topo_path: Path,
    session,
    topo,
    watch: Watch,
    models: list[bytes],
    pubs: dict,
    first_params: int,
    timeout: float,
):
    """Model v0 and θ v(first_params) are on the bus (state QoS) before the stages start, as after
    the cloud's bootstrap; the consumers start first and the source once both hold them."""
    procs, logs, beats = {}, {}, {}
    hb = [
        subscribe(
            session,
            keys.heartbeat_key(topo.pipeline, "local", n),
            "state",
            lambda k, p: beats.__setitem__(keys.parse(k)[2], decode(p, schemas.HEARTBEAT)),
        )
        for n in ROBOT
    ]
    pubs["model"].put(models[0])
    pubs["params"].put(params_message(first_params, -1, 0, 0.5))
    try:
        for name in ROBOT:
            if name == "source":
                wait_until(
                    lambda: (
                        watch.ready.get(("inference", 0))
                        and watch.ready.get(("sampler", first_params))
                    ),
                    "the consumers' ready replies",
                    timeout,
                    procs,
                    logs,
                )
                wait_until(
                    lambda: all(
                        beats.get(n, {}).get("state", "starting") != "starting" for n in procs
                    ),
                    "the consumers' heartbeats",
                    timeout,
                    procs,
                    logs,
                )
            procs[name] = start_stage(topo_path, name, logs)
    except BaseException:
        stop_stages(procs, list(reversed(ROBOT)))
        raise
    finally:
        for s in hb:
            s.undeclare()
    return procs, logs


def run_live(
    session,
    topo_path: Path,
    echo: Echo,
    models: list[bytes],
    updates: int,
    timeout: float,
    rng: random.Random,
    sizes: dict,
) -> dict:
    topo = topology.load(topo_path)
    watch = Watch(session, topo)
    pubs = {
        "model": Publisher(session, model_key(topo.pipeline), "state"),
        "params": Publisher(session, params_key(topo.pipeline), "state"),
    }
    procs, logs = start_robot(topo_path, session, topo, watch, models, pubs, 1, timeout)
    out = {"theta": [], "model": [], "loaded": {}}
    try:
        wait_until(lambda: 3 in watch.source_start, "round 3 (warm-up)", timeout, procs, logs)
        with watch.lock:
            starts = sorted(watch.source_start.items())
        round_s = (
            (starts[-1][1] - starts[1][1]) / 1e9 / (len(starts) - 2)
        )  # only to pick the pauses
        t_rate = (time.monotonic(), watch.decisions, starts[-1][0])
        theta_v, model_v = 1, 0
        for _ in range(updates):
            for what in ("theta", "model"):
                time.sleep(rng.uniform(0, round_s))  # a random point of the round in progress
                if what == "theta":
                    theta_v += 1
                    payload = params_message(theta_v, theta_v - 2, model_v, rng.uniform(0.45, 0.55))
                    v, stage, table = theta_v, "sampler", "dec_params"
                else:
                    model_v += 1
                    payload, v, stage, table = models[model_v], model_v, "inference", "pred_model"
                t0 = time.monotonic_ns()
                pubs["params" if what == "theta" else "model"].put(payload)
                used = watch.get(table, v, timeout=10 * round_s + 5)
                ready = watch.get("ready", (stage, v), timeout=1)
                if used is None:
                    raise RuntimeError(f"{what} v{v} was never used:\n{log_tails(logs)}")
                t_used = used[0] if what == "theta" else used
                with watch.lock:
                    # the round it took effect in: the first round whose first decision came after publish
                    later = [r for r, t in watch.first_dec_round.items() if t > t0]
                    boundary = min(later) if later else None
                    r_used = used[1] if what == "theta" else None
                    start = watch.source_start.get(r_used) if r_used is not None else None
                out[what].append(
                    {
                        "used_ms": (t_used - t0) / 1e6,
                        "ready_ms": (ready - t0) / 1e6 if ready else None,
                        "next_round": r_used == boundary if r_used is not None else None,
                        "start_to_use_ms": (t_used - max(start, t0)) / 1e6 if start else None,
                    }
                )
        with watch.lock:
            out["fps"] = (watch.decisions - t_rate[1]) / (time.monotonic() - t_rate[0])
            starts = sorted((r, t) for r, t in watch.source_start.items() if r >= t_rate[2])
        out["round_s"] = (
            (starts[-1][1] - starts[0][1]) / 1e9 / (len(starts) - 1)
        )  # over the updates
        out["loaded"] = {
            name: echo.rtt_ms(size, n) for name, (size, n) in sizes.items()
        }  # stages still running
    finally:
        stop_stages(procs, list(reversed(ROBOT)))
        watch.close()
        for p in pubs.values():
            p.undeclare()
    return out


def run_lockstep(
    session, topo_path: Path, models: list[bytes], rounds: int, timeout: float, rng: random.Random
) -> list[dict]:
    topo = topology.load(topo_path)
    watch = Watch(session, topo)
    pubs = {
        "model": Publisher(session, model_key(topo.pipeline), "state"),
        "params": Publisher(session, params_key(topo.pipeline), "state"),
    }
    procs, logs = start_robot(topo_path, session, topo, watch, models, pubs, 1, timeout)
    rows = []
    try:
        for r in range(rounds - 1):
            wait_until(
                lambda: r in watch.sampler_end,
                f"the sampler's end of round {r}",
                timeout,
                procs,
                logs,
            )
            # as the cloud answers round r: the model trained through r, then the θ fitted for it
            mv, pv = r + 1, r + 2
            t0 = time.monotonic_ns()
            pubs["model"].put(models[mv])
            t1 = time.monotonic_ns()
            pubs["params"].put(params_message(pv, r, mv, rng.uniform(0.45, 0.55)))
            got = {
                "inference ready": watch.get("ready", ("inference", mv), timeout),
                "sampler ready": watch.get("ready", ("sampler", pv), timeout),
                "source starts the round": watch.get("source_start", r + 1, timeout),
                "first prediction (model_version)": watch.get("pred_model", mv, timeout),
                "first decision (params_version)": (
                    watch.get("dec_params", pv, timeout) or (None,)
                )[0],
            }
            if any(v is None for v in got.values()):
                raise RuntimeError(f"round {r + 1}: feedback not used: {got}\n{log_tails(logs)}")
            rows.append(
                {k: (v - t0) / 1e6 for k, v in got.items()} | {"model put ms": (t1 - t0) / 1e6}
            )
    finally:
        stop_stages(procs, list(reversed(ROBOT)))
        watch.close()
        for p in pubs.values():
            p.undeclare()
    return rows


def render_ms(frames: int) -> float:
    """How long the built-in source takes to render a round before its first frame (in-process, median of 3):
    round_stream makes the round's random draws up front, then renders track by track."""
    from harvestnet import scenario

    cfg = scenario.ScenarioConfig(frames_per_round=frames, rounds=10)
    times = []
    for r in (1, 2, 3):
        t = time.perf_counter()
        next(scenario.round_stream(cfg, r))
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def line(name: str, values, ref: float | None = None, extra: str = "") -> str:
    p50, p99 = percentiles(values)
    ratio = f"{p50 / ref:8.0f}" if ref else f"{'':8s}"
    return (
        f"{name:52s} {p50:9.2f} {p99:9.2f} {max(values) if len(values) else float('nan'):9.2f} "
        f"{len(values):4d} {ratio}  {extra}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.feedback", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--frames", type=int, default=500, help="frames per round in live mode")
    ap.add_argument(
        "--updates", type=int, default=25, help="live mode: θ updates and as many model updates"
    )
    ap.add_argument(
        "--lockstep-rounds",
        type=int,
        default=21,
        help="lockstep rounds (one feedback per boundary)",
    )
    ap.add_argument("--lockstep-frames", type=int, default=200, help="frames per round in lockstep")
    ap.add_argument(
        "--pings",
        type=int,
        default=200,
        help="echo round trips per baseline payload (model: a fifth)",
    )
    ap.add_argument("--seed", type=int, default=0, help="the random publish points")
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args(argv)
    # the topologies leave these at their defaults: print what the stages will use
    inference_defaults, source_defaults = inference.Params(), frame_source.Params()
    print(
        f"# {machine_line()}; stage defaults (inference batch_wait_ms "
        f"{inference_defaults.batch_wait_ms:g}, batch_max {inference_defaults.batch_max}; "
        f"source window {source_defaults.window}, PNG); "
        f"small_cnn models; loopback TCP via an embedded router, peer sessions"
    )
    folder = Path(tempfile.mkdtemp(prefix="bench-feedback-"))
    endpoint = free_endpoint()
    # stopped when the updates are done
    live = feedback_topology(folder, "fblive", endpoint, "live", args.frames, 100_000)
    step = feedback_topology(
        folder, "fbstep", endpoint, "lockstep", args.lockstep_frames, args.lockstep_rounds
    )
    rng = random.Random(args.seed)
    models = model_payloads(max(args.updates, args.lockstep_rounds) + 2)
    sizes = {
        "Params": (len(params_message(2, 0, 1, 0.5)), args.pings),
        "Model": (len(models[1]), max(10, args.pings // 5)),
    }
    topo = topology.load(live)
    router = open_router(topo)  # one router for both topologies and the echo
    session = open_session(topo, "local")
    echo = None
    try:
        echo = Echo(session, live)
        idle = {name: echo.rtt_ms(size, n) for name, (size, n) in sizes.items()}
        res = run_live(session, live, echo, models, args.updates, args.timeout, rng, sizes)
        steps = run_lockstep(session, step, models, args.lockstep_rounds, args.timeout, rng)
    finally:
        if echo is not None:
            echo.close()
        session.close()
        router.close()
        shutil.rmtree(folder, ignore_errors=True)
    load = os.getloadavg()

    hdr = f"{'what':52s} {'p50 ms':>9s} {'p99 ms':>9s} {'max ms':>9s} {'n':>4s} {'x echo':>8s}"
    print(
        "\n## baseline: raw Zenoh round trip, publish -> echo process -> back, same router (ping-pong, 10 ms apart)"
    )
    print(hdr)
    for name, (size, _) in sizes.items():
        print(line(f"{name} ({size:,d} B), stages not started", idle[name]))
    for name, (size, _) in sizes.items():
        print(line(f"{name} ({size:,d} B), live pipeline running", res["loaded"][name]))
    echo_live = {n: percentiles(res["loaded"][n])[0] for n in sizes}
    echo_idle = {n: percentiles(idle[n])[0] for n in sizes}

    print(
        f"\n## live mode: rounds of {args.frames} frames, {res['round_s'] * 1e3:.0f} ms each at "
        f"{res['fps']:,.0f} frames/s; {args.updates} θ and {args.updates} model updates at random points of a round"
    )
    print(
        "   x echo: p50 / the raw round trip's p50 for the same payload, measured while the live pipeline ran"
    )
    print(hdr)
    th, mo = res["theta"], res["model"]
    print(
        line(
            "θ: publish -> sampler's ready (θ received)",
            [u["ready_ms"] for u in th if u["ready_ms"]],
            echo_live["Params"],
        )
    )
    print(
        line(
            "θ: publish -> first decision with its params_version",
            [u["used_ms"] for u in th],
            echo_live["Params"],
            f"p50/round {percentiles([u['used_ms'] for u in th])[0] / 1e3 / res['round_s']:.2f}",
        )
    )
    print(
        line(
            "   of which: source's round start -> that decision",
            [u["start_to_use_ms"] for u in th if u["start_to_use_ms"] is not None],
        )
    )
    print(
        f"   (the built-in source renders a round of {args.frames} frames before its first frame goes out: "
        f"{render_ms(args.frames):.0f} ms in-process, now)"
    )
    print(
        line(
            "model: publish -> inference's ready (decoded)",
            [u["ready_ms"] for u in mo if u["ready_ms"]],
            echo_live["Model"],
        )
    )
    print(
        line(
            "model: publish -> first prediction with its model_version",
            [u["used_ms"] for u in mo],
            echo_live["Model"],
            f"p50/round {percentiles([u['used_ms'] for u in mo])[0] / 1e3 / res['round_s']:.2f}",
        )
    )
    nxt = sum(bool(u["next_round"]) for u in th)
    print(
        f"   θ took effect in the first round whose decisions began after the publish in {nxt}/{len(th)} updates"
        + (
            ""
            if nxt == len(th)
            else "; in the others one round later (the θ reached the sampler after that "
            "round's first prediction)"
        )
    )

    print(
        f"\n## lockstep: rounds of {args.lockstep_frames} frames; model v(r+1) and θ v(r+2) published on the "
        f"sampler's end of round r ({len(steps)} boundaries)"
    )
    print("   x echo: p50 / the raw round trip's p50 for a Model-sized payload, stages not started")
    print(hdr)
    for k in steps[0]:
        if k == "model put ms":
            continue
        print(line(f"publish -> {k}", [s[k] for s in steps], echo_idle["Model"]))
    print(
        line("   (Publisher.put of the Model message itself)", [s["model put ms"] for s in steps])
    )
    print(
        f"   (rendering a round of {args.lockstep_frames} frames in-process, "
        f"now: {render_ms(args.lockstep_frames):.0f} ms)"
    )
    print(
        f"\n   load after the runs {load[0]:.1f}; Model message {sizes['Model'][0]:,d} B, "
        f"Params {sizes['Params'][0]:,d} B"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
