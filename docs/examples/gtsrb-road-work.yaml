# GTSRB "road work" (class folder 00025) replayed as six days of whole tracks, ResNet-20 starting
# from the pretrained CIFAR-10 checkpoint. Needs ../shared/data (paths are relative to this file):
#   harvestnet-launch docs/examples/gtsrb-road-work.yaml
# D^0: every class from the bootstrap split, but only 2 road-work tracks; the test set: other tracks.
# Measured once (seed 0, 2 shared cores, 395 s): road-work F1 on the test tracks 0.704 (f^0) ->
# 0.889 (v6), accuracy over the 43 classes 0.774 -> 0.779; 220 frames cached of 18,000, 174 of
# them road work. One seed, no baselines: the comparison against random, non-adaptive, priority
# queue and oracle is harvestnet-bench's job.
pipeline: gtsrb

zenoh:
  mode: peer
  router: {embedded: true, listen: ["tcp/127.0.0.1:7448"]}

hosts: {local: {}}

rounds: {count: 6, frames_per_round: 3000, mode: lockstep, deadline_s: 900}

storage: {root: ../../harvestnet-run-gtsrb}   # beside the default run; ignored by git

stages:
  source:
    kind: frame_source
    params:
      seed: 0
      source:
        kind: folder
        root: ../../../shared/data/gtsrb/train
        targets: ["00025"]                      # quoted: YAML reads 00025 as the number 21
        prevalence: [0.01, 0.0, 0.03, 0.02, 0.005, 0.04]   # the paper's 30/0/90/60/15/120 of 3000
        split: stream
        fractions: {bootstrap: 0.3, test: 0.2, stream: 0.5}
    inputs:
      ready: [inference.ready, sampler.ready]
      progress: sampler.decisions
  inference:
    kind: inference
    inputs: {frames: source.frames, rounds: source.rounds, model: trainer.model}
  sampler:
    kind: sampler
    params: {policy: threshold, targets: [25], cache_size: 60}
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
      arch: resnet20
      weights: ../../../shared/data/weights/resnet20_cifar10.th
      targets: [25]
      bootstrap_per_class: 150
      bootstrap_target_tracks: 2
      test_per_class: 100
      epochs_bootstrap: 10
      epochs: 4
      fine_tune: 3                       # rounds: the last 3 ResNet blocks and the head
    inputs: {labelled: annotator.labelled, rounds: source.rounds}   # rounds: the deadline counts from their end
  tuner:
    kind: threshold_tuner
    params: {method: logistic, class_weight: balanced, targets: [25]}
    inputs: {model: trainer.model}
