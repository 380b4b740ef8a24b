"""The `builtin` kind: the procedurally rendered scenario of harvestnet/scenario.py. Its settings
(seed, prevalence, drift) are the frame_source stage's own, handed in as the run's scenario config.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Literal

from harvestnet import scenario
from harvestnet.sources.base import Source, SourceFrame
from harvestnet.sources.spec import RunContext, Spec


class BuiltinSpec(Spec):
    """The procedural scenario; its settings (seed, prevalence, drift) are the stage's own."""

    kind: Literal["builtin"] = "builtin"


class BuiltinSource(Source):
    """The procedurally rendered scenario of harvestnet/scenario.py."""

    classes = scenario.CLASSES

    def __init__(self, cfg: scenario.ScenarioConfig):
        self.cfg = cfg

    @classmethod
    def from_spec(cls, spec: BuiltinSpec, run: RunContext) -> BuiltinSource:
        if run.builtin is None:
            raise ValueError("a builtin source needs the scenario config (builtin=...)")
        return cls(run.builtin)

    def rounds(self) -> int:
        return self.cfg.rounds

    def round_frames(self, r: int) -> Iterator[SourceFrame]:
        self._check_round(r)
        for i, (image, label) in enumerate(scenario.round_stream(self.cfg, r)):
            yield SourceFrame(
                image, label, None, f"builtin/seed-{self.cfg.seed}/round-{r}#{i}", None
            )
