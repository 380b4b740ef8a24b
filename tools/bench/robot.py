"""Robot-side costs, measured in one run: the sampler's decision per frame and inference frames/s.

    python -m harvestnet.tools.bench.robot [--frames N] [--threads T]

Not a test: it prints figures. Absolute times depend on the machine and its load; compare the
ratios printed in one run (e.g. batched vs batch 1), not figures across machines.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from harvestnet import perception, policies, scenario
from harvestnet.bus import schemas
from harvestnet.bus.codec import decode, encode
from harvestnet.images import decode_image, encode_image
from harvestnet.stages.notes import RestartNote
from harvestnet.stages.testing import make
from harvestnet.tools.bench.common import machine_line

CLASSES = len(scenario.CLASSES)
EMBEDDING = 64  # ResNet-20's
CACHE_SIZE = 60  # N_cache of the GTSRB bench


def best_of(repeats: int, fn) -> float:
    """Seconds of the fastest of `repeats` runs: the least disturbed by other work on the machine."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def sampler_costs(frames: int, repeats: int) -> list[tuple[str, float]]:
    rng = np.random.default_rng(0)
    conf = rng.dirichlet(np.ones(CLASSES), size=frames).astype(np.float32)
    emb = rng.normal(size=(frames, EMBEDDING)).astype(np.float32)
    refs = rng.normal(size=(5, EMBEDDING)).astype(np.float32)
    truth = rng.integers(0, CLASSES, size=frames)
    ids = [f"f{i}" for i in range(frames)]
    variants = [(rule, ()) for rule in policies.POLICIES] + [
        (rule, options) for rule, cls in policies.POLICIES.items() for options in cls.variants
    ]
    cases = [
        (rule, options, score, 0.5 if score != "distance" else 60.0)
        for rule, options in variants
        for score in (("confidence",) if policies.POLICIES[rule].uses_truth else policies.SCORES)
    ]
    # diverse's worst case: every frame passes θ, so every frame is weighed against the cache
    cases.append(("threshold", ("diverse",), "confidence", 0.0))
    rows = []
    for rule, options, score, threshold in cases:

        def run():
            p = policies.build(
                rule,
                score,
                [3],
                CACHE_SIZE,
                threshold,
                np.random.default_rng(0),
                references=refs,
                **policies.switched_on(options),
            )
            for i in range(frames):
                p.decide(ids[i], conf[i], emb[i], int(truth[i]))

        name = "+".join((rule, *options)) + f"/{score}" + (", all pass" if threshold == 0 else "")
        rows.append((name, best_of(repeats, run) / frames))
    return rows


def sampler_message_cost(frames: int, repeats: int) -> float:
    """The stage's per-frame work without the bus: decode a prediction, decide, encode the decision."""
    conf = np.random.default_rng(0).dirichlet(np.ones(CLASSES)).astype(np.float32)
    payload = encode(
        schemas.PREDICTION,
        robot="r",
        round=0,
        seq=1,
        frame_id="r-r0-000001",
        label=3,
        conf=conf.tobytes(),
        embedding=np.zeros(EMBEDDING, np.float32).tobytes(),
        model_version=1,
        truth=None,
    )

    def run():
        p = policies.build("threshold", "confidence", [3], 40, 0.5, np.random.default_rng(0))
        for _ in range(frames):
            msg = decode(payload, schemas.PREDICTION)
            c = p.decide(msg["frame_id"], np.frombuffer(msg["conf"], dtype=np.float32))
            encode(
                schemas.DECISION,
                robot=msg["robot"],
                sampler="s",
                round=msg["round"],
                seq=msg["seq"],
                frame_id=msg["frame_id"],
                cached=c.cached,
                score=c.score,
                threshold=0.5,
                params_version=1,
                model_version=1,
                policy="threshold",
                label=msg["label"],
                conf=msg["conf"],
                evicts=c.evicts,
            )

    return best_of(repeats, run) / frames


def inference_rates(
    arch: str, images: np.ndarray, encoded: list[bytes], batches: list[int], repeats: int
) -> list[tuple[str, float]]:
    model = perception.build(arch, num_classes=CLASSES).eval()
    rows = []
    for b in batches:

        def model_only():
            perception.predict(model, images, batch_size=b)

        rows.append((f"{arch} batch {b}", len(images) / best_of(repeats, model_only)))
    b = batches[-1]

    def with_decode():
        decoded = np.stack([decode_image(e, "png", images.shape[1:]) for e in encoded])
        perception.predict(model, decoded, batch_size=b)

    rows.append((f"{arch} batch {b} + PNG decode", len(images) / best_of(repeats, with_decode)))
    return rows


def restart_note_costs(frames: int, repeats: int) -> tuple[float, float]:
    """What a launched sampler adds to each decision by noting it (stages/sampler.py): the head
    rewritten per frame, and a record appended per cached frame. (per frame, extra per cached)."""
    folder = Path(tempfile.mkdtemp(prefix="harvestnet-note-"))
    # the decision as sent, noted beside what the policy takes back: the built-in scenario's 10 classes
    decision = make.decision(conf=np.full(10, 0.1, np.float32).tobytes())

    def noting(cached_every: int):
        note = RestartNote(folder / "sampler.round", "run-0123456789abcdef", head=(int, int))
        note.reset(0, 0)

        def run():
            for i in range(frames):
                if i % cached_every == 0:
                    note.append([(decision["frame_id"], 0.73, None), decision])
                note.head(0, i + 1)

        return note, run

    try:
        costs = []
        for cached_every in (frames + 1, 1):  # one cached frame; every frame cached
            note, run = noting(cached_every)
            costs.append(best_of(repeats, run) / frames)
            note.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return costs[0], costs[1] - costs[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harvestnet.tools.bench.robot", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--frames", type=int, default=20000, help="decisions per policy")
    ap.add_argument("--images", type=int, default=512, help="images per inference measurement")
    ap.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (the robot default is 1)"
    )
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# {machine_line()}, {args.threads} thread(s)")

    print(
        f"\n## sampler: decision cost per frame (in-process; N_cache {CACHE_SIZE}, "
        f"{EMBEDDING}-d embeddings)"
    )
    print(f"{'policy (rule+options/score)':40s} {'µs/frame':>9s} {'decisions/s':>12s}")
    costs = dict(sampler_costs(args.frames, args.repeats))
    for name, cost in costs.items():
        print(f"{name:40s} {cost * 1e6:9.2f} {1 / cost:12,.0f}")
    worst = costs["threshold+diverse/confidence, all pass"]
    print(
        f"diverse, every frame passing: {worst * 1e6:.1f} µs a frame (goal ≤ 20), "
        f"{worst / costs['threshold/confidence']:.1f}x plain threshold's"
    )
    cost = sampler_message_cost(args.frames, args.repeats)
    print(f"{'stage work: decode+decide+encode':40s} {cost * 1e6:9.2f} {1 / cost:12,.0f}")
    per_frame, per_cached = restart_note_costs(args.frames, args.repeats)
    print(
        f"{'+ its restart note':40s} {per_frame * 1e6:9.2f}   (+{per_cached * 1e6:.2f} µs per "
        "cached frame)"
    )

    print("\n## inference: frames/s, model alone on decoded 32x32 frames")
    cfg = scenario.ScenarioConfig(frames_per_round=args.images)
    images = np.stack([img for img, _ in scenario.round_stream(cfg, 0)])
    encoded = [encode_image(img, "png") for img in images]
    rows = []
    for arch in perception.ARCHITECTURES:
        rows += inference_rates(arch, images, encoded, [1, 8, 32], args.repeats)
    base = {name.split(" batch")[0]: fps for name, fps in rows if name.endswith("batch 1")}
    print(f"{'model, batch':32s} {'frames/s':>9s} {'x batch 1':>10s}")
    for name, fps in rows:
        print(f"{name:32s} {fps:9,.0f} {fps / base[name.split(' batch')[0]]:10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
