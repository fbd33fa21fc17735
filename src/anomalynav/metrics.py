"""Detection metrics with traversable terrain as the positive class (as in the paper).

Scores follow the package convention: higher = more anomalous. scikit-learn computes the
ROC; TPR@5%FPR is interpolated on it (share of traversable samples accepted when 5 % of
untraversable ones are accepted). Figures of these metrics are in ``anomalynav.viz.figures``.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve

FPR_TARGET = 0.05


def _labels_and_scores(pos_scores: np.ndarray, neg_scores: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Stack scores with labels 1 = traversable; negate so larger means 'more traversable'."""
    pos = np.asarray(pos_scores, dtype=np.float64).ravel()
    neg = np.asarray(neg_scores, dtype=np.float64).ravel()
    if pos.size == 0 or neg.size == 0:
        raise ValueError("need at least one traversable and one untraversable score")
    if not (np.isfinite(pos).all() and np.isfinite(neg).all()):
        raise ValueError("scores contain NaN or infinite values")
    y = np.concatenate([np.ones(pos.size), np.zeros(neg.size)])
    return y, -np.concatenate([pos, neg])


def roc(pos_scores: np.ndarray, neg_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROC curve (fpr, tpr) of traversable-vs-untraversable from anomaly scores.

    Scores: any-shape float arrays (flattened), higher = more anomalous; returns two 1-D
    float64 arrays of the ROC vertices, from (0, 0) to (1, 1).
    """
    y, s = _labels_and_scores(pos_scores, neg_scores)
    fpr, tpr, _ = roc_curve(y, s, drop_intermediate=False)
    return fpr, tpr


def tpr_at_fpr(pos_scores: np.ndarray, neg_scores: np.ndarray,
               fpr_target: float = FPR_TARGET) -> float:
    """TPR at the given FPR, linearly interpolated between ROC vertices."""
    fpr, tpr = roc(pos_scores, neg_scores)
    return float(np.interp(fpr_target, fpr, tpr))


def evaluate_scores(pos_scores: np.ndarray, neg_scores: np.ndarray) -> dict[str, float | int]:
    """AUROC and TPR@5%FPR of anomaly scores for traversable (pos) and untraversable (neg)."""
    y, s = _labels_and_scores(pos_scores, neg_scores)
    return {
        "auroc": float(roc_auc_score(y, s)),
        "tpr_at_5fpr": tpr_at_fpr(pos_scores, neg_scores),
        "n_pos": int(np.size(pos_scores)),
        "n_neg": int(np.size(neg_scores)),
    }
