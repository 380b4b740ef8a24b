"""The bus hop, measured in one run: harvestnet's bus layer vs raw Zenoh, and a stage's latency.

    python -m harvestnet.tools.bench.bus [--frames N] [--big-frames N] [--predictions N]
                                         [--repeats R] [--shm both|on|off]

1. Throughput: frames of 150 KB and of 2.7 MB (a 1280x720 raw RGB image) and ~200 B predictions
   from a publisher process to a subscriber process over an embedded router on loopback.
   - harvestnet: Publisher + encode() per message on the sender (a frame's image is the Zenoh
     payload, its other fields the attachment: bus/codec.py), subscribe() -> Inbox -> one worker
     thread decode_all() on the receiver (what a stage does per message).
   - packed (frames only): the same layer with the image inside the msgpack payload, the form
     before the attachment (3 more copies: pack, and unpack of the copied-out payload).
   - callback: the harvestnet side decoding in Zenoh's callback, without the Inbox hand-off to a
     worker thread (which a stage needs: a slow handler must not stall Zenoh's thread): what the
     hand-off costs.
   - batched (predictions only): 32 per payload (codec.encode_batch, decode_all: what the
     inference sends for one model call), counted as messages.
   - raw: session.declare_publisher() with the same reliability/congestion settings, payloads of
     the same size, and a subscriber that only counts the bytes.
   - raw+copy: raw, with the subscriber copying each payload out (`payload.to_bytes()`): the least
     a Python reader of the bytes does, since zenoh-python's ZBytes has no buffer protocol.
   Messages received are counted against messages sent: losses are printed, never hidden. Each
   case runs with Zenoh's shared memory transport (`transport/shared_memory/enabled`) on and off.
2. Latency: prediction in -> decision out through a real sampler stage process
   (`python -m harvestnet.stages TOPOLOGY sampler`), at a modest rate, vs a raw Zenoh echo process
   (republishes what it gets) as the floor.

Not a test: it prints figures. Absolute times depend on the machine and its load; compare the
ratios printed in one run, not figures across machines.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import Wire, decode, decode_all, encode, encode_batch
from harvestnet.bus.session import Publisher, open_router, open_session, subscribe
from harvestnet.stages.base import Inbox
from harvestnet.tools.bench.common import (
    ROOT,
    SHM_KEY,
    free_endpoint,
    log_tails,
    machine_line,
    percentiles,
    start_stage,
    stop_stages,
)

# image bytes: a 250x200 RGB frame, and a 1280x720 one
FRAME_SHAPES = {"frame": [250, 200, 3], "frame720": [720, 1280, 3]}
EMBEDDING = 8  # float32s: a ~200 B prediction message
RING = 256  # the inference stage's frames ring
BATCH = 32  # predictions per payload on the batched side: the inference's batch_max


def overrides(endpoint: str, shm: bool | None, root: str) -> list[str]:
    out = [f"zenoh.router.listen=[{endpoint}]", f"storage.root={root}"]
    if shm is not None:
        out.append(f"zenoh.config={{{SHM_KEY}: {'true' if shm else 'false'}}}")
    return out


# ---- messages ------------------------------------------------------------------------------------
def frame_fields(seq: int, image: bytes, shape: list[int]) -> dict:
    return dict(
        robot="local",
        round=0,
        seq=seq,
        frame_id=f"local-r0-{seq:06d}",
        t_ns=time.time_ns(),
        image=image,
        format="raw",
        shape=shape,
        truth=None,
    )


def frame_message(seq: int, image: bytes, shape: list[int]) -> Wire:
    return encode(schemas.FRAME, **frame_fields(seq, image, shape))


def packed_frame(seq: int, image: bytes, shape: list[int]) -> bytes:
    """A frame with its image inside the msgpack payload: the wire form before the attachment
    (decode still reads it)."""
    fields = {"schema": schemas.FRAME.name, "v": schemas.FRAME.version}
    return msgpack.packb(fields | frame_fields(seq, image, shape), use_bin_type=True)


def image_of(kind: str) -> bytes:
    n = int(np.prod(FRAME_SHAPES[kind]))
    return np.random.default_rng(0).integers(0, 256, n, dtype=np.uint8).tobytes()


CONF = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32).tobytes()
EMB = np.zeros(EMBEDDING, dtype=np.float32).tobytes()


def prediction_fields(seq: int) -> dict:
    return dict(
        robot="local",
        round=0,
        seq=seq,
        frame_id=f"local-r0-{seq:06d}",
        label=3,
        conf=CONF,
        embedding=EMB,
        model_version=0,
        truth=None,
    )


def prediction_message(seq: int) -> Wire:
    return encode(schemas.PREDICTION, **prediction_fields(seq))


def raw_payload(kind: str) -> bytes:
    """What the raw side sends: as many bytes as the harvestnet side's put carries."""
    if kind == "prediction":
        return prediction_message(0).payload
    wire = frame_message(0, image_of(kind), FRAME_SHAPES[kind])
    return wire.payload + wire.attachment


def message_size(kind: str) -> int:
    return len(raw_payload(kind))


def raw_publisher(session: zenoh.Session, key: str, qos: str):
    """A plain Zenoh publisher with the settings harvestnet's Publisher uses for `qos`."""
    if qos == "frames":
        return session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA
        )
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


# ---- worker processes (spawned: a Zenoh session is never carried across a fork) -----------------
def _open(topo_path: str, ovr: list[str]) -> zenoh.Session:
    return open_session(topology.load(topo_path, ovr), "local")


def sub_worker(conn, topo_path: str, ovr: list[str]) -> None:
    session = _open(topo_path, ovr)
    conn.send("up")
    while True:
        cmd = conn.recv()
        if cmd is None:
            break
        side, qos, key, kind = cmd
        schema = schemas.PREDICTION if kind == "prediction" else schemas.FRAME
        lock = threading.Lock()
        st = {"count": 0, "bytes": 0, "malformed": 0, "disorder": 0, "first": 0, "last": 0}
        inbox = Inbox()
        layer = side not in ("raw", "raw+copy", "callback")
        if layer:
            if qos == "frames":
                inbox.add_ring("in", RING)
            sub = subscribe(session, key, qos, lambda k, p: inbox.put("in", k, p))
        elif side == "callback":

            def decode_here(_key: str, wire: Wire) -> None:
                messages, _ = decode_all(wire, schema)
                now = time.monotonic_ns()
                with lock:
                    st["count"] += len(messages)
                    st["bytes"] += len(wire)
                    st["last"] = now
                    st["first"] = st["first"] or now

            sub = subscribe(session, key, qos, decode_here)
        else:
            copy = side == "raw+copy"

            def count(sample: zenoh.Sample) -> None:
                n = len(sample.payload.to_bytes() if copy else sample.payload)
                now = time.monotonic_ns()
                with lock:
                    st["count"] += 1
                    st["bytes"] += n
                    st["last"] = now
                    st["first"] = st["first"] or now

            sub = session.declare_subscriber(key, count)
        conn.send("ready")
        stopping_at = None
        last_seq = -1
        while True:
            if stopping_at is None and conn.poll():
                conn.recv()  # the publisher is done: drain, then report
                stopping_at = time.monotonic()
            if layer:
                item = inbox.get(timeout=0.1)
                if item is not None:
                    try:
                        messages, bad = decode_all(item[2], schema)
                    except Exception:
                        st["malformed"] += 1
                        continue
                    now = time.monotonic_ns()
                    st["malformed"] += len(bad)
                    st["count"] += len(messages)
                    st["bytes"] += len(item[2])
                    for msg in messages:
                        st["disorder"] += msg["seq"] < last_seq
                        last_seq = msg["seq"]
                    st["last"] = now
                    st["first"] = st["first"] or now
                    continue
            else:
                time.sleep(0.05)
            if stopping_at is not None:
                with lock:
                    quiet = (time.monotonic_ns() - st["last"]) / 1e9 if st["last"] else 1e9
                if quiet > 0.5 and time.monotonic() - stopping_at > 0.5:
                    break
        sub.undeclare()
        st["dropped_in_ring"] = sum(inbox.dropped.values())
        conn.send(st)
    session.close()


def pub_worker(conn, topo_path: str, ovr: list[str]) -> None:
    session = _open(topo_path, ovr)
    conn.send("up")
    images = {kind: image_of(kind) for kind in FRAME_SHAPES}
    while True:
        cmd = conn.recv()
        if cmd is None:
            break
        side, qos, key, kind, n = cmd
        if side.startswith("raw"):
            zpub = raw_publisher(session, key, qos)
            payload = raw_payload(kind)
        else:
            hp = Publisher(session, key, qos)
            zpub = hp._pub
        deadline = time.monotonic() + 5
        while not zpub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched = zpub.matching_status.matching
        time.sleep(0.2)  # let the subscriber's interest settle on every link
        t0 = time.monotonic_ns()
        if side == "batched":  # predictions only
            for first in range(0, n, BATCH):
                hp.put(
                    encode_batch(
                        schemas.PREDICTION,
                        [prediction_fields(seq) for seq in range(first, min(first + BATCH, n))],
                    )
                )
        elif side in ("harvestnet", "callback", "packed") and kind != "prediction":
            make = frame_message if side == "harvestnet" else packed_frame
            image, shape = images[kind], FRAME_SHAPES[kind]
            for seq in range(n):
                hp.put(make(seq, image, shape))
        elif side in ("harvestnet", "callback"):
            for seq in range(n):
                hp.put(prediction_message(seq))
        else:
            for _ in range(n):
                zpub.put(payload)
        t1 = time.monotonic_ns()
        conn.send({"t0": t0, "t1": t1, "matched": matched})
        conn.recv()  # the subscriber has reported: undeclare
        zpub.undeclare()
        conn.send("ok")
    session.close()


def echo_worker(conn, topo_path: str, ovr: list[str], key_in: str, key_out: str) -> None:
    session = _open(topo_path, ovr)
    pub = raw_publisher(session, key_out, "stream")
    sub = session.declare_subscriber(key_in, lambda s: pub.put(s.payload))
    conn.send("up")
    conn.recv()
    sub.undeclare()
    pub.undeclare()
    session.close()


# ---- throughput ----------------------------------------------------------------------------------
SIDES = ["harvestnet", "packed", "callback", "batched", "raw", "raw+copy"]


def side_fits(side: str, kind: str) -> bool:
    if side == "batched":
        return kind == "prediction"
    return side != "packed" or kind != "prediction"


def throughput(
    topo_path: str, shm: bool | None, cases, sides, repeats: int, tmp: str
) -> list[dict]:
    ovr = overrides(free_endpoint(), shm, tmp)
    router = open_router(topology.load(topo_path, ovr))
    ctx = mp.get_context("spawn")
    sub_conn, sub_child = ctx.Pipe()
    pub_conn, pub_child = ctx.Pipe()
    procs = [
        ctx.Process(target=sub_worker, args=(sub_child, topo_path, ovr), daemon=True),
        ctx.Process(target=pub_worker, args=(pub_child, topo_path, ovr), daemon=True),
    ]
    for p in procs:
        p.start()
    assert sub_conn.recv() == "up" and pub_conn.recv() == "up"
    rows = []
    trial = 0
    try:
        for qos, kind, n in cases:
            size = message_size(kind)
            case_sides = [side for side in sides if side_fits(side, kind)]
            results = {side: [] for side in case_sides}
            for _ in range(repeats):
                for (
                    side
                ) in case_sides:  # interleaved, so a change in the machine's load hits all alike
                    trial += 1
                    key = f"bench/{os.getpid()}/{trial}"
                    sub_conn.send((side, qos, key, kind))
                    assert sub_conn.recv() == "ready"
                    pub_conn.send((side, qos, key, kind, n))
                    sent = pub_conn.recv()
                    sub_conn.send("done")
                    got = sub_conn.recv()
                    pub_conn.send("undeclare")
                    pub_conn.recv()
                    span = max(got["last"], sent["t1"]) - sent["t0"]
                    results[side].append(
                        {
                            "n": n,
                            "got": got,
                            "span_s": span / 1e9,
                            "rate": got["count"] / (span / 1e9) if got["count"] else 0.0,
                            "matched": sent["matched"],
                        }
                    )
            for side in case_sides:
                best = max(results[side], key=lambda r: r["rate"])
                rows.append(
                    {
                        "shm": shm,
                        "qos": qos,
                        "kind": kind,
                        "size": size,
                        "side": side,
                        "rate": best["rate"],
                        "mbps": best["rate"] * size / 1e6,
                        "sent": n * repeats,
                        "received": sum(r["got"]["count"] for r in results[side]),
                        "malformed": sum(r["got"]["malformed"] for r in results[side]),
                        "disorder": sum(r["got"]["disorder"] for r in results[side]),
                        "ring_drops": sum(
                            r["got"].get("dropped_in_ring", 0) for r in results[side]
                        ),
                        "unmatched": sum(not r["matched"] for r in results[side]),
                        "per_repeat_received": [r["got"]["count"] for r in results[side]],
                    }
                )
    finally:
        for c in (sub_conn, pub_conn):
            try:
                c.send(None)
            except (BrokenPipeError, OSError):
                pass
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        router.close()
    return rows


# ---- latency -------------------------------------------------------------------------------------
class Probe:
    """Publishes predictions at a fixed rate on `key_in`, stamps each, and times its answer on `key_out`."""

    def __init__(self, session: zenoh.Session, key_in: str, key_out: str):
        self.recv: dict[int, int] = {}
        self.pub = Publisher(session, key_in, "stream")

        def on_answer(sample: zenoh.Sample) -> None:
            now = time.monotonic_ns()
            msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            self.recv[msg["seq"]] = now

        self.sub = session.declare_subscriber(key_out, on_answer)

    def run(self, n: int, rate: float, warmup: int, base: int) -> dict:
        interval = 1.0 / rate
        sent: dict[int, int] = {}
        start = time.perf_counter()
        for i in range(warmup + n):
            at = start + i * interval
            while (left := at - time.perf_counter()) > 0:
                time.sleep(left if left > 0.0005 else 0)
            seq = base + i
            payload = prediction_message(seq)
            sent[seq] = time.monotonic_ns()
            self.pub.put(payload)
        end = time.monotonic() + 5
        while len([s for s in sent if s in self.recv]) < len(sent) and time.monotonic() < end:
            time.sleep(0.05)
        measured = [s for s in sent if s >= base + warmup]
        lat = np.array([(self.recv[s] - sent[s]) / 1e6 for s in measured if s in self.recv])
        p50, p99 = percentiles(lat)
        return {
            "n": len(measured),
            "lost": len(measured) - len(lat),
            "p50": p50,
            "p99": p99,
            "max": float(lat.max()) if len(lat) else float("nan"),
            "achieved_rate": (warmup + n) / (time.perf_counter() - start),
        }

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()


def latency(
    topo_path: str, shm: bool | None, n: int, rate: float, repeats: int, tmp: str
) -> list[tuple[str, dict]]:
    ovr = overrides(free_endpoint(), shm, tmp)
    topo = topology.load(topo_path, ovr)
    router = open_router(topo)
    session = open_session(topo, "local")
    sampler = topo.stages["sampler"]
    rows = []
    procs: dict[str, subprocess.Popen] = {}
    logs: dict = {}
    ctx = mp.get_context("spawn")
    echo_conn, echo_child = ctx.Pipe()
    echo_in, echo_out = f"bench/{os.getpid()}/echo/in", f"bench/{os.getpid()}/echo/out"
    echo = ctx.Process(
        target=echo_worker, args=(echo_child, topo_path, ovr, echo_in, echo_out), daemon=True
    )
    try:
        # the sampler stage, as the launcher starts it
        beats: list[dict] = []
        hb = subscribe(
            session,
            keys.heartbeat_key(topo.pipeline, "local", "sampler"),
            "state",
            lambda k, p: beats.append(decode(p, schemas.HEARTBEAT)),
        )
        sets = [arg for o in ovr for arg in ("--set", o)]
        proc = procs["sampler"] = start_stage(Path(topo_path), "sampler", logs, sets)
        echo.start()
        assert echo_conn.recv() == "up"
        end = time.monotonic() + 60
        while not any(b["state"] == "running" for b in beats):
            if proc.poll() is not None or time.monotonic() > end:
                why = log_tails(logs, 2000) if proc.poll() is not None else "timeout"
                raise RuntimeError(f"the sampler stage did not come up: {why}")
            time.sleep(0.05)
        stage = Probe(session, sampler.inputs["predictions"][0], sampler.outputs["decisions"])
        floor = Probe(session, echo_in, echo_out)
        time.sleep(0.5)
        results = {"sampler stage": [], "raw Zenoh echo": []}
        base = 0
        for _ in range(repeats):
            for name, probe in (("sampler stage", stage), ("raw Zenoh echo", floor)):
                results[name].append(probe.run(n, rate, warmup=100, base=base))
                base += n + 100
        for name, rs in results.items():
            best = min(rs, key=lambda r: r["p50"])
            best = {**best, "lost": sum(r["lost"] for r in rs), "n": sum(r["n"] for r in rs)}
            rows.append((name, best))
        counters = beats[-1]["counters"] if beats else {}
        rows.append(
            (
                "sampler counters",
                {k: v for k, v in counters.items() if k.startswith(("in.", "out.", "malformed"))},
            )
        )
        stage.close()
        floor.close()
        hb.undeclare()
    finally:
        stop_stages(procs, ["sampler"])
        try:
            echo_conn.send("stop")
        except (BrokenPipeError, OSError):
            pass
        echo.join(timeout=10)
        if echo.is_alive():
            echo.kill()
        session.close()
        router.close()
    return rows


def codec_costs(repeats: int = 5) -> list[tuple]:
    """(message, form, bytes, encode µs, copy-out µs, decode µs) per message, in-process: what the
    harvestnet side does beyond a raw put and a raw subscriber that only counts."""
    rows = []
    cases = [
        (kind, form, n, schemas.FRAME)
        for kind, n in (("frame", 2000), ("frame720", 100))
        for form in ("harvestnet", "packed")
    ] + [("prediction", "harvestnet", 20000, schemas.PREDICTION)]
    for kind, form, n, schema in cases:
        if kind == "prediction":
            make = prediction_message
        else:
            image, shape = image_of(kind), FRAME_SHAPES[kind]
            wrap = frame_message if form == "harvestnet" else packed_frame
            make = lambda i, wrap=wrap, image=image, shape=shape: wrap(i, image, shape)  # noqa: E731
        wire = make(0)
        wire = wire if isinstance(wire, Wire) else Wire(wire)
        # what a subscriber is handed, as zenoh-python holds it (the same copy-out as wire_of)
        payload = zenoh.ZBytes(wire.payload)
        attachment = None if wire.attachment is None else zenoh.ZBytes(wire.attachment)

        def copy_out(_i):
            return Wire(payload.to_bytes(), None if attachment is None else attachment.to_bytes())

        def best(fn):
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                for i in range(n):
                    fn(i)
                times.append(time.perf_counter() - t)
            return min(times) / n * 1e6

        rows.append(
            (
                kind,
                form,
                len(wire),
                best(make),
                best(copy_out),
                best(lambda i, wire=wire: decode(wire, schema)),
            )
        )
    return rows


# ---- main ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.bus", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--topology", default=str(ROOT / "topology.yaml"))
    ap.add_argument("--frames", type=int, default=2000, help="150 KB frames per throughput run")
    ap.add_argument(
        "--big-frames", type=int, default=300, help="2.7 MB (720p raw) frames per throughput run"
    )
    ap.add_argument("--predictions", type=int, default=20000, help="predictions per throughput run")
    ap.add_argument(
        "--repeats", type=int, default=3, help="best of R for rates; losses summed over all R"
    )
    ap.add_argument("--shm", choices=["both", "on", "off"], default="both")
    ap.add_argument(
        "--sides",
        default=",".join(SIDES),
        help=f"which of {', '.join(SIDES)} to run (raw is always run)",
    )
    ap.add_argument(
        "--no-frames-qos", action="store_true", help="skip the latest-wins (frames) case"
    )
    ap.add_argument("--latency-n", type=int, default=2000, help="predictions per latency run")
    ap.add_argument(
        "--latency-rate", type=float, default=500.0, help="predictions/s sent in the latency runs"
    )
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args(argv)
    print(
        f"# {machine_line()}, msgpack {'.'.join(map(str, msgpack.version))}; "
        "loopback TCP via an embedded router, peer sessions"
    )
    tmp = tempfile.mkdtemp(prefix="bench-bus-")
    shms = {"both": [True, False], "on": [True], "off": [False]}[args.shm]
    sides = [s for s in SIDES if s in args.sides.split(",") or s == "raw"]

    if not args.skip_throughput:
        frames = [("frame", args.frames), ("frame720", args.big_frames)]
        cases = [("stream", kind, n) for kind, n in frames]
        cases.append(("stream", "prediction", args.predictions))
        if not args.no_frames_qos:
            cases += [("frames", kind, n) for kind, n in frames]
        print(
            f"\n## throughput: one publisher process -> one subscriber process, best of {args.repeats}"
        )
        print(
            "   received/sent summed over all repeats; rate = received / (last receipt - first send)"
        )
        print(
            "   /raw, /raw+copy: this side's rate over raw Zenoh's and raw+copy's, in the same run"
        )
        hdr = (
            f"{'shm':4s} {'qos':7s} {'message':>12s} {'side':10s} {'msgs/s':>9s} {'MB/s':>8s} {'recv/sent':>13s} "
            f"{'lost':>5s} {'/raw':>6s} {'/raw+copy':>9s}"
        )
        print(hdr)
        for shm in shms:
            rows = throughput(args.topology, shm, cases, sides, args.repeats, tmp)
            for qos, kind, _ in cases:
                pair = {r["side"]: r for r in rows if r["qos"] == qos and r["kind"] == kind}
                for side in pair:
                    r = pair[side]
                    ratios = [
                        f"{r['rate'] / pair[base]['rate']:.2f}"
                        if side not in ("raw", base) and pair.get(base, {}).get("rate")
                        else ""
                        for base in ("raw", "raw+copy")
                    ]
                    lost = r["sent"] - r["received"]
                    print(
                        f"{'on' if shm else 'off':4s} {qos:7s} {r['size']:>10,d} B {side:10s} {r['rate']:9,.0f} "
                        f"{r['mbps']:8.1f} {r['received']:>6d}/{r['sent']:<6d} {lost:5d} {ratios[0]:>6s} "
                        f"{ratios[1]:>9s}"
                    )
                    extras = []
                    if r["ring_drops"]:
                        extras.append(f"{r['ring_drops']} dropped by the reader's ring ({RING})")
                    if r["malformed"]:
                        extras.append(f"{r['malformed']} malformed")
                    if r["disorder"]:
                        extras.append(f"{r['disorder']} out of order")
                    if r["unmatched"]:
                        extras.append(f"{r['unmatched']} runs without a matched subscriber")
                    if lost and qos == "stream":
                        extras.append(
                            f"RELIABLE LOSS; per repeat received {r['per_repeat_received']}"
                        )
                    if qos == "frames":
                        extras.append(f"delivered share {r['received'] / r['sent']:.2f}")
                    if extras:
                        print(f"{'':>29s}-> " + "; ".join(extras))
            sys.stdout.flush()

    if not args.skip_throughput:
        print(
            "\n## in-process cost per message of what the harvestnet side adds (no bus), best of 5"
        )
        print(
            f"{'message':>12s} {'form':10s} {'encode µs':>10s} {'copy-out µs':>12s} {'decode µs':>10s} "
            f"{'sum µs':>8s} {'msgs/s ceiling':>15s}"
        )
        for _kind, form, size, enc_us, out_us, dec_us in codec_costs():
            total = enc_us + out_us + dec_us
            print(
                f"{size:>10,d} B {form:10s} {enc_us:10.1f} {out_us:12.1f} {dec_us:10.1f} {total:8.1f} "
                f"{1e6 / max(enc_us, out_us + dec_us):15,.0f}"
            )
        print(
            "   copy-out: payload and attachment to Python bytes (session.wire_of); ceiling: one message per\n"
            "   max(sender's encode, receiver's copy-out + decode), both on their own core"
        )

    if not args.skip_latency:
        shm = shms[-1]
        print(
            f"\n## latency: prediction in -> decision out, {args.latency_rate:.0f}/s, {args.latency_n} per run "
            f"(+100 warm-up), best p50 of {args.repeats}; shm {'on' if shm else 'off'}"
        )
        print(
            f"{'path':22s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'lost':>5s} {'sent/s':>7s}"
        )
        rows = latency(args.topology, shm, args.latency_n, args.latency_rate, args.repeats, tmp)
        for name, r in rows:
            if name == "sampler counters":
                print(f"   sampler heartbeat counters: {r}")
                continue
            print(
                f"{name:22s} {r['p50']:8.3f} {r['p99']:8.3f} {r['max']:8.3f} {r['lost']:5d} {r['achieved_rate']:7.0f}"
            )
        (_, sr), (_, er) = rows[0], rows[1]
        print(
            f"   stage - floor: p50 {sr['p50'] - er['p50']:+.3f} ms, p99 {sr['p99'] - er['p99']:+.3f} ms"
        )
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
