# The default pipeline on two hosts, robot-1 and cloud, with every Zenoh link over mutual TLS and
# the router's access control: a host may write only under its own keys, so only the cloud can
# publish models (trainer.model) and parameters (tuner.params). Make the certificates first;
# relative paths are taken from this file's folder:
#   docs/examples/make-certs.sh docs/examples/certs
#   harvestnet-launch docs/examples/secure.yaml
# On two machines: the same file on both (each holding ca.pem and its own certificate and key),
# the router's host runs `--host cloud`, the robot `--host robot-1` with the router's name in
# zenoh.router.listen resolving to the router's address.
pipeline: secure

zenoh:
  mode: client                    # every link goes through the router, where the access control is applied
  config:                         # every session: trust only our CA, and present a certificate
    transport/link/tls/root_ca_certificate: certs/ca.pem
    transport/link/tls/enable_mtls: true
  router:
    embedded: true
    listen: ["tls/localhost:7447"]     # the name the router's certificate is made out to
    config:
      transport/link/tls/listen_certificate: certs/router.pem
      transport/link/tls/listen_private_key: certs/router.key
      access_control:
        enabled: true
        default_permission: deny       # a certificate of our CA that no policy names can do nothing
        rules:
          - id: write-robot-1          # anything, under robot-1's own keys
            permission: allow
            flows: [ingress]
            messages: [put, delete, declare_subscriber, query, declare_queryable, reply,
                       liveliness_token, declare_liveliness_subscriber, liveliness_query]
            key_exprs: ["harvestnet/secure/robot-1/**"]
          - id: write-cloud
            permission: allow
            flows: [ingress]
            messages: [put, delete, declare_subscriber, query, declare_queryable, reply,
                       liveliness_token, declare_liveliness_subscriber, liveliness_query]
            key_exprs: ["harvestnet/secure/cloud/**"]
          - id: read-pipeline          # subscribe to and ask for (late joiners, liveliness) any key
            permission: allow
            flows: [ingress]
            messages: [declare_subscriber, query, declare_liveliness_subscriber, liveliness_query]
            key_exprs: ["harvestnet/secure/**"]
          - id: deliver-pipeline       # what the router forwards to a host
            permission: allow
            flows: [egress]
            messages: [put, delete, declare_subscriber, query, declare_queryable, reply,
                       liveliness_token, declare_liveliness_subscriber, liveliness_query]
            key_exprs: ["harvestnet/secure/**"]
        subjects:
          - {id: robot-1, cert_common_names: [robot-1]}   # the CN of certs/robot-1.pem
          - {id: cloud, cert_common_names: [cloud]}
        policies:
          - {subjects: [robot-1], rules: [write-robot-1, read-pipeline, deliver-pipeline]}
          - {subjects: [cloud], rules: [write-cloud, read-pipeline, deliver-pipeline]}

hosts:
  robot-1:
    config:                       # its own identity; the router's access control keys on the CN
      transport/link/tls/connect_certificate: certs/robot-1.pem
      transport/link/tls/connect_private_key: certs/robot-1.key
  cloud:
    config:
      transport/link/tls/connect_certificate: certs/cloud.pem
      transport/link/tls/connect_private_key: certs/cloud.key

rounds: {count: 6, frames_per_round: 1500, mode: lockstep, deadline_s: 600}

storage: {root: ../../harvestnet-run-secure}   # beside the default run; ignored by git

stages:
  # ---- robot-1 ----
  source:
    kind: frame_source
    host: robot-1
    params: {source: {kind: builtin}, seed: 0, encoding: png}
    inputs: {ready: [inference.ready, sampler.ready], progress: sampler.decisions}
  inference:
    kind: inference
    host: robot-1
    inputs: {frames: source.frames, rounds: source.rounds, model: trainer.model}
  sampler:
    kind: sampler
    host: robot-1
    params: {policy: threshold, targets: [3], cache_size: 40, threshold: 0.5}
    inputs: {predictions: inference.predictions, rounds: inference.rounds, params: tuner.params}
  cache:
    kind: cache_writer
    host: robot-1
    inputs: {frames: source.frames, decisions: sampler.decisions, rounds: sampler.rounds}
  uploader:
    kind: uploader
    host: robot-1
    inputs: {caches: cache.closed, acks: annotator.acks}
  # ---- cloud ----
  annotator:
    kind: annotator
    host: cloud
    params: {mode: ground_truth}
    inputs: {manifests: uploader.manifests, items: uploader.items}
  trainer:
    kind: trainer
    host: cloud
    params: {arch: small_cnn, targets: [3], fine_tune: all}
    inputs: {labelled: annotator.labelled, rounds: source.rounds}   # rounds: the deadline counts from their end
  tuner:
    kind: threshold_tuner
    host: cloud
    inputs: {model: trainer.model}
    params: {method: logistic, class_weight: balanced, targets: [3]}
