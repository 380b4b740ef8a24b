# harvestnet-bench on ORL faces: one person (s7) is the target, found by the embedding distance to
# a few of their images (the tuner sends the references and fits ρ). Needs ../shared/data.
#   harvestnet-bench docs/examples/bench-orl.yaml
# 10 images per person: 4 go to D^0 (but only 2 of the target's), 3 to the test set, 3 to the
# stream, which rounds replay.
name: orl-person
data:
  kind: folder
  root: ../../../shared/data/orl_faces
  split: stream
  fractions: {bootstrap: 0.4, test: 0.3, stream: 0.3}
  size: 32
targets: [s7]
score: distance
rounds: 4
frames_per_round: 100
prevalence: [0.05]                  # 5 of each round's 100 frames are the target person
cache_size: 10
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]      # 10 images a person: one seed reads a test image or two, so many seeds
retrain_seeds: 3                    # each final model trained 3 more times: the retraining noise
arms: [harvestnet, harvestnet_fill, harvestnet_diverse, harvestnet_explore, harvestnet_diverse_explore, random, non_adaptive, priority, oracle, no_harvest, everything]
d0: {per_class: 4, target_tracks: 2}    # the target's 2 images are the references
test_per_class: 3
trainer: {arch: small_cnn, epochs_bootstrap: 30, epochs: 10, patience: 10}
tuner: {references: 2}
