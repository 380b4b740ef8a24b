"""The docs that are generated from the code, or show it, match it: docs/topology.md's stage
kinds, and the README's stage kit example."""

import textwrap
from pathlib import Path

from harvestnet.tools import kinds

TOPOLOGY_DOC = Path(__file__).resolve().parent.parent / "docs" / "topology.md"


def test_the_stage_kinds_section_is_what_the_registry_renders():
    doc = TOPOLOGY_DOC.read_text()
    assert kinds.splice(doc, kinds.kinds_markdown()) == doc, (
        "docs/topology.md's stage kinds are out of date: run "
        "`python -m harvestnet.tools.kinds docs/topology.md` to rewrite them"
    )


def test_every_param_of_every_kind_has_a_meaning():
    rows = [
        (kind, name)
        for kind in kinds.registry.KINDS
        for name, _, meaning in kinds.param_rows(kinds.registry.kind(kind).Params)
        if not meaning
    ]
    assert not rows, f"params without a description (a docstring under the field): {rows}"


def test_splice_rewrites_only_between_the_markers():
    doc = f"head\n{kinds.BEGIN}\nold\n{kinds.END}\ntail\n"
    assert kinds.splice(doc, "new\n") == f"head\n{kinds.BEGIN}\n\nnew\n\n{kinds.END}\ntail\n"


def test_the_readmes_stage_kit_example_runs(tmp_path):
    readme = (TOPOLOGY_DOC.parent.parent / "README.md").read_text()
    contributing = readme[readme.index("## Contributing") :]
    example = textwrap.dedent(contributing.split("```python\n", 1)[1].split("```", 1)[0])
    topology = (TOPOLOGY_DOC.parent.parent / "topology.yaml").read_text()
    exec(example, {"TOPOLOGY_YAML": topology, "tmp_path": tmp_path})  # its assert is the check
