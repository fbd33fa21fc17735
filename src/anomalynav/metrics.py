"""Detection metrics with traversable terrain as the positive class (as in the paper).

Scores follow the package convention: higher = more anomalous. scikit-learn computes the
ROC; TPR@5%FPR is interpolated on it (share of traversable samples accepted when 5 % of
untraversable ones are accepted).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve

from anomalynav.atomic import atomic_file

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
    """ROC curve (fpr, tpr) of traversable-vs-untraversable from anomaly scores."""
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


def plot_roc(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
             title: str = "ROC (traversable = positive)") -> Path:
    """Write a PNG with one ROC curve per entry ``name -> (pos_scores, neg_scores)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    for name, (pos, neg) in curves.items():
        fpr, tpr = roc(pos, neg)
        m = evaluate_scores(pos, neg)
        ax.plot(fpr, tpr, label=f"{name} (AUROC {m['auroc']:.3f})")
    ax.axvline(FPR_TARGET, color="grey", linestyle="--", linewidth=1, label="5 % FPR")
    ax.plot([0, 1], [0, 1], color="lightgrey", linewidth=0.8)
    ax.set(xlim=(0, 1), ylim=(0, 1.01), xlabel="false positive rate (untraversable accepted)",
           ylabel="true positive rate (traversable accepted)", title=title)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    path = Path(path)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
