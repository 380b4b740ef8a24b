"""AdaptThresh (paper eq. 3): re-fit the sampler's threshold from labelled scores.

A one-dimensional linear classifier (logistic regression or a linear SVM) separates the scores
of target images from those of the rest; the threshold is the score where its decision function
is zero. Scores are softmax confidences of the target class (cache when above the threshold) or
embedding distances to the target images (cache when below).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

METHODS = ("logistic", "svm")
DIRECTIONS = ("above", "below")


@dataclass(frozen=True)
class ThresholdFit:
    threshold: float
    method: str
    auc: float | None  # how well the scores separate the classes at all, threshold aside
    n_pos: int
    n_neg: int
    coef: float | None  # decision function = coef * score + intercept, in score units
    intercept: float | None
    fallback: str | None  # why `previous` was kept, or None when the fit set the threshold


def adapt_threshold(
    scores: np.ndarray,
    is_target: np.ndarray,
    *,
    method: str = "logistic",
    class_weight: str | None = "balanced",
    direction: str = "above",
    previous: float = 0.5,
) -> ThresholdFit:
    """Fit the threshold between target and non-target scores. class_weight="balanced" matters:
    targets are rare, and an unweighted fit pushes the boundary up into the targets' scores."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    if direction not in DIRECTIONS:
        raise ValueError(f"unknown direction {direction!r}; expected one of {DIRECTIONS}")
    if class_weight not in ("balanced", None):
        raise ValueError(f"class_weight must be 'balanced' or None, got {class_weight!r}")
    scores = np.asarray(scores, dtype=np.float64)
    is_target = np.asarray(is_target, dtype=bool)
    if scores.ndim != 1 or scores.shape != is_target.shape:
        raise ValueError(
            f"scores and is_target must be 1-D of one length, got {scores.shape} and {is_target.shape}"
        )
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite")
    # Imported here, not at module level: every stage process imports this module through
    # topology validation (the tuner's kind), and only the tuner fits.
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.svm import LinearSVC

    n_pos, n_neg = int(is_target.sum()), int((~is_target).sum())
    auc = None
    if n_pos and n_neg:
        auc = float(roc_auc_score(is_target, scores if direction == "above" else -scores))

    def keep(
        reason: str, coef: float | None = None, intercept: float | None = None
    ) -> ThresholdFit:
        return ThresholdFit(float(previous), method, auc, n_pos, n_neg, coef, intercept, reason)

    if n_pos < 2 or n_neg < 2:
        return keep(f"too few examples to fit: {n_pos} target, {n_neg} non-target (need 2 of each)")
    mean, std = float(scores.mean()), float(scores.std())
    if std == 0:
        return keep("all scores are equal")
    # Fit on standardised scores, so the regulariser acts alike whatever the scores' scale.
    z = ((scores - mean) / std).reshape(-1, 1)
    if method == "logistic":
        clf = LogisticRegression(class_weight=class_weight)
    else:
        clf = LinearSVC(class_weight=class_weight)
    clf.fit(z, is_target)
    coef = float(clf.coef_[0, 0]) / std
    intercept = float(clf.intercept_[0]) - coef * mean
    expected_sign = 1.0 if direction == "above" else -1.0
    if coef * expected_sign * std <= 1e-6:
        side = "higher" if direction == "above" else "lower"
        return keep(f"fit does not put targets at {side} scores (coef {coef:.3g})", coef, intercept)
    threshold = -intercept / coef
    threshold = float(np.clip(threshold, 0.0, 1.0)) if direction == "above" else max(0.0, threshold)
    return ThresholdFit(threshold, method, auc, n_pos, n_neg, coef, intercept, None)
