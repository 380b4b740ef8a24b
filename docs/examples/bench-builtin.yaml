# harvestnet-bench on the built-in scenario: runs on a fresh machine, nothing to download.
#   harvestnet-bench docs/examples/bench-builtin.yaml
# Every arm runs the default pipeline (small CNN, lockstep rounds) on the same stream per seed.
name: builtin
data: {kind: builtin}
targets: [road_work]
rounds: 6
frames_per_round: 1500
cache_size: 40
seeds: [0, 1, 2]
arms: [harvestnet, harvestnet_fill, harvestnet_diverse, harvestnet_explore, harvestnet_diverse_explore, random, non_adaptive, priority, oracle, no_harvest, everything]
d0: {per_class: 120, targets: 12}
trainer: {arch: small_cnn, fine_tune: all}
