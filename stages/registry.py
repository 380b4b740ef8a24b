"""Stage kinds by name. A kind is imported only when a topology uses it."""

from __future__ import annotations

import importlib

KINDS = {
    "frame_source": "harvestnet.stages.frame_source:FrameSource",
    "inference": "harvestnet.stages.inference:Inference",
    "sampler": "harvestnet.stages.sampler:Sampler",
    "cache_writer": "harvestnet.stages.cache_writer:CacheWriter",
    "uploader": "harvestnet.stages.uploader:Uploader",
    "annotator": "harvestnet.stages.annotator:Annotator",
    "trainer": "harvestnet.stages.trainer:Trainer",
    "threshold_tuner": "harvestnet.stages.threshold_tuner:ThresholdTuner",
}


def kind(name: str):
    module, _, cls = KINDS[name].partition(":")
    return getattr(importlib.import_module(module), cls)
