# harvestnet-bench on ORL faces: one person (s7) is the target, found by the embedding distance to
# a few of their images (the tuner sends the references and fits ρ). Needs ../shared/data.
#   harvestnet-bench docs/examples/bench-orl.yaml
# 10 images per person: 2 go to D^0, 3 to the test set, 5 to the stream, which rounds replay.
name: orl-person
data:
  kind: folder
  root: ../../../shared/data/orl_faces
  split: stream
  fractions: {bootstrap: 0.2, test: 0.3, stream: 0.5}
  size: 32
targets: [s7]
score: distance
rounds: 4
frames_per_round: 100
prevalence: [0.05]                  # 5 of each round's 100 frames are the target person
cache_size: 10
seeds: [0, 1, 2]
arms: [harvestnet, random, non_adaptive, priority, oracle]
d0: {per_class: 2, target_tracks: 2}    # 2 images of everyone, the target's 2 are the references
test_per_class: 3
trainer: {arch: small_cnn, epochs_bootstrap: 30, epochs: 10, patience: 10}
tuner: {references: 2}
