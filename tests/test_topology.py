"""Topology validation: every error names the file, the line and the field."""
from pathlib import Path

import pytest

from harvestnet import topology
from harvestnet.topology import TopologyError

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = (ROOT / "topology.yaml").read_text()


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "topo.yaml"
    p.write_text(text)
    return p


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_default_topology_resolves_keys_from_names():
    topo = topology.load(ROOT / "topology.yaml")
    assert list(topo.stages) == ["source", "inference", "sampler", "cache", "uploader", "annotator", "trainer", "tuner"]
    inf = topo.stages["inference"]
    assert inf.host == "local"
    assert inf.inputs["frames"] == ["harvestnet/demo/local/source/frames"]
    assert inf.outputs["predictions"] == "harvestnet/demo/local/inference/predictions"
    assert topo.stages["sampler"].params.cache_size == 40
    assert topo.storage_root == (ROOT / "harvestnet-run").resolve()


def test_set_overrides_are_typed_and_validated(tmp_path):
    topo = topology.load(ROOT / "topology.yaml", ["stages.sampler.params.cache_size=7", "rounds.count=2"])
    assert topo.stages["sampler"].params.cache_size == 7 and topo.model.rounds.count == 2
    with pytest.raises(TopologyError) as err:
        topology.load(ROOT / "topology.yaml", ["stages.sampler.params.cache_size=lots"])
    assert str(err.value).startswith("--set: stages.sampler.params.cache_size:")
    with pytest.raises(TopologyError, match="expected dotted.key=value"):
        topology.load(ROOT / "topology.yaml", ["rounds.count"])


@pytest.mark.parametrize("old,new,needle,field,message", [
    ("cache_size: 40", "cache_size: many", "cache_size: many", "stages.sampler.params.cache_size", "valid integer"),
    ("kind: sampler", "kind: samplr", "kind: samplr", "stages.sampler.kind", "unknown stage kind 'samplr'"),
    ("mode: lockstep", "mode: sometimes", "mode: sometimes", "rounds.mode", "'lockstep' or 'live'"),
    ("count: 6 ", "count: 0 ", "count: 0", "rounds.count", "greater than or equal to 1"),
    ("model: trainer.model}", "model: trainer.weights}", "model: trainer.weights", "stages.inference.inputs.model",
     "publishes no 'weights'"),
    ("model: trainer.model}", "model: nobody.model}", "model: nobody.model", "stages.inference.inputs.model",
     "no stage named 'nobody'"),
    ("model: trainer.model}", "model: trainer.metrics}", "model: trainer.metrics", "stages.inference.inputs.model",
     "carries harvestnet.Metrics"),
    ("threshold: 0.5}", "threshold: 0.5, colour: red}", "colour: red", "stages.sampler.params.colour",
     "Extra inputs are not permitted"),
    ("  trainer:\n    kind: trainer\n", "  trainer:\n    kind: trainer\n    host: mars\n", "host: mars",
     "stages.trainer.host", "unknown host 'mars'"),
    ("inputs: {labelled: annotator.labelled}", "inputs: {}", "inputs: {}", "stages.trainer.inputs",
     "needs input 'labelled'"),
    ("pipeline: demo", "pipeline: demo/x", "pipeline: demo/x", "pipeline", "should match pattern"),
])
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
    with pytest.raises(TopologyError, match=r"topo.yaml:4: stages.a: duplicate key"):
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
