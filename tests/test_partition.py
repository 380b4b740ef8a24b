"""A partition between robot and cloud: two hosts in network namespaces made by the test, the link
cut for 30 s in the middle of an upload, then healed. The robot keeps sampling meanwhile, and every
cached item reaches the dataset exactly once."""

import functools
import time

import pytest
from conftest import Running, wait_for
from netns import Hosts
from test_fleet import caches, dataset_items, harvest_of, launch_argv, uploaded

from harvestnet.storage import layout

CUT_S = 30
ROUNDS = 4


def acked(path) -> int:
    journal = layout.acks_path(path)
    return len(journal.read_text().split()) if journal.exists() else 0


@pytest.mark.integration
def test_a_30_s_partition_mid_upload_loses_nothing_and_the_robot_keeps_sampling(tmp_path):
    robot = "robot-1"
    # live rounds at 25 frames/s: the robot never waits for the cloud, and a round takes 8 s, so
    # the robot closes rounds during the cut; 20 items (~3 KB each) at 12 KB/s: an upload takes
    # seconds, so the cut lands in the middle of one, and what waited out the cut goes soon after
    more = [
        f"rounds.count={ROUNDS}",
        "rounds.frames_per_round=200",
        "rounds.mode=live",
        "rounds.deadline_s=300",
        "stages.source-{robot}.params.fps=25",
        "stages.sampler-{robot}.params.cache_size=20",
        "stages.uploader-{robot}.params.max_bytes_per_s=12000",
        "stages.uploader-{robot}.params.resend_s=1",
    ]
    with Hosts(["cloud", robot]) as hosts:
        endpoint = f"tcp/{hosts.addr['cloud']}:7447"

        def start(host: str) -> Running:
            argv = launch_argv(host, tmp_path / host, endpoint, [robot], *more)
            return Running(*argv, python=functools.partial(hosts.python, host))

        cloud = start("cloud")
        assert wait_for(lambda: "embedded Zenoh router listening" in cloud.out, 60), cloud.out
        edge = start(robot)
        storage = tmp_path / robot
        try:

            def mid_upload():  # a cache the cloud has acknowledged part of
                return next(
                    (p for p in caches(storage, robot) if 0 < acked(p) < 20 and not uploaded(p)),
                    None,
                )

            assert wait_for(mid_upload, 300), edge.out[-3000:] + cloud.out[-3000:]
            hosts.cut(robot)
            cut_at = time.monotonic()
            cache = mid_upload()
            acked_at_cut, before = acked(cache), {p.name for p in caches(storage, robot)}
            closed_during = set()
            # the robot goes on: rounds close while it is cut off
            while time.monotonic() - cut_at < CUT_S:
                closed_during |= {p.name for p in caches(storage, robot)} - before
                time.sleep(0.5)
            assert acked(cache) == acked_at_cut and not uploaded(
                cache
            )  # nothing got through the cut
            hosts.heal(robot)
            healed_at = time.monotonic()
            assert wait_for(lambda: acked(cache) > acked_at_cut, 120), edge.out[-3000:]
            resumed_after = time.monotonic() - healed_at  # Zenoh relinks, the uploader resends
            assert cloud.proc.wait(timeout=400) == 0, cloud.out[-3000:]
            assert wait_for(
                lambda: (
                    len(caches(storage, robot)) == ROUNDS
                    and all(uploaded(p) for p in caches(storage, robot))
                ),
                60,
            ), edge.out[-3000:]
            done_after = time.monotonic() - healed_at
        finally:
            edge.stop()
            cloud.stop()
    assert closed_during, "no round closed on the robot while it was cut off"
    stored = dataset_items(tmp_path / "cloud")
    assert len(stored) == len({i for i, _ in stored}), "an item is stored twice"
    assert {i for i, r in stored if r == robot} == harvest_of(storage, robot)
    assert "all rounds complete" in cloud.out
    print(
        f"\n[partition] cut {CUT_S} s with {acked_at_cut}/20 of {cache.name} acknowledged; "
        f"{len(closed_during)} round(s) closed on the robot meanwhile; acks again {resumed_after:.1f} s after the "
        f"heal; every cache uploaded and the run done {done_after:.0f} s after it; {len(stored)} items, each once"
    )
    # docs/design.md, a robot–cloud partition: "Acks resume 0.8–5.0 s after the heal; every cache
    # is uploaded and the run is done 18–23 s later, at the upload limit" (room for a loaded machine)
    assert resumed_after <= 15, resumed_after
    assert done_after <= 180, done_after
