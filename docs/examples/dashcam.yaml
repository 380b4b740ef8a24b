# Real dashcam video (the Dashcam Accident Dataset's clips in ../shared/data/dashcam: 1280x720,
# 25 fps, 4 s each) through the whole loop at its native size: frames travel as 720p JPEG, the
# round caches, uploads and the dataset keep them full size, and only the model sees them at its
# 32x32 input. Target: class 1, "positive" (an accident happens in the clip).
#   harvestnet-launch docs/examples/dashcam.yaml          (needs ../shared/data; paths are relative to this file)
# The stream plays the training clips' `stream` split at 25 fps; D^0 comes from the other clips of
# the same folder (2 per class, whole clips), the test set from the testing clips.
pipeline: dashcam

zenoh:
  mode: peer
  router: {embedded: true, listen: ["tcp/127.0.0.1:7449"]}

hosts: {local: {}}

rounds: {count: 3, frames_per_round: 200, mode: lockstep, deadline_s: 600}

storage: {root: ../../harvestnet-run-dashcam}   # beside the default run; ignored by git

stages:
  source:
    kind: frame_source
    params:
      encoding: jpeg
      jpeg_quality: 90
      fps: native                               # 25 fps, as the camera recorded it
      source:
        kind: folder
        root: ../../../shared/data/dashcam/training
        size: null                              # native 1280x720
        split: stream
        fractions: {bootstrap: 0.4, stream: 0.6}
    inputs:
      ready: [inference.ready, sampler.ready]
      progress: sampler.decisions
  inference:
    kind: inference
    inputs: {frames: source.frames, rounds: source.rounds, model: trainer.model}
  sampler:
    kind: sampler
    params: {policy: threshold, targets: [1], cache_size: 40, threshold: 0.5}
    inputs: {predictions: inference.predictions, rounds: inference.rounds, params: tuner.params}
  cache:
    kind: cache_writer
    inputs: {frames: source.frames, decisions: sampler.decisions, rounds: sampler.rounds}
  uploader:
    kind: uploader
    inputs: {caches: cache.closed, acks: annotator.acks}
  annotator:
    kind: annotator
    inputs: {manifests: uploader.manifests, items: uploader.items}
  trainer:
    kind: trainer
    params:
      targets: [1]
      test_dir: ../../../shared/data/dashcam/testing
      test_per_class: 150
      bootstrap_per_class: 150
      bootstrap_target_tracks: 2
      clip_every_n: 2
    inputs: {labelled: annotator.labelled, rounds: source.rounds}   # rounds: the deadline counts from their end
  tuner:
    kind: threshold_tuner
    params: {method: logistic, class_weight: balanced, targets: [1]}
    inputs: {model: trainer.model}
