# Three robots and one cloud, written once: every `{robot}` stage and host is one per robot
# (harvestnet/fleet.py). Here all on one machine: `harvestnet-launch docs/examples/fleet.yaml`.
# On separate machines each runs `harvestnet-launch fleet.yaml --host NAME`: give the router's
# listen endpoint an address the robots reach (docs/fleet.md).
pipeline: fleet

robots: [robot-1, robot-2, robot-3]

zenoh:
  mode: peer
  router:
    embedded: true
    host: cloud                   # the cloud's launcher runs the router; the robots connect to it
    listen: ["tcp/127.0.0.1:7448"]

hosts:
  "{robot}": {}                   # peers: a robot's stages link to each other on its loopback, so a
                                  # lost cloud link never cuts them apart; the cloud through the router
  cloud: {mode: client}           # every cloud stage a client of the router it runs: the router
                                  # relays between clients and peers (never between two peers)

rounds:
  count: 4
  frames_per_round: 1000
  mode: lockstep
  deadline_s: 300                 # a robot silent this long is left out of the round (logged)

storage:
  root: ./fleet-run

stages:
  # ---- each robot ----
  source-{robot}:
    kind: frame_source
    host: "{robot}"
    params: {source: {kind: builtin}, seed: "{robot_index}", encoding: png}   # its own stream
    inputs:
      ready: ["inference-{robot}.ready", "sampler-{robot}.ready"]   # quoted: YAML's [..] and {..} need it
      progress: sampler-{robot}.decisions
  inference-{robot}:
    kind: inference
    host: "{robot}"
    inputs:
      frames: source-{robot}.frames
      rounds: source-{robot}.rounds
      model: trainer.model
  sampler-{robot}:
    kind: sampler
    host: "{robot}"
    params: {policy: threshold, targets: [3], cache_size: 20, threshold: 0.5}
    inputs:
      predictions: inference-{robot}.predictions
      rounds: inference-{robot}.rounds
      params: tuner.params                         # one θ for the fleet (see tuner below)
  cache-{robot}:
    kind: cache_writer
    host: "{robot}"
    inputs:
      frames: source-{robot}.frames
      decisions: sampler-{robot}.decisions
      rounds: sampler-{robot}.rounds
  uploader-{robot}:
    kind: uploader
    host: "{robot}"
    inputs:
      caches: cache-{robot}.closed
      acks: annotator.acks
  # ---- the cloud, serving every robot ----
  annotator:
    kind: annotator
    host: cloud
    params: {mode: ground_truth}
    inputs:                                        # every robot's uploader
      manifests: uploader-{robot}.manifests
      items: uploader-{robot}.items
  trainer:
    kind: trainer
    host: cloud
    params: {arch: small_cnn, targets: [3], fine_tune: all}
    inputs: {labelled: annotator.labelled, rounds: "source-{robot}.rounds"}   # every robot's
  tuner:
    kind: threshold_tuner
    host: cloud
    params: {method: logistic, class_weight: balanced, targets: [3]}
    inputs: {model: trainer.model}
  # A θ per robot instead: a tuner per robot fitted on that robot's harvest (and D^0), e.g.
  #   tuner-{robot}:
  #     kind: threshold_tuner
  #     host: cloud
  #     params: {method: logistic, class_weight: balanced, targets: [3], robots: ["{robot}"]}
  #     inputs: {model: trainer.model}
  # and each sampler's `params: tuner-{robot}.params`.
