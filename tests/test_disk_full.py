"""A full disk is a state, not a hang (issue 24, item 4), on a tmpfs of the test's own.

A run whose storage root has less room than `storage.min_free` holds at its first frame with one
line that names the path, every writing stage's heartbeat says DISK LOW, and once the room comes
back the run goes on and ends with every round's cache labelled, each item once. And the
launcher's log writer survives a disk that is full to the last byte (it once died there, and a
stage whose output is not drained blocks)."""

import os
import re
import subprocess
import sys
import time

import pytest
from conftest import (
    ROOT,
    assert_every_round_in_a_dataset_equal_to_the_caches,
    logged,
    start_launcher,
    wait_for,
)

MiB = 1 << 20
DISK = 96 * MiB
MIN_FREE = 24 * MiB
ROUNDS = 2


@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of DISK bytes, mounted for the test (root can; elsewhere the test is skipped)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK}", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk, leave: int):
    """A ballast file that leaves `leave` bytes free on the disk; returns its path."""
    ballast = disk / "ballast"
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    with open(ballast, "ab") as f:
        os.posix_fallocate(f.fileno(), 0, max(0, free - leave))
    return ballast


@pytest.mark.integration
def test_a_disk_below_min_free_holds_the_run_until_there_is_room(small_disk, router_endpoint):
    root = small_disk / "run"
    overrides = [
        f"storage.root={root}",
        f"storage.min_free={MIN_FREE}",
        f"zenoh.router.listen=[{router_endpoint}]",
        f"rounds.count={ROUNDS}",
        "rounds.frames_per_round=300",
        "stages.sampler.params.cache_size=20",
        "stages.trainer.params.epochs_bootstrap=2",
        "stages.trainer.params.epochs=2",
        "stages.trainer.params.bootstrap_per_class=30",
        "stages.trainer.params.test_per_class=20",
    ]
    ballast = fill(small_disk, leave=MIN_FREE // 2)
    run = start_launcher("topology.yaml", overrides=overrides)
    try:
        assert wait_for(lambda: logged(run.out, "source", "WARNING", "round 0: holding"), 180), (
            run.out[-3000:]
        )
        # one line per host short of room, naming its stages and the path
        held = rf"round 0: holding at frame 0: disk low on local \(.*sampler.*\): {re.escape(str(root))} "
        assert re.search(held, run.out), run.out[-3000:]
        time.sleep(3)
        assert "round 0: end" not in run.out, "the source went on without room"
        listed = subprocess.run(
            [sys.executable, "-m", "harvestnet.tools.tap", "list", "--set", overrides[0]],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=60,
            env=dict(os.environ, HARVESTNET_ROUTER=router_endpoint),
        )
        assert "DISK LOW" in listed.stdout, listed.stdout + listed.stderr
        freed_at = time.monotonic()
        ballast.unlink()
        assert wait_for(lambda: "every disk has room again" in run.out, 30), run.out[-3000:]
        resumed_s = time.monotonic() - freed_at
        code = run.wait(timeout=300)
    finally:
        run.kill()
    assert code == 0, run.out[-3000:]
    print(f"\n[disk full] room back to the source going on: {resumed_s:.1f} s")
    assert resumed_s <= 10, resumed_s  # docs/design.md: 1.0 s (a heartbeat)
    assert_every_round_in_a_dataset_equal_to_the_caches(root, ROUNDS)


def test_the_launchers_log_writer_outlives_a_disk_full_to_the_last_byte(
    small_disk, tmp_path, capsys
):
    """Lines that cannot be written go to the console, said once, and the file goes on after."""
    from harvestnet import topology
    from harvestnet.tools.launch import StageProcess

    go_on = tmp_path / "go-on"  # not on the full disk
    talker = [  # a stage's output: ten lines on a full disk, ten once there is room
        sys.executable,
        "-c",
        "import os, sys, time\n"
        "for i in range(20):\n"
        "    while i == 10 and not os.path.exists(sys.argv[1]): time.sleep(0.05)\n"
        "    print(f'line {i}', flush=True)\n",
        str(go_on),
    ]
    log = small_disk / "stage.log"
    ballast = fill(small_disk, leave=0)
    stage = StageProcess(topology.load(ROOT / "topology.yaml").stages["sampler"], talker, log)
    console = []

    def shown(text: str) -> bool:
        console.append(capsys.readouterr().out)
        return text in "".join(console)

    stage.start()
    assert wait_for(lambda: shown("line 9"), 30), console
    ballast.unlink()
    go_on.touch()
    assert stage.proc.wait(timeout=30) == 0
    for thread in stage.threads:
        thread.join(timeout=10)
    shown("")
    out = "".join(console)
    assert all(f"line {i}" in out for i in range(20)), out
    assert out.count(f"cannot write {log}") == 1, out
    assert f"writing {log} again (10 lines not in it)" in out, out
    assert log.read_text().splitlines() == [f"line {i}" for i in range(10, 20)]
