"""Topology validation: every error names the file, the line and the field."""

import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, launch, start_launcher, wait_for

from harvestnet import topology
from harvestnet.topology import TopologyError

DEFAULT = (ROOT / "topology.yaml").read_text()


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "topo.yaml"
    p.write_text(text)
    return p


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_default_topology_resolves_keys_from_names():
    topo = topology.load(ROOT / "topology.yaml")
    assert list(topo.stages) == [
        "source",
        "inference",
        "sampler",
        "cache",
        "uploader",
        "annotator",
        "trainer",
        "tuner",
    ]
    inf = topo.stages["inference"]
    assert inf.host == "local"
    assert inf.inputs["frames"] == ["harvestnet/demo/local/source/frames"]
    assert inf.outputs["predictions"] == "harvestnet/demo/local/inference/predictions"
    assert topo.stages["sampler"].params.cache_size == 40
    assert topo.storage_root == (ROOT / "harvestnet-run").resolve()


def test_the_topology_answers_what_stages_ask_of_it(tmp_path):
    topo = topology.load(ROOT / "topology.yaml")
    assert topo.path_of("weights/teacher.pt") == ROOT / "weights" / "teacher.pt"
    assert topo.path_of(Path("/abs/teacher.pt")) == Path("/abs/teacher.pt")
    assert topo.sampler_of(topo.stages["cache"]) is topo.stages["sampler"]
    assert topo.cache_names() == {"sampler": "local"}  # the cache writer files under its sampler's
    # frames go to inference and the cache writer; the sampler paces the source and feeds it back
    assert topo.frame_path(topo.stages["source"]) == {"inference", "sampler", "cache"}
    # a cache writer fed by no sampler files its caches under its own name
    text = DEFAULT.replace("decisions: sampler.decisions", "decisions: elsewhere/decisions")
    assert "elsewhere/decisions" in text
    alone = topology.load(write(tmp_path, text))
    assert alone.sampler_of(alone.stages["cache"]) is None
    assert alone.cache_names() == {"cache": "local"}


def test_set_overrides_are_typed_and_validated(tmp_path):
    topo = topology.load(
        ROOT / "topology.yaml", ["stages.sampler.params.cache_size=7", "rounds.count=2"]
    )
    assert topo.stages["sampler"].params.cache_size == 7 and topo.model.rounds.count == 2
    with pytest.raises(TopologyError) as err:
        topology.load(ROOT / "topology.yaml", ["stages.sampler.params.cache_size=lots"])
    assert str(err.value).startswith("--set: stages.sampler.params.cache_size:")
    with pytest.raises(TopologyError, match="expected dotted.key=value"):
        topology.load(ROOT / "topology.yaml", ["rounds.count"])


@pytest.mark.parametrize(
    "old,new,needle,field,message",
    [
        (
            "cache_size: 40",
            "cache_size: many",
            "cache_size: many",
            "stages.sampler.params.cache_size",
            "valid integer",
        ),
        (
            "kind: sampler",
            "kind: samplr",
            "kind: samplr",
            "stages.sampler.kind",
            "unknown stage kind 'samplr'",
        ),
        (
            "mode: lockstep",
            "mode: sometimes",
            "mode: sometimes",
            "rounds.mode",
            "'lockstep' or 'live'",
        ),
        ("count: 6 ", "count: 0 ", "count: 0", "rounds.count", "greater than or equal to 1"),
        (
            "model: trainer.model}",
            "model: trainer.weights}",
            "model: trainer.weights",
            "stages.inference.inputs.model",
            "publishes no 'weights'",
        ),
        (
            "model: trainer.model}",
            "model: nobody.model}",
            "model: nobody.model",
            "stages.inference.inputs.model",
            "no stage named 'nobody'",
        ),
        (
            "model: trainer.model}",
            "model: trainer.metrics}",
            "model: trainer.metrics",
            "stages.inference.inputs.model",
            "carries harvestnet.Metrics",
        ),
        (
            "progress: sampler.decisions",
            "progress: sampler.rounds",
            "progress: sampler.rounds",
            "stages.source.inputs.progress",
            "carries harvestnet.RoundMarker, this input expects harvestnet.Prediction or "
            "harvestnet.Decision",
        ),
        (
            "threshold: 0.5}",
            "threshold: 0.5, colour: red}",
            "colour: red",
            "stages.sampler.params.colour",
            "unknown field; fields: policy, score, targets, cache_size, threshold, fill, diverse, explore, seed",
        ),
        (
            "  trainer:\n    kind: trainer\n",
            "  trainer:\n    kind: trainer\n    host: mars\n",
            "host: mars",
            "stages.trainer.host",
            "unknown host 'mars'",
        ),
        (
            "inputs: {labelled: annotator.labelled, rounds: source.rounds}",
            "inputs: {}",
            "inputs: {}",
            "stages.trainer.inputs",
            "needs input 'labelled'",
        ),
        (
            "pipeline: demo",
            "pipeline: demo/x",
            "pipeline: demo/x",
            "pipeline",
            "should match pattern",
        ),
        (  # a host is a key chunk and a robot's folder: no dots, no slashes
            "  local: {}",
            "  local.1: {}",
            "local.1: {}",
            "hosts.local.1",
            "a host name may hold only letters, digits, '_' and '-'",
        ),
    ],
)
def test_errors_name_file_line_and_field(tmp_path, old, new, needle, field, message):
    assert old in DEFAULT
    text = DEFAULT.replace(old, new, 1)
    path = write(tmp_path, text)
    with pytest.raises(TopologyError) as err:
        topology.load(path)
    e = err.value
    assert (e.file, e.line, e.field) == (str(path), line_of(text, needle), field), str(e)
    assert message in e.message
    assert str(e).startswith(f"{path}:{e.line}: {field}: ")


def test_missing_required_section_and_duplicates(tmp_path):
    with pytest.raises(TopologyError, match=r"topo.yaml:1: stages: Field required"):
        topology.load(write(tmp_path, "pipeline: x\n"))
    text = "pipeline: x\nstages:\n  a: {kind: trainer}\n  a: {kind: trainer}\n"
    with pytest.raises(
        TopologyError, match=r"topo.yaml:4: stages.a: duplicate key 'a': already given at line 3"
    ):
        topology.load(write(tmp_path, text))


def test_bad_yaml_and_missing_file(tmp_path):
    with pytest.raises(TopologyError, match=r"topo.yaml:2: not valid YAML"):
        topology.load(write(tmp_path, "pipeline: x\n\tstages: {}\n"))
    with pytest.raises(TopologyError, match="cannot read"):
        topology.load(tmp_path / "absent.yaml")


def test_describe_lists_every_key():
    text = topology.describe(topology.load(ROOT / "topology.yaml"))
    assert "in  frames       <- harvestnet/demo/local/source/frames" in text
    assert "out params       -> harvestnet/demo/local/tuner/params" in text


def test_the_gtsrb_example_is_a_valid_topology():
    topo = topology.load(ROOT / "docs" / "examples" / "gtsrb-road-work.yaml")
    assert topo.stages["trainer"].params.arch == "resnet20"
    assert topo.stages["source"].params.source.targets == ["00025"]  # quoted, so not the octal 21


EXAMPLES = [ROOT / "topology.yaml"] + sorted(
    p
    for p in (ROOT / "docs" / "examples").glob("*.yaml")
    if p.read_text().startswith("#")
    and "\npipeline:" in p.read_text()  # not a bench spec or an attach file
)


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_every_example_topology_loads_and_times_its_trainer_from_the_robots(path):
    topo = topology.load(path)
    sources = {s.name for s in topo.stages.values() if s.kind == "frame_source"}
    for trainer in [s for s in topo.stages.values() if s.kind == "trainer"]:
        wired = {key.rsplit("/", 2)[-2] for key in trainer.inputs["rounds"]}
        assert wired == sources, (trainer.name, wired)


def closed_port() -> int:
    with socket.socket() as s:  # bound, then closed: nothing listens there
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_until(args: list[str], line_start: str, timeout: float) -> tuple[str, int | None]:
    """harvestnet-launch until it prints a line starting with `line_start` (then Ctrl-C) or exits."""
    with start_launcher(*args) as run:
        wait_for(
            lambda: (
                run.proc.poll() is not None
                or any(line.startswith(line_start) for _, line in list(run.lines))
            ),
            timeout=timeout,
        )
        try:  # a launcher that printed its last line may still be exiting: not Ctrl-C'd then
            run.proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            pass
        code = run.stop(timeout=60)
    return run.out, code


STAGE_KINDS = (
    "frame_source, inference, sampler, cache_writer, uploader, annotator, trainer, threshold_tuner"
)
STAGE_NAMES = "source, inference, sampler, cache, uploader, annotator, trainer, tuner"

# (case, the change to the default topology, the line the error names, its message after "file:line: ")
BAD_FILES = [
    (
        "missing field",
        ("  sampler:\n    kind: sampler\n", "  sampler:\n"),
        "  sampler:",
        "stages.sampler.kind: Field required",
    ),
    (
        "wrong type",
        ("cache_size: 40", "cache_size: many"),
        "cache_size: many",
        "stages.sampler.params.cache_size: Input should be a valid integer, unable to parse string as an integer",
    ),
    (
        "a stage that is not a mapping",
        (
            "  tuner:\n    kind: threshold_tuner\n    params: {method: logistic, "
            "class_weight: balanced, targets: [3]}\n    inputs: {model: trainer.model}",
            "  tuner: threshold_tuner",
        ),
        "  tuner: threshold_tuner",
        "stages.tuner: should be a mapping, got the string 'threshold_tuner'",
    ),
    (
        "unknown stage kind",
        ("kind: sampler", "kind: samplr"),
        "kind: samplr",
        f"stages.sampler.kind: unknown stage kind 'samplr' (did you mean 'sampler'?); known: {STAGE_KINDS}",
    ),
    (
        "duplicate stage names",
        ("  tuner:\n", "  sampler:\n"),
        ("  sampler:", 2),
        "stages.sampler: duplicate key 'sampler': already given at line {first}; each stage needs a name of its own",
    ),
    (
        "an input from a stage that does not exist",
        ("model: trainer.model}", "model: trainr.model}"),
        "trainr.model",
        f"stages.inference.inputs.model: no stage named 'trainr' (did you mean 'trainer'?); stages: {STAGE_NAMES}",
    ),
    (
        "a port no stage publishes",
        ("model: trainer.model}", "model: trainer.weights}"),
        "trainer.weights",
        "stages.inference.inputs.model: stage 'trainer' (trainer) publishes no 'weights'; it publishes: model, metrics",
    ),
    (
        "a key no stage publishes",
        ("model: trainer.model}", "model: harvestnet/demo/local/trainer/weights}"),
        "trainer/weights",
        "stages.inference.inputs.model: no stage publishes harvestnet/demo/local/trainer/weights: "
        "stage 'trainer' (trainer) publishes harvestnet/demo/local/trainer/model, "
        "harvestnet/demo/local/trainer/metrics",
    ),
    (
        "a password in the database URL",
        (
            "  root: ./harvestnet-run",
            "  root: ./harvestnet-run\n  database: postgresql://hn:secret@db/hn",
        ),
        "database:",
        "storage.database: holds a password: put it in ~/.pgpass or PGPASSWORD instead, where libpq finds it",
    ),
    (
        "a database URL of another engine",
        ("  root: ./harvestnet-run", "  root: ./harvestnet-run\n  database: mysql://hn@db/hn"),
        "database:",
        "storage.database: a PostgreSQL URL starts with postgresql:// or postgres://, got 'mysql://hn@db/hn'",
    ),
    (
        "a database URL's port out of range",
        (
            "  root: ./harvestnet-run",
            "  root: ./harvestnet-run\n  database: postgresql://hn@db:99999/hn",
        ),
        "database:",
        "storage.database: port '99999' is not a TCP port (1-65535)",
    ),
    (
        "not a key expression",
        ("model: trainer.model}", "model: harvestnet//model}"),
        "harvestnet//model",
        "stages.inference.inputs.model: 'harvestnet//model' is not a Zenoh key expression: Invalid Key Expr "
        "`harvestnet//model`: empty chunks are forbidden, as well as leading and trailing slashes",
    ),
    (
        "a YAML alias that contains itself",  # was a RecursionError traceback
        ("rounds:\n", "loop: &loop [*loop]\nrounds:\n"),
        "loop: &loop",
        "loop.0: a YAML alias that contains itself",
    ),
    (
        "aliases that expand past any topology",  # a "billion laughs" file: --check hung
        (
            "rounds:\n",
            "l0: &l0 [x, x, x, x, x, x, x, x, x, x]\n"
            + "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]\n" for i in range(1, 9))
            + "rounds:\n",
        ),
        "l0: &l0",
        "l4.7.8.8.8.0: more than 100000 values once its aliases are expanded",
    ),
]


@pytest.mark.parametrize("case,edit,needle,message", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_a_bad_topology_file_is_refused_with_its_line_and_a_plain_message(
    tmp_path, case, edit, needle, message
):
    old, new = edit
    assert old in DEFAULT
    text = DEFAULT.replace(old, new, 1)
    path = write(tmp_path, text)
    needle, nth = needle if isinstance(needle, tuple) else (needle, 1)
    line = [i for i, text_line in enumerate(text.splitlines(), 1) if needle in text_line][nth - 1]
    expected = f"{path}:{line}: " + message.format(first=line_of(text, "  sampler:"))
    with pytest.raises(TopologyError) as err:
        topology.load(path)
    assert str(err.value) == expected


def test_a_storage_root_that_cannot_hold_a_run_is_refused_by_check(tmp_path):
    """It was a raw NotADirectoryError traceback at run time."""
    (tmp_path / "a-file").write_text("")
    for root, why in (
        (tmp_path / "a-file", f"{tmp_path / 'a-file'} is a file, not a folder"),
        (tmp_path / "a-file" / "run", "cannot be made: " + str(tmp_path / "a-file")),
    ):
        run = launch("topology.yaml", "--check", "--set", f"storage.root={root}", timeout=60)
        assert run.returncode == 2 and run.stderr.startswith("error: --set: storage.root: ")
        assert why in run.stderr and len(run.stderr.splitlines()) == 1, run.stderr


def test_an_unreachable_router_is_named_at_once_and_the_launch_fails_within_seconds(tmp_path):
    endpoint = f"tcp/127.0.0.1:{closed_port()}"
    out, code = launch_until(
        [
            "topology.yaml",
            "--set",
            f"storage.root={tmp_path}",
            "--set",
            "zenoh.router.embedded=false",
            "--set",
            f"zenoh.connect=[{endpoint}]",
        ],
        "error:",
        timeout=120,
    )
    assert code == 1, out
    lines = out.splitlines()
    assert lines[0] == (
        f"[launch] warning: the Zenoh router at {endpoint} does not answer (Connection refused): "
        "waiting up to 10 s for it"
    )
    assert lines[-1] == f"error: no Zenoh router answered at {endpoint} within 10 s"
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir()), (
        "a stage was started"
    )


def test_an_unreachable_cloud_database_is_named_at_once_and_its_stages_say_so_in_one_line(
    tmp_path, router_endpoint
):
    port = closed_port()
    out, code = launch_until(
        [
            "topology.yaml",
            "--set",
            f"storage.root={tmp_path}",
            "--set",
            f"zenoh.router.listen=[{router_endpoint}]",
            "--set",
            f"storage.database=postgresql://harvestnet@127.0.0.1:{port}/harvestnet",
        ],
        "[launch] stage annotator exited with 1",
        timeout=180,
    )
    lines = out.splitlines()
    assert lines[1] == (
        f"[launch] warning: the cloud database at tcp/127.0.0.1:{port} does not answer "
        "(Connection refused): its stages wait up to 30 s for it at each start"
    ), out
    said = [line for line in lines if " annotator " in line and "ERROR" in line]
    assert said and said[0].endswith(
        f"ERROR database postgresql://127.0.0.1:{port}/harvestnet did not answer within 30 s: "
        "Is the server running on that host and accepting TCP/IP connections?"
    ), out
    assert "Traceback" not in out and "did not stop" not in out  # those waiting stop at once
    assert code == 130, out  # stopped by the Ctrl-C


def test_an_unreachable_host_link_is_named_before_the_stages_start(tmp_path, router_endpoint):
    endpoint = f"tcp/127.0.0.1:{closed_port()}"
    out, code = launch_until(
        [
            "topology.yaml",
            "--set",
            f"storage.root={tmp_path}",
            "--set",
            f"zenoh.router.listen=[{router_endpoint}]",
            "--set",
            f"hosts.local.connect=[{endpoint}]",
        ],
        "[launch] started",
        timeout=120,
    )
    lines = out.splitlines()
    assert lines[1] == (
        f"[launch] warning: host local's link to {endpoint} does not answer (Connection refused): "
        "its stages reach the others only through the router"
    ), out
    assert code == 130, out  # stopped by the Ctrl-C
    doctor = subprocess.run(
        [
            sys.executable,
            "-m",
            "harvestnet.tools.doctor",
            "topology.yaml",
            "--wait",
            "1",
            "--set",
            f"zenoh.router.listen=[{router_endpoint}]",
            "--set",
            f"hosts.local.connect=[{endpoint}]",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        f"FAIL  host local connects to {endpoint} does not answer (Connection refused): is the machine it "
        "names up, and listening there?"
    ) in doctor.stdout, doctor.stdout
    assert doctor.returncode == 1


@pytest.mark.parametrize(
    "assignment,message",
    [
        (
            "zenoh.router.listen=[127.0.0.1:7600]",
            "--set: zenoh.router.listen.0: '127.0.0.1:7600' is not a Zenoh endpoint: expected "
            "<protocol>/<address>, e.g. tcp/127.0.0.1:7600",
        ),
        (
            "hosts.local.connect=[tpc/10.0.0.1:7447]",
            "--set: hosts.local.connect.0: 'tpc/10.0.0.1:7447': no Zenoh protocol 'tpc' (did you "
            "mean 'tcp'?); known: tcp, udp, tls, quic, ws, unixsock-stream, unixpipe, serial, vsock",
        ),
        (
            "stages.smapler.params.cache_size=3",
            "--set: stages.smapler.kind: no stage 'smapler' here (did you mean 'sampler'?), and a "
            "new stage needs a kind",
        ),
        (
            "stages.sampler.params.cahce_size=3",
            "--set: stages.sampler.params.cahce_size: unknown field (did you mean 'cache_size'?); "
            "fields: policy, score, targets, cache_size, threshold, fill, diverse, explore, seed",
        ),
        (
            "rounds.cuont=3",
            "--set: rounds.cuont: unknown field (did you mean 'count'?); fields: count, "
            "frames_per_round, mode, deadline_s",
        ),
    ],
)
def test_typos_in_endpoints_stage_and_field_names_are_named_with_the_nearest_good_one(
    assignment, message
):
    with pytest.raises(TopologyError) as err:
        topology.load(ROOT / "topology.yaml", [assignment])
    assert str(err.value) == message


def test_check_wants_one_target_list_along_the_feedback_and_graph_starts_nothing(tmp_path):
    run = launch(
        "topology.yaml", "--check", "--set", "stages.sampler.params.targets=[2]", timeout=120
    )
    assert run.returncode == 2 and run.stderr == (
        "error: --set: stages.sampler.params.targets: [2], but its `params` input comes from tuner, "
        "whose targets are [3]: give both the same targets\n"
    )
    run = launch(
        "topology.yaml", "--check", "--set", "stages.tuner.params.targets=[0, 3]", timeout=120
    )
    assert "its `params` input comes from tuner, whose targets are [0, 3]" in run.stderr
    run = launch(
        "topology.yaml",
        "--check",
        *("--set", "stages.tuner.params.targets=[0]", "--set", "stages.sampler.params.targets=[0]"),
        timeout=120,
    )
    assert (
        run.returncode == 2
        and "stages.tuner.params.targets: [0], but its `model` input comes" in (run.stderr)
    )
    run = launch(
        "topology.yaml", "--graph", "--set", f"storage.root={tmp_path / 'run'}", timeout=120
    )
    assert run.returncode == 0 and run.stdout.startswith("flowchart"), run.stderr
    assert not (tmp_path / "run").exists()  # drawn, not started
