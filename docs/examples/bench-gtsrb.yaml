# harvestnet-bench on GTSRB "road work" (class folder 00025), the issue's protocol: ResNet-20 from
# the pretrained CIFAR-10 checkpoint, split by track, 6 days x 3,000 frames with the paper's
# 30/0/90/60/15/120 road-work frames, N_cache 60. Needs ../shared/data (paths: from this file).
#   harvestnet-bench docs/examples/bench-gtsrb.yaml
name: gtsrb-road-work
data:
  kind: folder
  root: ../../../shared/data/gtsrb/train
  split: stream                                   # the tracks rounds replay ...
  fractions: {bootstrap: 0.3, test: 0.2, stream: 0.5}   # ... never those of D^0 or the test set
targets: ["00025"]                                # quoted: YAML reads 00025 as the number 21
rounds: 6
frames_per_round: 3000
prevalence: [0.01, 0.0, 0.03, 0.02, 0.005, 0.04]
cache_size: 60
seeds: [0, 1, 2]
retrain_seeds: 3                                  # each final model trained 3 more times: the retraining noise
arms: [harvestnet, harvestnet_fill, harvestnet_diverse, harvestnet_explore, harvestnet_diverse_explore, random, non_adaptive, priority, oracle, no_harvest, everything]
d0: {per_class: 150, target_tracks: 2}            # every class, but only 2 road-work tracks
test_per_class: 100
trainer:
  arch: resnet20
  weights: ../../../shared/data/weights/resnet20_cifar10.th
  epochs_bootstrap: 10                            # f^0: fine-tune the whole backbone on D^0 first
  epochs: 4
  fine_tune: 3                                    # rounds: the last 3 ResNet blocks and the head
