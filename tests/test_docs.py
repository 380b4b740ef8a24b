"""The docs that are generated from the code match it: docs/topology.md's stage kinds."""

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
