"""A source kind's configuration: the `Spec` base every kind's spec extends (a `kind` literal, then
its own fields; unknown fields refused), the field types they share, and the `RunContext` a spec is
opened with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from harvestnet import scenario

PositiveInt = Annotated[int, Field(ge=1)]
SizeSpec = PositiveInt | tuple[PositiveInt, PositiveInt]
Share = Annotated[float, Field(ge=0, le=1)]


class Spec(BaseModel):
    """The configuration of one source kind: a `kind` literal naming it, then its own fields."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @property
    def gives_truth(self) -> bool:
        """Whether its frames carry their class (labelled data replayed), so that ground truth can
        annotate them. A kind that may (a recording of either) says True."""
        return True

    def check(self, base_dir: Path) -> None:
        """What `--check` can find wrong without playing the source (SourceError); relative paths
        are taken from base_dir. Most kinds have nothing to check beyond their fields."""


@dataclass(frozen=True)
class RunContext:
    """What a spec is opened with besides itself: the run's (the topology's) round shape and seed,
    the built-in scenario's config, and the folder relative paths are taken from."""

    frames_per_round: int
    rounds: int
    seed: int
    builtin: scenario.ScenarioConfig | None = None
    base_dir: Path = Path(".")

    def at(self, path: Path) -> Path:
        return resolve(path, self.base_dir)


def resolve(path: Path, base_dir: Path) -> Path:
    """A spec's path: ~ expanded, a relative one taken from base_dir."""
    path = path.expanduser()
    return path if path.is_absolute() else base_dir / path
