"""harvestnet-bench and the performance scripts.

harvestnet-bench (docs/bench.md), every sampler arm through the real pipeline, round by round:
    cli       the command: runs each (seed, arm), taps its bus, collects its numbers
    spec      a bench spec and the topology each (seed, arm) of it runs
    report    the tables, ratios, plots and results.json of the runs
    retrain   the retraining noise of a run's final model

The performance scripts (docs/benchmarks.md), each `python -m harvestnet.tools.bench.<name>`:
    robot     sampler decision cost and inference frames/s, in-process
    bus       one bus hop, harvestnet's layer vs raw Zenoh; a stage's latency
    pipeline  the robot pipeline's frames/s vs the model alone
    feedback  a new θ or model published -> its first use
    growth    cost vs frames per round; N robots sharing one cloud
    memory    resident memory per stage vs the import floor

common: what they all share (the header line, free ports, topology files, stage processes, /proc).
"""
