import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harvestnet.adapt import ThresholdFit, adapt_threshold


def _imbalanced(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Confidences as a young model gives them: few targets with middling scores, many
    non-targets piled up near zero."""
    rng = np.random.default_rng(seed)
    pos = np.clip(rng.normal(0.6, 0.15, 30), 0, 1)
    neg = rng.beta(1, 8, 600)
    return np.r_[pos, neg], np.r_[np.ones(30, bool), np.zeros(600, bool)]


@pytest.mark.parametrize("method", ["logistic", "svm"])
def test_separable_scores_give_a_threshold_between_the_classes(method):
    rng = np.random.default_rng(1)
    neg, pos = rng.uniform(0.0, 0.3, 50), rng.uniform(0.7, 1.0, 50)
    fit = adapt_threshold(
        np.r_[neg, pos], np.r_[np.zeros(50, bool), np.ones(50, bool)], method=method
    )
    assert isinstance(fit, ThresholdFit)
    assert fit.fallback is None and fit.method == method
    assert neg.max() < fit.threshold < pos.min()
    assert (fit.n_pos, fit.n_neg) == (50, 50)
    assert fit.auc == pytest.approx(1.0)
    assert fit.coef > 0 and fit.threshold == pytest.approx(-fit.intercept / fit.coef)


@pytest.mark.parametrize("method", ["logistic", "svm"])
def test_balanced_weights_lower_the_threshold_on_imbalanced_data(method):
    scores, is_target = _imbalanced()
    balanced = adapt_threshold(scores, is_target, method=method, class_weight="balanced")
    unbalanced = adapt_threshold(scores, is_target, method=method, class_weight=None)
    assert balanced.fallback is None and unbalanced.fallback is None
    assert balanced.threshold < unbalanced.threshold - 0.05
    # The balanced boundary catches more of the rare targets.
    recall = lambda thr: np.mean(scores[is_target] > thr)  # noqa: E731
    assert recall(balanced.threshold) > recall(unbalanced.threshold)


def test_too_few_of_a_class_keeps_the_previous_threshold():
    only_negatives = adapt_threshold(np.array([0.1, 0.2, 0.3]), np.zeros(3, bool), previous=0.42)
    assert only_negatives.threshold == 0.42 and only_negatives.fallback
    assert only_negatives.auc is None and only_negatives.coef is None
    one_positive = adapt_threshold(
        np.array([0.1, 0.2, 0.9]), np.array([False, False, True]), previous=0.3
    )
    assert one_positive.threshold == 0.3 and "1 target" in one_positive.fallback
    assert one_positive.auc == pytest.approx(1.0)


def test_wrong_sign_keeps_the_previous_threshold():
    # Targets score lower than non-targets: no "cache above" boundary makes sense.
    fit = adapt_threshold(
        np.array([0.1, 0.2, 0.8, 0.9]), np.array([True, True, False, False]), previous=0.6
    )
    assert fit.threshold == 0.6 and fit.fallback and fit.coef < 0


def test_constant_scores_keep_the_previous_threshold():
    fit = adapt_threshold(np.full(6, 0.5), np.array([True, False] * 3), previous=0.7)
    assert fit.threshold == 0.7 and fit.fallback


def test_threshold_is_clipped_to_confidences():
    # All scores are low, but the boundary would still be placed in [0, 1].
    fit = adapt_threshold(
        np.array([0.0, 0.0, 0.0, 0.01, 0.02]), np.array([False, False, False, True, True])
    )
    assert 0.0 <= fit.threshold <= 1.0


def test_below_direction_for_embedding_distances():
    rng = np.random.default_rng(2)
    near, far = rng.uniform(0.5, 2.0, 40), rng.uniform(4.0, 9.0, 200)
    fit = adapt_threshold(
        np.r_[near, far], np.r_[np.ones(40, bool), np.zeros(200, bool)], direction="below"
    )
    assert fit.fallback is None and fit.coef < 0
    assert near.max() < fit.threshold < far.min()  # distances are not clipped to [0, 1]
    assert fit.auc == pytest.approx(1.0)
    # "above" on the same distances has its sign backwards.
    assert adapt_threshold(np.r_[near, far], np.r_[np.ones(40, bool), np.zeros(200, bool)]).fallback


def test_rejects_bad_arguments():
    scores, is_target = np.array([0.1, 0.9]), np.array([False, True])
    with pytest.raises(ValueError):
        adapt_threshold(scores, is_target, method="tree")
    with pytest.raises(ValueError):
        adapt_threshold(scores, is_target, direction="sideways")
    with pytest.raises(ValueError):
        adapt_threshold(scores, is_target[:1])


def test_loading_the_topology_does_not_import_the_fitting_code():
    # Every stage process and every bus tool validates the topology, which imports every stage kind
    # and source; only the tuner fits, the trainer and inference run models, and only ROS 2 sources
    # read messages, so the others must not pay for scikit-learn, torch or rosbags' typestore.
    topology = Path(__file__).resolve().parents[1] / "topology.yaml"
    heavy = "('sklearn', 'torch', 'rosbags')"
    code = (
        "import sys; import harvestnet.adapt, harvestnet.ros2; "
        f"assert not [m for m in sys.modules if m.startswith({heavy})]; "
        f"from harvestnet import topology; topology.load({str(topology)!r}); "
        f"print(' '.join(m for m in sys.modules if m.startswith({heavy})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
