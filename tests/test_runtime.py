"""The stage runtime and the launcher, with real processes on a real Zenoh router on loopback."""

import os
import re
import signal
import socket
import subprocess
import sys
import threading

import msgpack
import numpy as np
from conftest import ROOT, launch, wait_for

from harvestnet import topology
from harvestnet.bus import keys, schemas
from harvestnet.bus.codec import decode, decode_all, encode
from harvestnet.bus.session import open_router, open_session, subscribe


def start_stage(topo_overrides, name):
    argv = [sys.executable, "-m", "harvestnet.stages", "topology.yaml", name]
    for o in topo_overrides:
        argv += ["--set", o]
    return subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def prediction_fields(seq: int) -> dict:
    conf = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32).tobytes()
    return dict(
        robot="local",
        round=0,
        seq=seq,
        frame_id=f"f{seq}",
        label=3,
        conf=conf,
        embedding=b"",
        model_version=0,
        truth=None,
    )


def prediction(seq: int) -> bytes:
    return encode(schemas.PREDICTION, **prediction_fields(seq))


def test_a_stage_counts_and_drops_malformed_messages_and_keeps_running(tmp_path, router_endpoint):
    overrides = [f"storage.root={tmp_path}", f"zenoh.router.listen=[{router_endpoint}]"]
    topo = topology.load(ROOT / "topology.yaml", overrides)
    router = open_router(topo)
    session = open_session(topo, "local")
    proc = None
    try:
        decisions, payloads, beats = [], [], []
        sampler = topo.stages["sampler"]
        subs = [
            subscribe(
                session,
                sampler.outputs["decisions"],
                "stream",
                lambda k, p: (
                    payloads.append(decode_all(p, schemas.DECISION)[0]),
                    decisions.extend(payloads[-1]),
                ),
            ),
            subscribe(
                session,
                keys.heartbeat_key(topo.pipeline, "local", "sampler"),
                "state",
                lambda k, p: beats.append(decode(p, schemas.HEARTBEAT)),
            ),
        ]
        proc = start_stage(overrides, "sampler")
        assert wait_for(lambda: any(b["state"] == "running" for b in beats)), (
            "the sampler never came up"
        )
        pub = session.declare_publisher(sampler.inputs["predictions"][0])
        pub.put(prediction(0))
        for bad in (
            b"\xc1garbage",
            encode(
                schemas.FRAME,
                robot="x",
                round=0,
                seq=0,
                frame_id="x",
                t_ns=0,
                image=b"",
                format="png",
                shape=[],
                truth=None,
            ),
            b"\x82\xa6schema\xb5harvestnet.Predic",
        ):  # cut short
            pub.put(bad)
        pub.put(prediction(1))
        # a batch (what the inference sends for one model call) with one bad message in it: the bad
        # one is counted and dropped, the others are decided, and their decisions go out as one batch
        no_label = {k: v for k, v in prediction_fields(3).items() if k != "label"}
        pub.put(
            msgpack.packb(
                {
                    "schema": schemas.PREDICTION.name,
                    "v": 1,
                    "batch": [prediction_fields(2), no_label, prediction_fields(4)],
                }
            )
        )
        assert wait_for(lambda: len(decisions) == 4), decisions
        assert [d["seq"] for d in decisions] == [0, 1, 2, 4] and all(d["cached"] for d in decisions)
        assert [[d["seq"] for d in p] for p in payloads] == [[0], [1], [2, 4]]
        assert wait_for(lambda: beats[-1]["counters"].get("in.predictions") == 4)
        counters = beats[-1]["counters"]
        assert counters["malformed.predictions.not-msgpack"] == 2
        assert counters["malformed.predictions.wrong-schema"] == 1
        assert counters["malformed.predictions.missing-field"] == 1
        # the stop always arrives: SIGTERM -> flush, close, exit 0 well before the deadline
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=sampler.config.stop_timeout_s) == 0
        out = proc.stdout.read()
        assert out.count("dropped a malformed message") == 3, out  # logged once per kind
        for s in subs:
            s.undeclare()
    finally:
        if proc and proc.poll() is None:
            proc.kill()
        session.close()
        router.close()


def test_launcher_says_clearly_when_the_router_port_is_taken(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        run = launch(
            "topology.yaml",
            "--set",
            f"storage.root={tmp_path}",
            "--set",
            f"zenoh.router.listen=[tcp/127.0.0.1:{port}]",
            timeout=60,
        )
    assert run.returncode == 1
    assert (
        f"cannot start the embedded Zenoh router on tcp/127.0.0.1:{port}: the port is taken"
        in run.stderr
    )


def test_a_stage_that_keeps_failing_stops_the_pipeline(tmp_path, router_endpoint):
    (tmp_path / "cloud").write_text(
        "a file where the cloud folder should be"
    )  # the dataset cannot open
    run = launch(
        "topology.yaml",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        f"zenoh.router.listen=[{router_endpoint}]",
        "--set",
        "stages.annotator.restart={policy: on-failure, max_restarts: 1, backoff_s: 0.1}",
        timeout=120,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 1, out[-3000:]
    assert "[launch] stage annotator exited with 1; restart 1/1 in 0.1 s" in out
    assert "[launch] stage annotator failed for good (exit 1, 1 restarts)" in out
    assert "source     INFO  stopping: SIGINT" in out  # the others were stopped, in order


def test_check_validates_and_prints_without_starting_anything(tmp_path):
    run = launch("topology.yaml", "--check", "--set", f"storage.root={tmp_path}", timeout=60)
    assert run.returncode == 0, run.stderr
    assert "- sampler (sampler) on local" in run.stdout
    assert not (tmp_path / "logs").exists()
    bad = launch("topology.yaml", "--check", "--set", "rounds.mode=often", timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --set: rounds.mode:")
    host = launch("topology.yaml", "--check", "--host", "mars", timeout=60)
    assert host.returncode == 2 and "no host 'mars'" in host.stderr


class RunningLauncher:
    """harvestnet-launch in the background, its output collected line by line."""

    def __init__(self, tmp_path, endpoint, *overrides):
        argv = [
            sys.executable,
            "-m",
            "harvestnet.tools.launch",
            "topology.yaml",
            "--set",
            f"storage.root={tmp_path}",
            "--set",
            f"zenoh.router.listen=[{endpoint}]",
        ]
        for o in overrides:
            argv += ["--set", o]
        self.proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: list[str] = []
        self.reader = threading.Thread(
            target=lambda: self.lines.extend(self.proc.stdout), daemon=True
        )
        self.reader.start()

    def __enter__(self):
        assert wait_for(
            lambda: any("all 8 stages up" in line for line in self.lines), timeout=90
        ), self.out
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.proc.kill()
        self.reader.join(timeout=5)

    @property
    def out(self) -> str:
        return "".join(self.lines)

    def pids(self) -> dict[str, int]:
        return {
            line.split()[1]: int(line.split("(pid ")[1].split(")")[0])
            for line in self.lines
            if " up (pid " in line
        }


def test_ctrl_c_stops_every_stage_in_pipeline_order(tmp_path, router_endpoint):
    with RunningLauncher(tmp_path, router_endpoint) as run:
        pids = run.pids().values()
        run.proc.send_signal(signal.SIGINT)
        assert run.proc.wait(timeout=120) == 130
    lines, out = run.lines, run.out
    order = [name for name in topology.load(ROOT / "topology.yaml").stages]
    stopped = [line.split()[1] for line in lines if "INFO  stopping: SIGINT" in line]
    assert stopped == order, out[-3000:]
    for pid in pids:  # nothing is left behind
        assert not _alive(pid), f"stage pid {pid} still running"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_stage_that_ignores_the_stop_is_terminated_then_killed(tmp_path, router_endpoint):
    with RunningLauncher(tmp_path, router_endpoint, "stages.sampler.stop_timeout_s=1") as run:
        sampler = run.pids()["sampler"]
        os.kill(sampler, signal.SIGSTOP)  # a hung stage: it can neither handle SIGINT nor SIGTERM
        run.proc.send_signal(signal.SIGINT)
        assert run.proc.wait(timeout=120) == 130
    assert "[launch] sampler ignored SIGINT for 1 s: SIGTERM" in run.out
    assert "[launch] sampler ignored SIGTERM: SIGKILL" in run.out
    assert not _alive(sampler)
    assert "cache      INFO  stopping: SIGINT" in run.out  # the stages after it were still stopped


def test_a_stage_that_cannot_start_says_why_once_and_is_not_restarted(tmp_path, router_endpoint):
    run = launch(
        "topology.yaml",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        f"zenoh.router.listen=[{router_endpoint}]",
        "--set",
        f"stages.source.params.source={{kind: folder, root: {tmp_path / 'nowhere'}}}",
        timeout=120,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 1, out[-3000:]
    # The trainer reads its D^0 from the same folder, so either stage may be the first to fail.
    assert re.search(
        rf"(source|trainer) +ERROR cannot start: image folder {re.escape(str(tmp_path / 'nowhere'))} "
        "does not exist",
        out,
    ), out[-3000:]
    assert re.search(r"stage (source|trainer) failed for good \(exit 2, 0 restarts\)", out), out[
        -3000:
    ]
    assert "Traceback" not in out
