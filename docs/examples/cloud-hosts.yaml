# The cloud spread over hosts of its own, with no shared files: two labelling machines (a person
# at each page), a GPU machine for training, one for tuning; the robot on its own. They share the
# cloud's database, a PostgreSQL server (storage.database), and the bus, a Zenoh router on
# labels-1. Each machine runs `harvestnet-launch cloud-hosts.yaml --host NAME` (docs/fleet.md):
#
#   labels-1$ harvestnet-launch cloud-hosts.yaml --host labels-1    # first: it runs the router
#   labels-2$ harvestnet-launch cloud-hosts.yaml --host labels-2
#   gpu$      harvestnet-launch cloud-hosts.yaml --host gpu
#   tuning$   harvestnet-launch cloud-hosts.yaml --host tuning
#   robot$    harvestnet-launch cloud-hosts.yaml --host robot
#
# Replace 10.0.0.1 with labels-1's address, and the database URL with your server's (no password
# in it: libpq reads ~/.pgpass or PGPASSWORD). tests/test_cloud_hosts.py runs this file in network
# namespaces.
pipeline: cloud

zenoh:
  mode: peer
  router:
    embedded: true
    host: labels-1                # its launcher runs the router; every other host connects to it
    listen: ["tcp/10.0.0.1:7447"]

hosts:
  robot: {}                       # peers on the robot's loopback
  labels-1: {mode: client}        # the cloud's hosts: clients of the router
  labels-2: {mode: client}
  gpu: {mode: client}
  tuning: {mode: client}

rounds:
  count: 4
  frames_per_round: 1500
  mode: lockstep
  deadline_s: 600

storage:
  root: ./harvestnet-run          # each host's own: caches on the robot, logs everywhere
  database: postgresql://harvestnet@10.0.0.1:5432/harvestnet   # the dataset, models and θ

stages:
  # ---- the robot ----
  source:
    kind: frame_source
    host: robot
    params: {source: {kind: builtin}, seed: 0, encoding: png}
    inputs: {ready: [inference.ready, sampler.ready], progress: sampler.decisions}
  inference:
    kind: inference
    host: robot
    inputs: {frames: source.frames, rounds: source.rounds, model: trainer.model}
  sampler:
    kind: sampler
    host: robot
    params: {policy: threshold, targets: [3], cache_size: 40, threshold: 0.5}
    inputs: {predictions: inference.predictions, rounds: inference.rounds, params: tuner.params}
  cache:
    kind: cache_writer
    host: robot
    inputs: {frames: source.frames, decisions: sampler.decisions, rounds: sampler.rounds}
  uploader:
    kind: uploader
    host: robot
    inputs: {caches: cache.closed, acks: [annotator-1.acks, annotator-2.acks]}
  # ---- the cloud ----
  annotator-1:                    # a person at this page; each item waits on one page at a time
    kind: annotator
    host: labels-1
    params: {mode: web}           # its URL, with its token: <storage>/cloud/annotator-1.url
    inputs: {manifests: uploader.manifests, items: uploader.items}
  annotator-2:
    kind: annotator
    host: labels-2
    params: {mode: web}
    inputs: {manifests: uploader.manifests, items: uploader.items}
  trainer:
    kind: trainer
    host: gpu
    params: {arch: small_cnn, targets: [3], fine_tune: all, device: auto}
    inputs: {labelled: [annotator-1.labelled, annotator-2.labelled], rounds: source.rounds}
  tuner:
    kind: threshold_tuner
    host: tuning
    params: {method: logistic, class_weight: balanced, targets: [3]}
    inputs: {model: trainer.model}
