"""A fleet: `robots:` and `{robot}` templates expanded with their lines; robots and cloud as separate
launchers (`--host`), on this machine and as hosts in network namespaces made by the test."""

import functools
import sqlite3
import time
from pathlib import Path

import pytest
from conftest import (
    LAUNCHER,
    ROOT,
    Running,
    free_port,
    launch,
    log_line,
    sets,
    start_router,
    wait_for,
)
from netns import Hosts
from test_topology import line_of, write

from harvestnet import topology
from harvestnet.storage import layout
from harvestnet.storage.dataset import content_hash
from harvestnet.storage.round_cache import read_round_cache
from harvestnet.topology import TopologyError

FLEET = ROOT / "docs" / "examples" / "fleet.yaml"
TEXT = FLEET.read_text()
SMALL = [
    "rounds.count=2",
    "rounds.frames_per_round=200",
    "stages.trainer.params.epochs_bootstrap=3",
    "stages.trainer.params.epochs=2",
    "stages.trainer.params.bootstrap_per_class=40",
    "stages.trainer.params.test_per_class=30",
    "stages.sampler-{robot}.params.cache_size=10",
]


# ---- the templates ----------------------------------------------------------------------------


def test_a_fleet_is_written_once_and_expands_per_robot():
    topo = topology.load(FLEET)
    assert topo.model.robots == ["robot-1", "robot-2", "robot-3"]
    assert set(topo.model.hosts) == {"robot-1", "robot-2", "robot-3", "cloud"}
    inf = topo.stages["inference-robot-2"]
    assert inf.host == "robot-2"
    assert inf.inputs["frames"] == [
        "harvestnet/fleet/robot-2/source-robot-2/frames"
    ]  # its own robot's
    assert inf.inputs["model"] == ["harvestnet/fleet/cloud/trainer/model"]
    assert [topo.stages[f"source-robot-{i}"].params.seed for i in (1, 2, 3)] == [
        0,
        1,
        2,
    ]  # {robot_index}: a number
    assert topo.stages["annotator"].inputs["items"] == [  # a cloud stage takes every robot's
        f"harvestnet/fleet/robot-{i}/uploader-robot-{i}/items" for i in (1, 2, 3)
    ]
    assert topo.stages["source-robot-1"].inputs["ready"] == [
        "harvestnet/fleet/robot-1/inference-robot-1/ready",
        "harvestnet/fleet/robot-1/sampler-robot-1/ready",
    ]


def test_one_robot_is_refined_by_name_and_overrides_reach_the_copies():
    topo = topology.load(
        FLEET,
        [
            "robots=[a, b]",
            "stages.sampler-{robot}.params.cache_size=9",
            "stages.sampler-b.params.cache_size=3",
        ],
    )
    assert [s for s in topo.stages if s.startswith("sampler")] == ["sampler-a", "sampler-b"]
    assert topo.stages["sampler-a"].params.cache_size == 9
    assert topo.stages["sampler-b"].params.cache_size == 3
    assert topo.stages["sampler-b"].params.policy == "threshold"  # the rest of the template stays


def theta_per_robot(tmp_path) -> Path:
    """The example with a tuner per robot in place of the fleet's one."""
    text = TEXT.replace("      params: tuner.params ", "      params: tuner-{robot}.params ") + (
        "  tuner-{robot}:\n    kind: threshold_tuner\n    host: cloud\n"
        '    params: {method: logistic, targets: [3], robots: ["{robot}"]}\n    inputs: {model: trainer.model}\n'
    )
    return write(tmp_path, text)


def test_a_tuner_per_robot_fits_on_its_robots_harvest(tmp_path):
    topo = topology.load(theta_per_robot(tmp_path))
    assert topo.stages["tuner-robot-3"].params.robots == ["robot-3"]
    assert topo.stages["tuner-robot-3"].host == "cloud"
    assert topo.stages["sampler-robot-3"].inputs["params"] == [
        "harvestnet/fleet/cloud/tuner-robot-3/params"
    ]


@pytest.mark.parametrize(
    "change, needle, message",
    [
        (
            ("robots: [robot-1, robot-2, robot-3]", ""),
            '"{robot}": {}',
            "hosts.{robot}: {robot} in a name needs a top-level `robots:` list of robot names",
        ),
        (
            ("robots: [robot-1, robot-2, robot-3]", "robots: [robot-1, robot 2]"),
            "robots:",
            "robots.1: a robot name may hold only letters, digits, '_' and '-'",
        ),
        (
            ("robots: [robot-1, robot-2, robot-3]", "robots: [a, b, a]"),
            "robots:",
            "robots.2: robot 'a' is listed twice",
        ),
        (
            (
                "    params: {method: logistic, class_weight: balanced, targets: [3]}",
                '    params: {method: logistic, class_weight: balanced, targets: [3], robots: ["{robot}"]}',
            ),
            'robots: ["{robot}"]',
            "stages.tuner.params: {robot} is filled in only in a stage whose name holds it",
        ),
        (
            (
                '    host: "{robot}"\n    inputs:\n      caches',
                '    host: "{robot}x"\n    inputs:\n      caches',
            ),
            'host: "{robot}x"',
            "stages.uploader-robot-1.host: unknown host 'robot-1x'",
        ),
    ],
)
def test_fleet_errors_name_the_line_of_the_template(tmp_path, change, needle, message):
    text = TEXT.replace(*change)
    assert text != TEXT
    path = write(tmp_path, text)
    with pytest.raises(TopologyError) as exc:
        topology.load(path)
    assert str(exc.value).startswith(f"{path}:{line_of(text, needle)}: {message}"), str(exc.value)


def test_two_peer_hosts_that_cannot_reach_each_other_are_refused():
    # the router does not relay between two peers: one of them must be a client, or both listen
    # where the other reaches them
    with pytest.raises(TopologyError) as exc:
        topology.load(FLEET, ["hosts.cloud.mode=peer", "zenoh.router.listen=[tcp/10.1.2.3:7447]"])
    assert (
        "inference-robot-1 on robot-1 takes trainer's messages on cloud, both Zenoh peers"
        in str(exc.value)
    )
    robot_hosts = line_of(TEXT, '"{robot}": {}')
    assert str(exc.value).startswith(f"{FLEET}:{robot_hosts}: hosts.robot-1: "), str(exc.value)
    topology.load(
        FLEET, ["zenoh.router.listen=[tcp/10.1.2.3:7447]"]
    )  # the example: the cloud is a client
    topology.load(
        FLEET, ["hosts.cloud.mode=peer"]
    )  # all on one machine (loopback): peers link anyway


def test_with_host_the_topology_must_say_which_host_runs_the_router(tmp_path):
    path = write(
        tmp_path, TEXT.replace("    host: cloud                   # the cloud's launcher", "    # ")
    )
    run = launch(str(path), "--host", "robot-1", timeout=60)
    assert run.returncode == 2
    assert (
        "zenoh.router.host: with --host, say which host's launcher runs the embedded router"
        in run.stderr
    )


# ---- running a fleet --------------------------------------------------------------------------


def launch_argv(
    host: str, storage: Path, endpoint: str, robots: list[str], *more: str, path: Path = FLEET
) -> list[str]:
    """The arguments of one host's harvestnet-launch (for conftest.Running)."""
    overrides = [
        f"robots=[{', '.join(robots)}]",
        f"zenoh.router.listen=[{endpoint}]",
        f"storage.root={storage}",
        *SMALL,
        *more,
    ]
    return [*LAUNCHER, str(path), "--host", host, *sets(overrides)]


def caches(storage: Path, robot: str) -> list[Path]:
    return layout.round_caches(layout.cache_dir(storage, robot) / f"sampler-{robot}")


def uploaded(path: Path) -> bool:
    return layout.uploaded_path(path).exists()


def harvest_of(storage: Path, robot: str) -> set[str]:
    """The content hashes of everything in the robot's caches that it holds as fully uploaded."""
    return {
        content_hash(item.image)
        for path in caches(storage, robot)
        if uploaded(path)
        for item in read_round_cache(path)
    }


def dataset_items(cloud: Path) -> list[tuple[str, str]]:
    db = sqlite3.connect(layout.database_path(cloud))
    try:
        return db.execute("SELECT id, robot FROM items WHERE source = 'harvest'").fetchall()
    finally:
        db.close()


@pytest.mark.integration
def test_a_silent_robot_misses_the_deadline_and_a_late_one_gets_the_current_model_at_once(tmp_path):
    """Cloud and robot-1 as their own launchers; robot-2 stays off until model v1 is out: the round
    goes on without it at the deadline, then it joins with the current model and θ, and its caches
    land in the dataset tagged with it (the run is stopped then: its rounds are many, to outlast it)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robots = ["robot-1", "robot-2"]
    more = ["rounds.count=20", "rounds.deadline_s=6"]

    def start(host: str) -> Running:
        return Running(*launch_argv(host, tmp_path / host, endpoint, robots, *more))

    launches = [start("cloud")]
    cloud = launches[0]
    try:
        assert wait_for(lambda: "embedded Zenoh router listening" in cloud.out, 60), cloud.out
        launches.append(start("robot-1"))
        assert wait_for(
            lambda: "robot-2 (sampler-robot-2) missed the deadline" in cloud.out, 300
        ), cloud.out[-3000:]
        assert wait_for(lambda: "model v1 (through round 0)" in cloud.out, 120), cloud.out[-3000:]
        late = start("robot-2")
        launches.append(late)
        assert wait_for(lambda: harvest_of(tmp_path / "robot-2", "robot-2"), 300), (
            late.out[-3000:] + cloud.out[-3000:]
        )
    finally:
        for running in reversed(launches):
            running.stop()
    # a late joiner is handed the latest model and θ before its first frame: never f^0 or θ v1
    received = [line for line in late.out.splitlines() if " received (" in line]
    assert received and all("model v0 " not in line and "θ v1 " not in line for line in received), (
        received
    )
    stored = dataset_items(tmp_path / "cloud")
    assert len(stored) == len({i for i, _ in stored})  # each item once
    for robot in robots:  # everything a robot holds as uploaded is in the dataset, under its name
        assert harvest_of(tmp_path / robot, robot) <= {i for i, r in stored if r == robot}
    assert "Traceback" not in cloud.out + late.out


@pytest.mark.integration
def test_three_hosts_in_network_namespaces_run_full_rounds(tmp_path):
    """The cloud and two robots, each in a namespace of its own with its own launcher, linked only
    through the cloud's router at the address the test gave it: every round completes, every cached
    item reaches the dataset once, tagged with its robot, and each robot runs the θ of its own tuner."""
    robots = ["robot-1", "robot-2"]
    path = theta_per_robot(tmp_path)
    with Hosts(["cloud", *robots]) as hosts:
        endpoint = f"tcp/{hosts.addr['cloud']}:7447"

        def start(host: str) -> Running:
            argv = launch_argv(host, tmp_path / host, endpoint, robots, path=path)
            return Running(*argv, python=functools.partial(hosts.python, host))

        started = time.monotonic()
        cloud = start("cloud")
        assert wait_for(lambda: "embedded Zenoh router listening" in cloud.out, 60), cloud.out
        fleet = [start(r) for r in robots]
        try:
            assert cloud.proc.wait(timeout=400) == 0, cloud.out[-3000:]
            for robot in robots:  # the last acks may still be on their way
                assert wait_for(
                    lambda: all(uploaded(p) for p in caches(tmp_path / robot, robot)), 30
                )
        finally:
            for running in fleet:
                running.stop()
            cloud.stop()
        print(
            f"\n[3 hosts in namespaces] 2 rounds x 200 frames per robot in {time.monotonic() - started:.0f} s"
        )
    assert "all rounds complete" in cloud.out, cloud.out[-3000:]
    stored = dataset_items(tmp_path / "cloud")
    assert len(stored) == len({i for i, _ in stored})
    for robot in robots:
        out = fleet[robots.index(robot)].out
        assert "[launch] all 5 stages up" in out
        # its sampler ran round 1 on the θ its own tuner fitted on its harvest after round 0
        fitted = log_line(f"tuner-{robot}", "INFO", r"θ v2 = ([0-9.]+) for model v1").search(
            cloud.out
        )
        ran = log_line(f"sampler-{robot}", "INFO", r"round 1: .*θ v2 = ([0-9.]+)\)").search(out)
        assert fitted and ran and f"{float(fitted.group(1)):.3f}" == ran.group(1), (fitted, ran)
        assert len(caches(tmp_path / robot, robot)) == 2
        assert {i for i, r in stored if r == robot} == harvest_of(tmp_path / robot, robot) != set()


@pytest.mark.integration
def test_a_robot_behind_its_site_router_reaches_the_cloud_through_it(tmp_path):
    """Client mode; the robot's host names its site's router (`hosts.<name>.router`), a Zenoh router
    of its own linked to the cloud's: the robot's launcher waits for that one, not the cloud's, and
    the rounds complete through it."""
    cloud_ep, site_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    more = ["zenoh.mode=client", f"hosts.{{robot}}.router=[{site_ep}]"]

    def start(host: str) -> Running:
        return Running(*launch_argv(host, tmp_path / host, cloud_ep, ["robot-1"], *more))

    launches = [start("cloud")]
    site = None
    try:
        assert wait_for(lambda: "embedded Zenoh router listening" in launches[0].out, 60), launches[
            0
        ].out
        launches.append(start("robot-1"))
        assert wait_for(
            lambda: f"the Zenoh router at {site_ep} does not answer" in launches[1].out, 30
        ), launches[1].out  # the site's router is not up yet: the robot names it, not the cloud's
        site = start_router(site_ep, cloud_ep)
        assert launches[0].proc.wait(timeout=300) == 0, (
            launches[0].out[-3000:] + launches[1].out[-3000:]
        )
        assert wait_for(
            lambda: all(uploaded(p) for p in caches(tmp_path / "robot-1", "robot-1")), 30
        )
    finally:
        for running in reversed(launches):
            running.stop()
        if site is not None:
            site.terminate()
            site.wait(timeout=30)
    stored = dataset_items(tmp_path / "cloud")
    assert len(caches(tmp_path / "robot-1", "robot-1")) == 2
    assert (
        {i for i, r in stored if r == "robot-1"}
        == harvest_of(tmp_path / "robot-1", "robot-1")
        != set()
    )
