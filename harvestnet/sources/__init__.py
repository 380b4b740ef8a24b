"""Where the robot's frames come from: the built-in scenario, a class-per-folder image tree, video
files, a camera, an MCAP recording, a ROS 2 bag or a live ROS 2 topic — each a `Source` that hands
the frame_source stage one round of frames at a time. Pacing, encoding and publishing are the
stage's; a source only says what the frames are, in which order, and (when it knows) their truth,
media time and origin.

`SOURCE_KINDS` lists the kinds: each a spec class (its configuration, with a `kind` literal) and a
source class (built from the spec by `from_spec`). `SourceSpec` is their pydantic union on `kind`
and `open_source` turns a spec into its `Source`. Adding a kind: a module with its Spec and Source
(see spec.py and base.py), and its line in SOURCE_KINDS.

The modules: base.py (the Source, its frames and errors), spec.py (the Spec base, its field types
and the RunContext a spec is opened with), tree.py (the image-tree index and its split by track,
which the trainer also draws its D^0 and test set from), capture.py (what the video and camera kinds
share), and one module per kind: builtin, folder, video, camera, recording (the `mcap` kind),
rosbag, ros2.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Union

from pydantic import BaseModel, Field, TypeAdapter

from harvestnet import scenario
from harvestnet.sources.base import Source, SourceError, SourceFrame
from harvestnet.sources.builtin import BuiltinSource, BuiltinSpec
from harvestnet.sources.camera import CameraSource, CameraSpec
from harvestnet.sources.folder import FolderSpec, ImageFolderSource
from harvestnet.sources.recording import McapSource, McapSpec
from harvestnet.sources.ros2 import Ros2Source, Ros2Spec
from harvestnet.sources.rosbag import RosbagSource, RosbagSpec
from harvestnet.sources.spec import RunContext, Spec
from harvestnet.sources.video import VideoSource, VideoSpec

__all__ = [
    "SOURCE_KINDS",
    "BuiltinSpec",
    "CameraSpec",
    "FolderSpec",
    "McapSpec",
    "Ros2Spec",
    "RosbagSpec",
    "Source",
    "SourceError",
    "SourceFrame",
    "SourceSpec",
    "VideoSpec",
    "open_source",
    "parse_source_spec",
]

# kind -> (its spec class, whose `kind` literal is the key; its source class)
SOURCE_KINDS: dict[str, tuple[type[Spec], type[Source]]] = {
    "builtin": (BuiltinSpec, BuiltinSource),
    "folder": (FolderSpec, ImageFolderSource),
    "video": (VideoSpec, VideoSource),
    "camera": (CameraSpec, CameraSource),
    "mcap": (McapSpec, McapSource),
    "rosbag": (RosbagSpec, RosbagSource),
    "ros2": (Ros2Spec, Ros2Source),
}

SourceSpec = Annotated[
    Union[tuple(spec for spec, _ in SOURCE_KINDS.values())],  # noqa: UP007 (built from the table)
    Field(discriminator="kind"),
]
_SPEC = TypeAdapter(SourceSpec)


def parse_source_spec(data: Any) -> SourceSpec:
    """A SourceSpec from plain data (a topology's params); pydantic.ValidationError on bad input."""
    return _SPEC.validate_python(data)


def open_source(
    spec: SourceSpec | Mapping[str, Any],
    *,
    frames_per_round: int,
    rounds: int,
    seed: int,
    builtin: scenario.ScenarioConfig | None = None,
    base_dir: str | Path = ".",
) -> Source:
    """The Source a spec describes. frames_per_round and rounds are the run's (the topology's);
    a folder replay follows them, a camera takes frames_per_round, and video and MCAP sources
    have the rounds their files hold. Relative paths are taken from base_dir."""
    if not isinstance(spec, BaseModel):
        spec = parse_source_spec(spec)
    spec_class, source_class = SOURCE_KINDS.get(getattr(spec, "kind", None), (None, None))
    if spec_class is None or not isinstance(spec, spec_class):
        raise TypeError(f"not a source spec: {spec!r}")
    run = RunContext(frames_per_round, rounds, seed, builtin, Path(base_dir))
    return source_class.from_spec(spec, run)
