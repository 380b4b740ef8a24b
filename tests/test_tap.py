"""harvestnet-tap and harvestnet-replay on a real router, with a real sampler process and traffic
this test publishes."""

import base64
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh
from conftest import ROOT, free_port, wait_for
from mcap.reader import make_reader

from harvestnet import topology
from harvestnet.bus import keys, qos, records, schemas
from harvestnet.bus.codec import decode, decode_all, encode, encode_batch
from harvestnet.bus.session import Publisher, open_router, open_session, subscribe
from harvestnet.images import decode_image, encode_image
from harvestnet.stages import registry
from harvestnet.tools import client, replay

RATE_HZ = 50  # frames and predictions the test publishes per second
SPARE = "taplist"  # a pipeline of its own on the same router, for the test that stops its sampler
CONF = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32)
IMAGE = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
PNG = encode_image(IMAGE, "png")
JUNK = b"\xc1 not msgpack"


@dataclass
class Bus:
    endpoint: str
    overrides: list[str]
    topo: topology.Topology
    session: zenoh.Session
    spare: subprocess.Popen  # the sampler of pipeline SPARE

    def connect(self, pipeline: str = "demo") -> list[str]:
        """Tap arguments without a topology file (fast: nothing to validate)."""
        return ["--connect", self.endpoint, "--pipeline", pipeline]

    def topology(self, *extra: str) -> list[str]:
        return [
            "--topology",
            "topology.yaml",
            *(a for o in [*self.overrides, *extra] for a in ("--set", o)),
        ]

    def key(self, stage: str, port: str) -> str:
        return self.topo.stages[stage].outputs[port]


def start_stage(overrides: list[str], name: str) -> subprocess.Popen:
    argv = [
        sys.executable,
        "-m",
        "harvestnet.stages",
        "topology.yaml",
        name,
        "--parent-pid",
        str(os.getpid()),
    ]
    for o in overrides:  # with --parent-pid the stage stops itself should this test process die
        argv += ["--set", o]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGCONT)  # in case a test left it stopped
        proc.kill()
        proc.wait()


def wait_for_beat(session, pipeline: str, stage: str, timeout: float = 30.0) -> None:
    beat = threading.Event()
    sub = subscribe(
        session, keys.heartbeat_key(pipeline, "local", stage), "state", lambda k, p: beat.set()
    )
    try:
        assert beat.wait(timeout), f"stage {stage} of {pipeline} never beat"
    finally:
        sub.undeclare()


def run_all(
    *commands: list[str], module: str = "harvestnet.tools.tap", timeout: float = 30
) -> list:
    """Run tool invocations in parallel (each is a process of its own); CompletedProcess-like results."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", module, *c],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for c in commands
    ]
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            results.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return results


class Traffic(threading.Thread):
    """Frames and predictions (which the sampler turns into decisions) at RATE_HZ, and some junk."""

    def __init__(self, bus: Bus):
        super().__init__(daemon=True)
        self.frames = Publisher(bus.session, bus.key("source", "frames"), "frames")
        self.predictions = Publisher(bus.session, bus.key("inference", "predictions"), "stream")
        self.junk = Publisher(bus.session, "harvestnet/demo/local/junk/out", "stream")
        self.done = threading.Event()

    def run(self) -> None:
        start, seq, batch = time.monotonic(), 0, []
        while not self.done.wait(max(0.0, start + seq / RATE_HZ - time.monotonic())):
            fid = f"local-r0-{seq:06d}"
            self.frames.put(
                encode(
                    schemas.FRAME,
                    robot="local",
                    round=0,
                    seq=seq,
                    frame_id=fid,
                    t_ns=time.time_ns(),
                    image=PNG,
                    format="png",
                    shape=[32, 32, 3],
                    truth=3,
                )
            )
            # predictions in batches of two, as the inference sends a model call's: the sampler's decisions
            # of them come batched too, and every command below shows, counts or records them one by one
            batch.append(
                dict(
                    robot="local",
                    round=0,
                    seq=seq,
                    frame_id=fid,
                    label=3,
                    conf=CONF.tobytes(),
                    embedding=np.zeros(16, np.float32).tobytes(),
                    model_version=0,
                    truth=None,
                )
            )
            if len(batch) == 2:
                self.predictions.put(encode_batch(schemas.PREDICTION, batch))
                batch = []
            if seq % 10 == 0:
                self.junk.put(JUNK)
            seq += 1


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # Zenoh 1.10's implicit shared memory (messages over 3 KB) lost bursts of reliable frames on the
    # router -> this process link (4 runs in 50 here; eclipse-zenoh/zenoh#2628): not what is tested.
    overrides = [
        f"storage.root={tmp_path_factory.mktemp('run')}",
        f"zenoh.router.listen=[{endpoint}]",
        'zenoh.config={"transport/shared_memory/enabled": false}',
    ]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    router = open_router(topo)
    session = proc = spare = traffic = None
    try:
        session = open_session(topo, "local")
        proc = start_stage(overrides, "sampler")
        # started together: each takes seconds
        spare = start_stage([*overrides, f"pipeline={SPARE}"], "sampler")
        wait_for_beat(session, "demo", "sampler")
        wait_for_beat(session, SPARE, "sampler")
        b = Bus(endpoint, overrides, topo, session, spare)
        traffic = Traffic(b)
        traffic.start()
        yield b
    finally:
        if traffic is not None:
            traffic.done.set()
            traffic.join(timeout=5)
        stop(proc)
        stop(spare)
        if session is not None:
            session.close()
        router.close()


def test_list_shows_the_stages_and_marks_a_stopped_one_stale(bus):
    pipeline, proc = SPARE, bus.spare
    # a beat, no token
    ghost = Publisher(bus.session, keys.heartbeat_key(pipeline, "local", "ghost"), "state")
    ghost.put(
        encode(
            schemas.HEARTBEAT,
            stage="ghost",
            kind="sampler",
            host="local",
            pid=1,
            seq=1,
            uptime_s=1.0,
            state="stopping",
            counters={},
        )
    )
    try:
        listed, table = run_all(
            ["list", "--json", *bus.topology(f"pipeline={pipeline}")],
            ["list", *bus.connect(pipeline)],
        )
        assert listed.returncode == 0, listed.stderr
        rows = {r["stage"]: r for r in json.loads(listed.stdout)}
        assert rows.keys() == {"sampler", "ghost"}
        s = rows["sampler"]
        assert (s["host"], s["kind"], s["status"], s["state"], s["pid"]) == (
            "local",
            "sampler",
            "ok",
            "running",
            proc.pid,
        )
        assert 0 <= s["heartbeat_age_s"] < client.STALE_S and "loop_lag_ms" in s["counters"]
        assert rows["ghost"]["status"] == "gone" and not rows["ghost"]["token"]
        head, *lines = table.stdout.splitlines()
        assert head.split() == [
            "STAGE",
            "HOST",
            "KIND",
            "STATUS",
            "STATE",
            "PID",
            "UPTIME",
            "BEAT",
            "COUNTERS",
        ]
        assert any(
            line.split()[:5] == ["sampler", "local", "sampler", "ok", "running"] for line in lines
        ), table.stdout

        proc.send_signal(
            signal.SIGSTOP
        )  # its token stays with the router for a lease, its beats stop
        (stopped,) = run_all(["list", "--json", *bus.connect(pipeline)])
        s = {r["stage"]: r for r in json.loads(stopped.stdout)}["sampler"]
        assert s["status"] == "STALE" and s["token"] and s["heartbeat_age_s"] is None, s
    finally:
        stop(proc)
        ghost.undeclare()


def test_echo_decodes_real_messages_and_summarises_bytes(bus):
    frame, decisions, junk, beat, silent = run_all(
        [
            "echo",
            "source/frames",
            "--once",
            *bus.topology(),
        ],  # a shorthand resolved against the topology
        ["echo", "sampler.decisions", "--count", "3", "--json", *bus.connect()],
        ["echo", "harvestnet/demo/local/junk/out", "--once", *bus.connect()],
        [
            "echo",
            "sampler/heartbeat",
            "--once",
            "--timeout",
            "5",
            *bus.connect(),
        ],  # state: the last beat at once
        ["echo", "nobody/here", "--timeout", "1", *bus.connect()],
    )
    assert frame.returncode == 0, frame.stderr
    (line,) = frame.stdout.splitlines()
    assert f" {bus.key('source', 'frames')} Frame " in line
    assert f"image=<png 32x32x3, {len(PNG) / 1000:.1f} KB>" in line and 'format="png"' in line

    assert decisions.returncode == 0, decisions.stderr
    msgs = [json.loads(x) for x in decisions.stdout.splitlines()]
    assert len(msgs) == 3 and all(m["key"] == bus.key("sampler", "decisions") for m in msgs)
    seqs = [m["msg"]["seq"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    for m in msgs:
        assert m["msg"]["schema"] == "harvestnet.Decision" and m["msg"]["cached"] in (True, False)
        assert m["msg"]["conf"] == CONF.tolist(), "a float32 array as numbers, exactly"

    assert junk.returncode == 0 and junk.stdout.rstrip().endswith(
        f"<malformed: {len(JUNK)} bytes>"
    ), junk.stdout
    assert (
        beat.returncode == 0 and " Heartbeat " in beat.stdout and 'stage="sampler"' in beat.stdout
    ), beat.stderr
    assert silent.returncode == 1
    assert "error: 0 message(s) on harvestnet/demo/*/nobody/here within 1 s" in silent.stderr


def test_hz_and_bw_report_the_publish_rate(bus):
    hz, bw = run_all(
        ["hz", "source/frames", "--window", "1", "--duration", "3.5", "--json", *bus.connect()],
        ["bw", "source/frames", "--window", "1", "--duration", "3.5", "--json", *bus.connect()],
    )
    assert hz.returncode == 0 and bw.returncode == 0, hz.stderr + bw.stderr
    rates = [json.loads(x) for x in hz.stdout.splitlines()]
    sizes = [json.loads(x) for x in bw.stdout.splitlines()]
    assert len(rates) >= 3 and len(sizes) >= 3
    assert all(r["key"] == bus.key("source", "frames") for r in rates + sizes)
    # two noisy cores: generous bounds around the 50 Hz the traffic thread keeps
    assert 0.7 * RATE_HZ < np.median([r["rate_hz"] for r in rates]) < 1.3 * RATE_HZ, rates
    assert all(r["min_s"] <= 1 / r["rate_hz"] <= r["max_s"] for r in rates)
    frame_bytes = len(
        encode(
            schemas.FRAME,
            robot="local",
            round=0,
            seq=100,
            frame_id="local-r0-000100",
            t_ns=time.time_ns(),
            image=PNG,
            format="png",
            shape=[32, 32, 3],
            truth=3,
        )
    )
    assert all(abs(s["mean_bytes"] - frame_bytes) < 16 for s in sizes), (frame_bytes, sizes)
    assert (
        0.7 * RATE_HZ * frame_bytes
        < np.median([s["bytes_per_s"] for s in sizes])
        < 1.3 * RATE_HZ * frame_bytes
    )


def test_record_writes_foxglove_readable_mcap_and_replay_reproduces_it(bus, tmp_path):
    originals: dict[str, list] = {}
    watch = subscribe(
        bus.session,
        "harvestnet/demo/**",
        "stream",
        lambda k, p: originals.setdefault(k, []).append(p),
    )
    run_mcap, with_beats = tmp_path / "run.mcap", tmp_path / "beats.mcap"
    try:
        rec, rec_beats = run_all(
            ["record", "-o", str(run_mcap), "--duration", "2.5", *bus.connect()],
            [
                "record",
                "-o",
                str(with_beats),
                "harvestnet/demo/**",
                "sampler/heartbeat",
                "--duration",
                "2.5",
                *bus.connect(),
            ],
        )
    finally:
        watch.undeclare()
    assert rec.returncode == 0 and rec_beats.returncode == 0, rec.stderr + rec_beats.stderr
    assert "skipped 0 malformed" not in rec.stderr  # the junk key was seen and skipped

    with open(run_mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        recorded = [(ch.topic, sc, m) for sc, ch, m in reader.iter_messages(log_time_order=True)]
    frames, predictions, decisions = (
        bus.key("source", "frames"),
        bus.key("inference", "predictions"),
        bus.key("sampler", "decisions"),
    )
    assert {c.topic for c in summary.channels.values()} == {
        frames,
        predictions,
        decisions,
    }  # no heartbeats, no junk
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    by_name = {s.name: s for s in summary.schemas.values()}
    assert by_name.keys() == {
        "foxglove.CompressedImage",
        "harvestnet.Prediction",
        "harvestnet.Decision",
    }
    assert {s.encoding for s in by_name.values()} == {"jsonschema"}
    image_schema = json.loads(by_name["foxglove.CompressedImage"].data)
    assert image_schema["title"] == "harvestnet.Frame"
    assert image_schema["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}
    n_frames = 0
    for topic, schema, m in recorded:
        body = json.loads(m.data)
        if topic == frames:
            n_frames += 1
            assert schema.name == "foxglove.CompressedImage" and body["format"] == "png"
            assert np.array_equal(
                decode_image(base64.b64decode(body["data"], validate=True), "png"), IMAGE
            )
            assert body["timestamp"] == {"sec": body["t_ns"] // 10**9, "nsec": body["t_ns"] % 10**9}
            assert m.publish_time == body["t_ns"] <= m.log_time
    assert n_frames >= RATE_HZ  # 2.5 s at 50 Hz, less the start

    with open(with_beats, "rb") as f:
        seqs = [
            (ch.topic, json.loads(m.data)["seq"]) for _, ch, m in make_reader(f).iter_messages()
        ]
    assert (
        sum(t == keys.heartbeat_key("demo", "local", "sampler") for t, _ in seqs) >= 2
    )  # asked for explicitly
    assert len(seqs) == len(set(seqs))  # overlapping expressions record each message once

    # Replay into a fresh subscriber, under another prefix so the live sampler does not see it.
    replayed: list[tuple[str, bytes]] = []
    fresh = subscribe(
        bus.session, "harvestnet/replayed/**", "stream", lambda k, p: replayed.append((k, p))
    )
    try:
        (rep,) = run_all(
            [
                str(run_mcap),
                "--rate",
                "0",
                "--remap",
                "harvestnet/demo/=harvestnet/replayed/",
                *bus.connect(),
            ],
            module="harvestnet.tools.replay",
        )
        assert rep.returncode == 0, rep.stderr
        assert rep.stdout.startswith(f"replayed {len(recorded)} messages on 3 keys"), rep.stdout
        end = time.monotonic() + 10
        while len(replayed) < len(recorded) and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        fresh.undeclare()
    assert [k for k, _ in replayed] == [
        t.replace("harvestnet/demo/", "harvestnet/replayed/") for t, _, _ in recorded
    ]
    got: dict[str, list] = {}
    for k, p in replayed:
        got.setdefault(k.replace("harvestnet/replayed/", "harvestnet/demo/"), []).append(p)
    for key, payloads in got.items():  # the same decoded messages as on the live bus, in order
        schema = schemas.ALL[
            json.loads(recorded[[t for t, _, _ in recorded].index(key)][2].data)["schema"]
        ]
        live = [
            m for p in originals[key] for m in decode_all(p, schema)[0]
        ]  # a batch, live, is replayed one by one
        again = [decode(p, schema) for p in payloads]
        start = live.index(again[0])
        assert again == live[start : start + len(again)], key


def test_replay_keeps_the_recorded_pace_and_filters_topics(bus, tmp_path):
    recording = tmp_path / "pace.mcap"
    (rec,) = run_all(
        [
            "record",
            "-o",
            str(recording),
            "source/frames",
            "inference/predictions",
            "--duration",
            "2",
            *bus.connect(),
        ]
    )
    assert rec.returncode == 0, rec.stderr
    with open(recording, "rb") as f:
        frames = [
            m.log_time
            for _, ch, m in make_reader(f).iter_messages()
            if ch.topic.endswith("/frames")
        ]
    span = (frames[-1] - frames[0]) / 1e9
    got = []
    sub = subscribe(bus.session, "harvestnet/paced/**", "stream", lambda k, p: got.append(k))
    try:
        (rep,) = run_all(
            [
                str(recording),
                "--rate",
                "2",
                "--topics",
                "source/frames",
                "--remap",
                "harvestnet/demo/=harvestnet/paced/",
                *bus.connect(),
            ],
            module="harvestnet.tools.replay",
        )
    finally:
        sub.undeclare()
    assert rep.returncode == 0, rep.stderr
    took = float(rep.stdout.split(" in ")[1].split(" s")[0])
    assert 0.9 * span / 2 <= took < span / 2 + 1.0, (span, rep.stdout)
    assert set(got) == {"harvestnet/paced/local/source/frames"}
    assert 0.9 * len(frames) <= len(got) <= len(frames)  # at a recorded pace frames are latest-wins


def zero_filled(schema: schemas.Schema, **given) -> dict:
    """A decoded message of `schema`: the fields given, the other required ones zero of their type."""
    zero = {str: "", int: 0, float: 0.0, bool: False, list: [], dict: {}, bytes: b""}
    for name, types in schema.fields.items():
        given.setdefault(name, zero[types[0] if isinstance(types, tuple) else types])
    return decode(encode(schema, **given), schema)


def reencode(msg: dict):
    """The wire form of a decoded message (zero_filled's)."""
    fields = {k: v for k, v in msg.items() if k not in ("schema", "v")}
    return encode(schemas.ALL[msg["schema"]], **fields)


def test_replayed_state_reaches_a_stage_that_joins_late_and_a_late_recording(bus, tmp_path):
    """Round markers and `labelled` are state (bus/qos.py): replayed, a stage that subscribes after
    they went out is still handed the last of them, as it would be by the stages themselves; and a
    recording started after them holds what such a stage gets."""
    markers_key = keys.port_key("latejoin", "local", "source", "rounds")
    labelled_key = keys.port_key("latejoin", "cloud", "annotator", "labelled")
    markers = [
        zero_filled(schemas.ROUND, robot="local", round=0, event="end"),
        zero_filled(schemas.ROUND, robot="local", round=0, event="done"),
    ]
    labelled = [
        zero_filled(schemas.LABELLED, robot="local", sampler="s", round=r, dataset_version=r)
        for r in (0, 1)
    ]
    recording = tmp_path / "state.mcap"
    with open(recording, "wb") as f:
        recorder = records.Recorder(f)
        for i, (key, msg) in enumerate(
            [(markers_key, m) for m in markers] + [(labelled_key, m) for m in labelled]
        ):
            recorder.add(key, msg, log_ns=i + 1, publish_ns=i + 1)
        recorder.finish()

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    stopper = client.Stopper()  # never set; its signal handlers are not this test's
    for sig, handler in handlers.items():
        signal.signal(sig, handler)
    tool_bus = client.Bus("latejoin", [bus.endpoint], None, {})
    tool_session = client.open_client(tool_bus, 5.0)
    replayer = replay.Replayer(tool_session, 0, lambda key: True, lambda key: key, stopper)
    try:
        replayer.play(str(recording))
        replay.settle(tool_session)
        assert replayer.sent == 4

        got: dict[str, list] = {markers_key: [], labelled_key: []}
        subs = [  # subscribed as these stages' input ports are, after everything went out
            subscribe(
                bus.session,
                key,
                port.qos,
                lambda k, p, port=port: got[k].append(decode(p, port.schema)),
                history=port.history,
            )
            for key, port in (
                (markers_key, registry.kind("cache_writer").INPUTS["rounds"]),
                (labelled_key, registry.kind("trainer").INPUTS["labelled"]),
            )
        ]
        try:
            wait_for(lambda: len(got[markers_key]) == 2 and len(got[labelled_key]) == 2, 10)
        finally:
            for sub in subs:
                sub.undeclare()
        assert got == {markers_key: markers, labelled_key: labelled}

        late = tmp_path / "late.mcap"
        (rec,) = run_all(
            ["record", "-o", str(late), "harvestnet/latejoin/**", "--duration", "1.5"]
            + bus.connect("latejoin")
        )
        assert rec.returncode == 0, rec.stderr
        with open(late, "rb") as f:
            again = [
                (ch.topic, records.from_record(json.loads(m.data)))
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)
            ]
        by_key = {key: [m for k, m in again if k == key] for key in (markers_key, labelled_key)}
        assert by_key == {markers_key: markers, labelled_key: labelled}
    finally:
        replayer.close()
        tool_session.close()


def test_a_recording_started_late_on_a_busy_machine_holds_every_state_value(bus, tmp_path):
    """State published first, then the machine made busy (two spinning processes per core), then
    three recordings of 1.5 s at once: each holds every state key's late-joiner history whole (issue
    23 saw recordings without θ on a loaded machine; this is what rules that out)."""
    pipeline = "loaded"
    weights = np.random.default_rng(1).integers(0, 256, 1 << 20, np.uint8).tobytes()
    state = {
        keys.port_key(pipeline, "cloud", "tuner", "params"): [
            zero_filled(schemas.PARAMS, version=v, threshold=0.1 * v) for v in (1, 2)
        ],
        keys.port_key(pipeline, "local", "sampler", "ready"): [
            zero_filled(schemas.READY, stage="sampler", version=2)
        ],
        keys.port_key(pipeline, "local", "source", "rounds"): [
            zero_filled(schemas.ROUND, robot="local", round=r, event=e)
            for r, e in ((2, "end"), (3, "start"), (3, "end"))
        ],
        keys.port_key(pipeline, "cloud", "annotator", "labelled"): [
            zero_filled(schemas.LABELLED, robot="local", sampler="s", round=r) for r in range(6)
        ],
        keys.port_key(pipeline, "cloud", "trainer", "model"): [
            zero_filled(schemas.MODEL, version=3, payload=weights)
        ],
    }
    expected = {}
    publishers = []
    for key, messages in state.items():
        schema = schemas.ALL[messages[0]["schema"]]
        how = qos.delivery_of(schema)
        publishers.append(Publisher(bus.session, key, how.qos, history=how.history))
        for msg in messages:
            publishers[-1].put(reencode(msg))
        expected[key] = messages[-how.history :]  # what a late joiner is handed
    time.sleep(0.5)  # out of this process
    spinners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(2 * (os.cpu_count() or 1))
    ]
    try:
        time.sleep(1.0)
        files = [tmp_path / f"late-{i}.mcap" for i in range(3)]
        results = run_all(
            *(
                ["record", "-o", str(f), f"harvestnet/{pipeline}/**", "--duration", "1.5"]
                + bus.connect(pipeline)
                for f in files
            ),
            timeout=120,
        )
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
        for pub in publishers:
            pub.undeclare()
    for f, rec in zip(files, results):
        assert rec.returncode == 0, rec.stderr
        with open(f, "rb") as fh:
            got: dict[str, list] = {}
            for _, ch, m in make_reader(fh).iter_messages(log_time_order=False):
                got.setdefault(ch.topic, []).append(records.from_record(json.loads(m.data)))
        assert got == expected, f.name


def test_record_warns_of_state_keys_that_never_came(bus, tmp_path):
    params_key = bus.key("tuner", "params")
    params = Publisher(bus.session, params_key, "state")
    params.put(reencode(zero_filled(schemas.PARAMS, version=1, threshold=0.4)))
    try:
        (rec,) = run_all(
            ["record", "-o", str(tmp_path / "r.mcap"), "--duration", "1.5", *bus.topology()]
        )
    finally:
        params.undeclare()
    assert rec.returncode == 0, rec.stderr
    warned = rec.stderr.split("warning: nothing came on", 1)[1]
    assert bus.key("trainer", "model") in warned and bus.key("trainer", "metrics") in warned
    assert params_key not in warned, "θ came"
    assert bus.key("sampler", "decisions") not in warned, "a stream, not state"


def test_no_router_is_one_clear_line():
    port = free_port()
    (run,) = run_all(
        [
            "list",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--pipeline",
            "demo",
            "--connect-timeout",
            "1",
        ]
    )
    assert run.returncode == 1
    assert run.stderr == f"error: no Zenoh router answered at tcp/127.0.0.1:{port} within 1 s\n"


def test_recorded_json_restores_every_byte_and_shorthands_are_checked(bus):
    frame = decode(
        encode(
            schemas.FRAME,
            robot="r",
            round=1,
            seq=2,
            frame_id="f",
            t_ns=3_000_000_007,
            image=PNG,
            format="png",
            shape=[32, 32, 3],
            truth=None,
        ),
        schemas.FRAME,
    )
    body = json.loads(json.dumps(records.to_record(frame)))
    assert (
        body["timestamp"] == {"sec": 3, "nsec": 7}
        and base64.b64decode(body["data"]) == PNG
        and "image" not in body
    )
    assert records.from_record(body) == frame
    # bytes outside a schema's bytes fields (a newer writer's extra field) survive JSON too
    item = {
        **decode(
            encode(
                schemas.ITEM,
                robot="r",
                sampler="s",
                round=0,
                item_id="i",
                image=b"\x00\xff",
                format="raw",
                shape=[1, 1, 2],
                truth=1,
                prediction={"conf": [0.5]},
            ),
            schemas.ITEM,
        ),
        "extra": {"blob": b"\x01\x02", "list": [b"\x03"]},
    }
    assert records.from_record(json.loads(json.dumps(records.to_record(item)))) == item
    # float32 arrays as numbers (what Foxglove plots), read back bit for bit; an older recording's
    # base64 form still reads
    conf, embedding = np.float32([1 / 3, 1e-8, 0.9]), np.float32(np.linspace(-2, 2, 7) / 3)
    prediction = {"schema": schemas.PREDICTION.name, "v": 1, "conf": conf.tobytes()}
    prediction["embedding"] = embedding.tobytes()
    body = json.loads(json.dumps(records.to_record(prediction)))
    assert body["conf"] == conf.tolist() and body["embedding"] == embedding.tolist()
    assert records.from_record(body) == prediction
    older = body | {"conf": base64.b64encode(conf.tobytes()).decode()}
    assert records.from_record(older) == prediction
    with pytest.raises(ValueError, match="conf: not a list of numbers"):
        records.from_record(body | {"conf": [0.5, "x"]})

    b = client.Bus("demo", [bus.endpoint], bus.topo, {})
    assert client.resolve("sampler.decisions", b) == bus.key("sampler", "decisions")
    assert client.resolve("sampler/heartbeat", b) == keys.heartbeat_key("demo", "local", "sampler")
    assert client.resolve("*/heartbeat", b) == "harvestnet/demo/*/*/heartbeat"
    with pytest.raises(client.ToolError, match="no stage named 'nosuch'"):
        client.resolve("nosuch.frames", b)
    with pytest.raises(
        client.ToolError,
        match="publishes no 'frames'; it publishes: decisions, rounds, ready, heartbeat$",
    ):
        client.resolve("sampler.frames", b)
