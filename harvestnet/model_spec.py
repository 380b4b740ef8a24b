"""A model as a topology names it, without torch: the architectures built here, a local model
file, a device. harvestnet/perception.py builds and runs the models.

The stages' params take these, so validating a topology (which every stage process and tool
does, for every stage) imports no torch, and neither does a stage that runs no model: importing
torch costs 1.2-1.5 s of CPU a process here, and finalizing it 0.4 s more.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

ARCHITECTURES = ("small_cnn", "resnet20")  # by name; perception.ARCHITECTURES holds their classes

DEVICE_PATTERN = r"^(auto|cpu|mps|cuda(:\d+)?)$"  # what the stages' `device` params accept


class LocalModel(BaseModel):
    """A model file a stage's params name (inference's `model`, the annotator's `teacher`), loaded
    with load_model(..., head="load"). TorchScript carries code, so it is taken from a local file only."""

    model_config = ConfigDict(extra="forbid")

    arch: str = "small_cnn"  # the architecture of a state dict; only a name for TorchScript
    weights: Path  # relative to the topology file (Topology.path_of)
    format: Literal["state_dict", "torchscript"] = "state_dict"
    num_classes: int = Field(ge=2)
    # the (width, height) frames are resized to for it; None: the architecture's own (32x32),
    # or 32x32 for a TorchScript file
    input_size: tuple[int, int] | None = None
