# HarvestNet on a ROS 2 robot that runs rmw_zenoh (docs/ros2.md): the frames are the robot's live
# camera topic, heard on the robot's own router (rmw_zenohd, tcp/localhost:7447), which our stages
# use too; the harvest is labelled by a person on the web page, and D^0 and the test set are
# labelled dashcam clips (../shared/data; paths are relative to this file).
#   harvestnet-launch docs/examples/ros2-robot.yaml
#   harvestnet-tap ros2 --topology docs/examples/ros2-robot.yaml      # θ and decisions for ros2 topic echo
# For a recorded drive instead, replace the source with
#   {kind: rosbag, path: <bag folder>, topic: /front_camera/image_raw/compressed, size: null}
# and set the frame source's `fps: native`.
pipeline: robot

zenoh:
  mode: client                              # through rmw_zenohd only, no direct links to ROS nodes
  router: {embedded: false}
  connect: ["tcp/localhost:7447"]

hosts: {local: {}}

rounds: {count: 6, frames_per_round: 500, mode: lockstep, deadline_s: 3600}  # time to label

storage: {root: ../../harvestnet-run-robot}

stages:
  source:
    kind: frame_source
    params:
      encoding: jpeg
      source:
        kind: ros2
        topic: /front_camera/image_raw/compressed
        domain_id: 0                        # the robot's ROS_DOMAIN_ID
        size: null                          # native size on the bus; the model sees 32x32
        every_n: 5                          # 5 of a 25 fps camera's frames a second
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
    params: {mode: web}                     # a bag or a live topic carries no truth
    inputs: {manifests: uploader.manifests, items: uploader.items}
  trainer:
    kind: trainer
    params:
      targets: [1]
      bootstrap_dir: ../../../shared/data/dashcam/training
      test_dir: ../../../shared/data/dashcam/testing
      bootstrap_per_class: 150
      test_per_class: 150
      clip_every_n: 2
    inputs: {labelled: annotator.labelled, rounds: source.rounds}   # rounds: the deadline counts from their end
  tuner:
    kind: threshold_tuner
    params: {method: logistic, class_weight: balanced, targets: [1]}
    inputs: {model: trainer.model}
