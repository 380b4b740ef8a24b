"""The robot side on real data from ../shared (skipped where it is absent): ORL faces with the
embedding-distance policy, and a GTSRB "road work" replay through the whole pipeline with the
pretrained ResNet-20 as backbone."""

import json

import numpy as np
import pytest
import torch
from conftest import ROOT, SHARED, launch

from harvestnet import adapt, perception, policies
from harvestnet.sources.tree import ImageTree, load_arrays
from harvestnet.storage import layout
from harvestnet.storage.round_cache import read_round_cache

DATA = SHARED / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is absent")


@needs_data
def test_orl_embedding_distance_finds_a_person_the_model_never_saw():
    """A face model trained on 30 people; the target is one of the other 10, known to the robot only
    by 3 reference images (their embeddings, as the tuner sends them). For every one of the 10:
    the priority queue by distance and the distance threshold ρ (fitted by AdaptThresh on what the
    cloud holds: the references and its images of the known people) must cache mostly that person."""
    torch.set_num_threads(2)
    tree = ImageTree(DATA / "orl_faces")
    images, labels = load_arrays(tree.entries, 32)
    by_person = {c: np.flatnonzero(labels == c) for c in range(len(tree.classes))}
    seen, unseen = list(range(30)), list(range(30, 40))
    torch.manual_seed(0)
    model = perception.build("small_cnn", len(tree.classes))
    train = np.concatenate([by_person[c] for c in seen])
    perception.train(model, images[train], labels[train], epochs=20, seed=0)
    _, conf, emb = perception.predict(model, images)

    def round_of(target):
        """References: the person's first 3 images; the stream: the other 7 among 63 others."""
        refs = emb[by_person[target][:3]]
        others = [i for c in unseen if c != target for i in by_person[c]]
        stream = np.random.default_rng(target).permutation(
            np.concatenate([by_person[target][3:], others[:63]])
        )
        return refs, stream

    pq_precision, thr_precision, thr_recall = [], [], []
    for target in unseen:
        refs, stream = round_of(target)
        # ρ as the cloud can fit it: the references' distances to each other (leave one out) are
        # the targets, the dataset's images of the 30 known people the rest
        loo = [
            policies.median_sq_distance(refs[k], np.delete(refs, k, axis=0))
            for k in range(len(refs))
        ]
        negatives = policies.median_sq_distances(emb[train], refs)
        rho = adapt.adapt_threshold(
            np.concatenate([loo, negatives]),
            np.arange(len(loo) + len(negatives)) < len(loo),
            direction="below",
        ).threshold
        for rule, out in (("priority", pq_precision), ("threshold", thr_precision)):
            p = policies.build(
                rule, "distance", [target], 7, rho, np.random.default_rng(0), references=refs
            )
            cache = set()
            for i in stream:
                choice = p.decide(str(i), conf[i], emb[i])
                if choice.cached:
                    cache.add(int(i))
                cache.discard(int(choice.evicts) if choice.evicts else None)
            hits = sum(labels[i] == target for i in cache)
            out.append(hits / max(len(cache), 1))
            if rule == "threshold":
                thr_recall.append(hits / 7)
    # 7 targets in 70 frames: a random cache of 7 holds 10 % targets. Measured (small CNN, seed 0):
    # priority 0.77; threshold precision 0.49, recall 0.49 (ρ from 3 references alone is loose; the
    # pipeline's tuner refits it each round on the targets harvested so far).
    assert np.mean(pq_precision) > 0.6, pq_precision
    assert np.mean(thr_precision) > 0.3 and np.mean(thr_recall) > 0.3, (thr_precision, thr_recall)


GTSRB_CLASSES = (
    "00001",
    "00011",
    "00014",
    "00018",
    "00025",
    "00038",
)  # 00025: road work, the target
ROAD_WORK = GTSRB_CLASSES.index("00025")


def gtsrb_topology(tmp_path, endpoint: str):
    """The default topology on a six-class GTSRB tree (links into ../shared), ResNet-20 pretrained."""
    tree = tmp_path / "gtsrb"
    for name in GTSRB_CLASSES:
        (tree / name).mkdir(parents=True)
        for f in (DATA / "gtsrb" / "train" / name).glob("*.ppm"):
            (tree / name / f.name).symlink_to(f)
    text = (ROOT / "topology.yaml").read_text()
    text = text.replace(
        "params: {source: {kind: builtin}, seed: 0, encoding: png}",
        "params: {seed: 0, encoding: png, source: {kind: folder, root: gtsrb, targets: ['00025'], "
        "prevalence: [0.1, 0.15], split: stream, fractions: {bootstrap: 0.3, test: 0.2, stream: 0.5}}}",
    )
    text = text.replace(
        "params: {policy: threshold, targets: [3], cache_size: 40, threshold: 0.5}",
        f"params: {{policy: threshold, targets: [{ROAD_WORK}], cache_size: 30, threshold: 0.5}}",
    )
    text = text.replace(
        "params: {arch: small_cnn, targets: [3], fine_tune: all}",
        f"params: {{arch: resnet20, weights: {DATA / 'weights' / 'resnet20_cifar10.th'}, "
        f"targets: [{ROAD_WORK}], fine_tune: all, bootstrap_per_class: 60, bootstrap_target_tracks: 2, "
        "test_per_class: 90, epochs_bootstrap: 6, epochs: 4}",
    )
    text = text.replace(
        "params: {method: logistic, class_weight: balanced, targets: [3]}",
        f"params: {{method: logistic, class_weight: balanced, targets: [{ROAD_WORK}]}}",
    )
    path = tmp_path / "gtsrb.yaml"
    path.write_text(text)
    return path, [
        f"storage.root={tmp_path / 'run'}",
        f"zenoh.router.listen=[{endpoint}]",
        "rounds.count=2",
        "rounds.frames_per_round=300",
    ]


@needs_data
@pytest.mark.integration
def test_gtsrb_road_work_replay_through_the_pipeline_with_pretrained_resnet20(
    tmp_path, router_endpoint
):
    path, overrides = gtsrb_topology(tmp_path, router_endpoint)
    run = launch(str(path), *sum((["--set", o] for o in overrides), []), timeout=600)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    assert "backbone from resnet20_cifar10.th" in out  # the pretrained weights were used
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    rows = [report["rows"][str(r)] for r in (-1, 0, 1)]
    # The harvest: road work is 10-15 % of the stream; the caches must hold far more than that.
    cached = sum(r["caches"]["sampler"]["items"] for r in rows[1:])
    targets = sum(r["caches"]["sampler"]["targets"] for r in rows[1:])
    items = [
        it
        for r in range(2)
        for it in read_round_cache(
            layout.round_cache_path(layout.cache_dir(tmp_path / "run", "local"), "sampler", r)
        )
    ]
    assert len(items) == cached and sum(it.truth == ROAD_WORK for it in items) == targets
    assert targets / cached > 0.3, (targets, cached)
    # and the model trained on them finds road work on held-out tracks better than f^0 did
    # (measured: target F1 0.56 -> 0.64, accuracy 0.76 -> 0.88)
    assert rows[-1]["metrics"]["target_f1"] > rows[0]["metrics"]["target_f1"], [
        r["metrics"] for r in rows
    ]
