"""The robot side on real data from ../shared (skipped where it is absent): ORL faces with the
embedding-distance policy, and a GTSRB "road work" replay through the whole pipeline with the
pretrained ResNet-20 as backbone."""
import json

import numpy as np
import pytest
import torch

from conftest import ROOT, SHARED, launch
from harvestnet import adapt, perception, policies, sources, topology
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
    tree = sources.ImageTree(DATA / "orl_faces")
    images, labels = sources.load_arrays(tree.entries, 32)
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
        stream = np.random.default_rng(target).permutation(np.concatenate([by_person[target][3:], others[:63]]))
        return refs, stream

    pq_precision, thr_precision, thr_recall = [], [], []
    for target in unseen:
        refs, stream = round_of(target)
        # ρ as the cloud can fit it: the references' distances to each other (leave one out) are
        # the targets, the dataset's images of the 30 known people the rest
        loo = [policies.median_sq_distance(refs[k], np.delete(refs, k, axis=0)) for k in range(len(refs))]
        negatives = policies.median_sq_distances(emb[train], refs)
        rho = adapt.adapt_threshold(np.concatenate([loo, negatives]), np.arange(len(loo) + len(negatives)) < len(loo),
                                    direction="below").threshold
        for rule, out in (("priority", pq_precision), ("threshold", thr_precision)):
            p = policies.RoundPolicy(rule, "distance", [target], 7, rho, np.random.default_rng(0), references=refs)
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
