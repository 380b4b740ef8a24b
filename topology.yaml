# The default HarvestNet pipeline: all eight stages on this host, an embedded Zenoh router,
# the built-in scenario, storage in ./harvestnet-run. Schema: docs/topology.md.
pipeline: demo

zenoh:
  mode: peer                      # stages are Zenoh peers that reach each other through the router
  router:
    embedded: true                # harvestnet-launch runs the router in-process
    listen: ["tcp/127.0.0.1:7447"]

hosts:
  local: {}

rounds:
  count: 6                        # learning rounds ("days"); the target's look drifts each round
  frames_per_round: 1500
  mode: lockstep                  # the source waits for the new model and θ before each round
  deadline_s: 600

storage:
  root: ./harvestnet-run          # relative to this file

stages:
  # ---- robot side ----
  source:
    kind: frame_source
    params: {source: {kind: builtin}, seed: 0, encoding: png}
    inputs:
      ready: [inference.ready, sampler.ready]   # lockstep: who must hold the new feedback
      progress: sampler.decisions               # pace: at most `window` frames in flight to the sampler
  inference:
    kind: inference
    inputs: {frames: source.frames, rounds: source.rounds, model: trainer.model}
  sampler:
    kind: sampler
    params: {policy: threshold, targets: [3], cache_size: 40, threshold: 0.5}
    inputs: {predictions: inference.predictions, rounds: inference.rounds, params: tuner.params}
  cache:
    kind: cache_writer
    inputs: {frames: source.frames, decisions: sampler.decisions, rounds: sampler.rounds}
  uploader:
    kind: uploader
    inputs: {caches: cache.closed, acks: annotator.acks}
  # ---- cloud side ----
  annotator:
    kind: annotator
    params: {mode: ground_truth}
    inputs: {manifests: uploader.manifests, items: uploader.items}
  trainer:
    kind: trainer
    params: {arch: small_cnn, targets: [3], fine_tune: all}
    inputs: {labelled: annotator.labelled, rounds: source.rounds}   # rounds: the deadline counts from their end
  tuner:
    kind: threshold_tuner
    params: {method: logistic, class_weight: balanced, targets: [3]}
    inputs: {model: trainer.model}
