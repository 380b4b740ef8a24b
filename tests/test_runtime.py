"""The stage runtime (with the stage test kit), the launcher (real processes on a real Zenoh router
on loopback) and harvestnet-doctor on a running pipeline."""

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time

import msgpack
from conftest import ROOT, free_port, launch, logged, start_launcher

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import encode
from harvestnet.stages.testing import StageKit, make
from harvestnet.storage import layout
from harvestnet.tools import client
from harvestnet.tools.client import STALE_S
from harvestnet.tools.doctor import probe


def prediction(seq: int) -> dict:
    return make.prediction(seq=seq, frame_id=f"f{seq}", embedding=b"", truth=None)


def test_a_stage_counts_and_drops_malformed_messages_and_keeps_running(tmp_path):
    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path)
    kit.start()
    kit.feed("predictions", prediction(0))
    frame = make.frame(robot="x", frame_id="x", t_ns=0, image=b"", shape=[], truth=None)
    for bad in (
        b"\xc1garbage",
        encode(schemas.FRAME, **frame),
        b"\x82\xa6schema\xb5harvestnet.Predic",  # cut short
    ):
        kit.feed_payload("predictions", bad)
    kit.feed("predictions", prediction(1))
    # a batch (what the inference sends for one model call) with one bad message in it: the bad
    # one is counted and dropped, the others are decided, and their decisions go out as one batch
    no_label = {k: v for k, v in prediction(3).items() if k != "label"}
    kit.feed_payload(
        "predictions",
        msgpack.packb(
            {
                "schema": schemas.PREDICTION.name,
                "v": 1,
                "batch": [prediction(2), no_label, prediction(4)],
            }
        ),
    )
    decisions = kit.published("decisions")
    assert [d["seq"] for d in decisions] == [0, 1, 2, 4] and all(d["cached"] for d in decisions)
    assert [[d["seq"] for d in p] for p in kit.payloads("decisions")] == [[0], [1], [2, 4]]
    kit.stop()
    counters = kit.published("heartbeat")[-1]["counters"]  # the last beat, at the stop
    assert counters["in.predictions"] == 4
    assert counters["malformed.predictions.not-msgpack"] == 2
    assert counters["malformed.predictions.wrong-schema"] == 1
    assert counters["malformed.predictions.missing-field"] == 1
    warnings = kit.logs(logging.WARNING)
    assert sum("dropped a malformed message" in m for m in warnings) == 3, warnings  # once per kind


def test_a_payload_over_the_schemas_limit_is_dropped_unread_and_counted(tmp_path):
    kit = StageKit((ROOT / "topology.yaml").read_text(), "sampler", tmp_path)
    kit.start()
    for _ in range(2):
        kit.feed_payload("predictions", b"\0" * (schemas.PREDICTION.max_bytes + 1))
    assert kit.stage.inbox.pending() == 0 and not kit.published("decisions")
    assert kit.beat()["counters"]["malformed.predictions.oversized"] == 2
    assert [m for m in kit.logs() if "oversized" in m] == [
        f"dropped a malformed message on predictions (harvestnet/demo/local/inference/predictions): oversized: "
        f"{schemas.PREDICTION.max_bytes + 1} bytes > {schemas.PREDICTION.max_bytes} for "
        f"{schemas.PREDICTION.name}"
    ]  # once, however many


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


def test_a_second_run_on_a_storage_root_in_use_refuses_and_names_the_first(tmp_path):
    """Two runs on one root would share a dataset and caches. The first run's launcher is this test
    process here: its bus facts, written as a launcher writes them, name a live pid."""
    topo = topology.load(ROOT / "topology.yaml", [f"storage.root={tmp_path}"])
    client.write_bus_facts(topo, "run-first", ["local"])
    run = launch(
        "topology.yaml",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        f"zenoh.router.listen=[tcp/127.0.0.1:{free_port()}]",
        timeout=60,
    )
    assert run.returncode == 1 and len(run.stderr.splitlines()) == 1, run.stderr
    assert run.stderr.startswith(f"error: storage root {tmp_path} is in use by run run-first")
    assert "--set storage.root=DIR" in run.stderr
    assert not any((tmp_path / "logs").iterdir()), "no stage of the second run started"
    assert json.loads(layout.bus_facts_path(tmp_path).read_text())["run"] == "run-first"


def test_a_run_on_a_root_that_holds_an_earlier_run_refuses_in_one_line(tmp_path):
    """The README's first command run twice stalled: the second run's trainer resumed the first
    run's last model, past every round of its own, and trained none of them. (A root with f^0
    alone is not refused: the bench starts each arm from a copy of it, tests/test_bench.py.)"""
    from harvestnet.storage.models import ModelRegistry

    layout.database_path(tmp_path).parent.mkdir(parents=True)
    registry = ModelRegistry(layout.database_path(tmp_path))
    for version in (0, 1, 2):
        registry.save(version, b"v%d" % version, {"through_round": version - 1})
    registry.close()
    args = ("--set", f"storage.root={tmp_path}", "--set", "rounds.count=1")
    router = ("--set", f"zenoh.router.listen=[tcp/127.0.0.1:{free_port()}]")
    assert launch("topology.yaml", "--check", *args, timeout=60).returncode == 0  # sound
    run = launch("topology.yaml", *args, *router, timeout=60)
    assert run.returncode == 1 and run.stderr == (
        f"error: storage root {tmp_path} holds an earlier run (models v1-v2 trained on its "
        "rounds): remove it, or give this run a root of its own (--set storage.root=DIR)\n"
    )
    assert not any((tmp_path / "logs").iterdir()), "no stage started"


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
    assert logged(out, "source", "INFO", "stopping: SIGINT")  # the others were stopped, in order


def test_check_validates_and_prints_without_starting_anything(tmp_path):
    run = launch("topology.yaml", "--check", "--set", f"storage.root={tmp_path}", timeout=60)
    assert run.returncode == 0, run.stderr
    assert "- sampler (sampler) on local" in run.stdout
    assert not (tmp_path / "logs").exists()
    bad = launch("topology.yaml", "--check", "--set", "rounds.mode=often", timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --set: rounds.mode:")
    host = launch("topology.yaml", "--check", "--host", "mars", timeout=60)
    assert host.returncode == 2 and "no host 'mars'" in host.stderr


def running_launcher(tmp_path, endpoint, *overrides):
    """harvestnet-launch of the default topology in the background, once all its stages are up.
    f^0 trains for a moment only: these tests ask nothing of the model, and its 40 epochs would
    take the CPU from the stages they watch."""
    run = start_launcher(
        "topology.yaml",
        overrides=[
            f"storage.root={tmp_path}",
            f"zenoh.router.listen=[{endpoint}]",
            "stages.trainer.params.epochs_bootstrap=2",
            *overrides,
        ],
    )
    run.expect("all 8 stages up", timeout=90)
    return run


def doctor(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    """harvestnet-doctor of the default topology on the router at `endpoint`."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "harvestnet.tools.doctor",
            "--set",
            f"zenoh.router.listen=[{endpoint}]",
            *args,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_doctor_names_a_hung_stage_and_ctrl_c_stops_every_stage_in_pipeline_order(
    tmp_path, router_endpoint
):
    """One pipeline for both: harvestnet-doctor with its uploader hung, then, the uploader resumed,
    Ctrl-C."""
    down = doctor(router_endpoint, "--wait", "1")
    assert down.returncode == 1
    assert f"FAIL  router {router_endpoint} does not answer" in down.stdout
    with running_launcher(tmp_path, router_endpoint) as run:
        pids = run.pids()
        os.kill(pids["uploader"], signal.SIGSTOP)  # hung: its token stays, its heartbeat stops
        time.sleep(STALE_S)  # its last beat is older than that by the time the doctor looks
        up = doctor(router_endpoint)
        os.kill(pids["uploader"], signal.SIGCONT)
        assert run.stop() == 130
    assert f"ok    router {router_endpoint} accepts connections" in up.stdout, up.stdout + up.stderr
    assert "ok    stage trainer (trainer) on local" in up.stdout
    assert "FAIL  stage uploader (uploader, host local) is STALE" in up.stdout, up.stdout
    assert up.returncode == 1
    assert probe("udp/127.0.0.1:1").startswith("not checked")

    out = run.out
    order = [name for name in topology.load(ROOT / "topology.yaml").stages]
    stopped = re.findall(r"^\S+ (\S+) +INFO +stopping: SIGINT", out, re.M)
    assert stopped == order, out[-3000:]
    for pid in pids.values():  # nothing is left behind
        assert not _alive(pid), f"stage pid {pid} still running"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_stage_that_ignores_the_stop_is_terminated_then_killed(tmp_path, router_endpoint):
    with running_launcher(tmp_path, router_endpoint, "stages.sampler.stop_timeout_s=1") as run:
        sampler = run.pids()["sampler"]
        os.kill(sampler, signal.SIGSTOP)  # a hung stage: it can neither handle SIGINT nor SIGTERM
        assert run.stop() == 130
    assert "[launch] sampler ignored SIGINT for 1 s: SIGTERM" in run.out
    assert "[launch] sampler ignored SIGTERM: SIGKILL" in run.out
    assert not _alive(sampler)
    assert logged(run.out, "cache", "INFO", "stopping: SIGINT")  # the stages after it still stopped


def test_a_stage_that_cannot_start_says_why_once_and_is_not_restarted(tmp_path, router_endpoint):
    # a model file that is no model: only loading it tells (a missing path --check refuses first)
    (tmp_path / "model.th").write_bytes(b"not a torch file")
    run = launch(
        "topology.yaml",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        f"zenoh.router.listen=[{router_endpoint}]",
        "--set",
        f"stages.inference.params.model={{weights: {tmp_path / 'model.th'}, num_classes: 4}}",
        timeout=120,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 1, out[-3000:]
    assert re.search(
        rf"inference +ERROR cannot start: {re.escape(str(tmp_path / 'model.th'))}: not a "
        "weights-only torch file",
        out,
    ), out[-3000:]
    assert "stage inference failed for good (exit 2, 0 restarts)" in out, out[-3000:]
    assert "Traceback" not in out
