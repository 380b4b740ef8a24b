"""Attaching stages to a running pipeline, finding its bus from the tools, and the stage graph."""

import json
import os
import re
import socket
import subprocess
import sys

from conftest import ROOT, launch, logged, start_launcher, wait_for
from test_runtime import running_launcher

EXTRA = "docs/examples/attach-sampler.yaml"


def test_attach_a_sampler_live_then_detach_it(tmp_path, router_endpoint):
    common = [f"storage.root={tmp_path}", f"zenoh.router.listen=[{router_endpoint}]"]
    rounds = [
        "rounds.count=4",
        "rounds.frames_per_round=1000",
    ]  # long enough for the attached pair to cache a round
    with running_launcher(tmp_path, router_endpoint, *rounds) as base:
        # attach only once θ is out, so the attached sampler is truly a late joiner
        assert wait_for(lambda: re.search(r"^\[round\] +D0", base.out, re.M), timeout=120), base.out
        with start_launcher("topology.yaml", "--attach", EXTRA, overrides=common + rounds) as extra:
            extra.expect("all 2 stages up", timeout=90)
            # the late joiner gets the current θ at once, without waiting for the next fit
            assert wait_for(
                lambda: re.search(
                    r"^\S+ sampler_small +INFO +θ v\d+ = .* received", extra.out, re.M
                ),
                timeout=20,
            ), extra.out
            # the tools find the running launcher's bus from its storage root, port and run id
            # included, with no --set of the port
            facts = json.loads((tmp_path / "bus.json").read_text())
            listed = subprocess.run(
                [sys.executable, "-m", "harvestnet.tools.tap", "list", "--json"]
                + ["--set", f"storage.root={tmp_path}"],
                capture_output=True,
                text=True,
                timeout=60,
                cwd=ROOT,
            )
            assert listed.returncode == 0, listed.stderr
            assert listed.stderr.splitlines()[0] == (
                f"[bus] {router_endpoint}, pipeline demo, run {facts['run']} "
                f"(from {tmp_path / 'bus.json'})"
            )
            assert {r["run"] for r in json.loads(listed.stdout)} == {facts["run"]}
            # a storage root whose launcher started another run on that router: refused
            other = tmp_path / "other"
            other.mkdir()
            (other / "bus.json").write_text(
                json.dumps(
                    {
                        **facts,
                        "run": "another-run",
                        "launcher_pid": os.getpid(),
                        "host": socket.gethostname(),
                    }
                )
            )
            elsewhere = launch(
                "topology.yaml",
                "--attach",
                EXTRA,
                "--set",
                f"storage.root={other}",
                "--set",
                f"zenoh.router.listen=[{router_endpoint}]",
                timeout=60,
            )
            assert elsewhere.returncode == 1
            assert (
                "not of run another-run that this topology's launcher started: attach refused"
                in (elsewhere.stderr)
            ), elsewhere.stderr
            again = launch(
                "topology.yaml",
                "--attach",
                EXTRA,
                *sum((["--set", o] for o in common), []),
                timeout=60,
            )
            assert again.returncode == 1
            assert re.search(
                r"stage '(sampler_small|cache_small)' is already running in pipeline 'demo': "
                r"attach refused",
                again.stderr,
            ), again.stderr
            small = tmp_path / "robots" / "local" / "caches" / "sampler_small"
            assert wait_for(lambda: any(small.glob("round-*.mcap.uploaded")), timeout=120), (
                extra.out
            )
            assert extra.stop(timeout=60) == 130
        assert base.wait(timeout=300) == 0, base.out[-3000:]  # the pipeline went on undisturbed
    assert not (tmp_path / "bus.json").exists()  # its router is gone: the facts too
    out = extra.out
    assert logged(out, "sampler_small", "INFO", "stopping: SIGINT")
    assert logged(out, "cache_small", "INFO", "stopping: SIGINT")
    assert re.search(r"^\[round\] +3 ", base.out, re.M), base.out[-3000:]


def test_graph_is_mermaid_with_an_edge_per_input():
    run = launch("topology.yaml", "--check", "--graph", timeout=60)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0] == "flowchart LR"
    assert "  source -- frames --> inference" in lines
    assert "  cache -- closed → caches --> uploader" in lines
    assert "  annotator -- acks --> uploader" in lines  # the per-robot share: the loop closes
    assert sum(" --> " in ln for ln in lines) == 19  # every input of the default topology
    assert "  source -- rounds --> trainer" in lines  # the deadline counts from the round's end
