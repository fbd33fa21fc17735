"""Detection metrics with traversable terrain as the positive class (as in the paper).

Scores follow the package convention: higher = more anomalous. scikit-learn computes the
ROC; TPR@5%FPR is interpolated on it (share of traversable samples accepted when 5 % of
untraversable ones are accepted). AUROC ranks and hides where the model's own threshold
acts, so ``threshold_rates`` gives the two error rates at it (a threshold learned in sun can
reject most ground in rain while the ranking holds); ``evaluate_by_depth`` splits both by
centre depth, so that negatives far away and positives close cannot pass for terrain
judgement, and ``evaluate_by_class`` by hazard class (one hazard that looks like ground can
sink a whole score). Figures of these metrics are in ``anomalynav.viz.figures``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve

FPR_TARGET = 0.05
#: Edges (m) of the depth bands evaluations report; the last band is open (6 m and beyond).
DEPTH_BANDS_M = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, math.inf)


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


def threshold_rates(pos_scores: np.ndarray, neg_scores: np.ndarray, threshold: float
                    ) -> dict[str, float | None]:
    """The errors a model makes at its threshold (anomalous = score > threshold).

    ``traversable_rejected``: share of traversable scores above it (false anomalies);
    ``untraversable_accepted``: share of untraversable ones at or below it (misses). None
    for a class without scores.
    """
    pos = np.asarray(pos_scores, dtype=np.float64).ravel()
    neg = np.asarray(neg_scores, dtype=np.float64).ravel()
    return {"threshold": float(threshold),
            "traversable_rejected": float(np.mean(pos > threshold)) if pos.size else None,
            "untraversable_accepted": float(np.mean(neg <= threshold)) if neg.size else None}


def evaluate_scores(pos_scores: np.ndarray, neg_scores: np.ndarray,
                    threshold: float | None = None) -> dict[str, Any]:
    """AUROC and TPR@5%FPR of anomaly scores for traversable (pos) and untraversable (neg);
    with ``threshold`` (the model's ``threshold_``) the ``threshold_rates`` at it too."""
    y, s = _labels_and_scores(pos_scores, neg_scores)
    out: dict[str, Any] = {
        "auroc": float(roc_auc_score(y, s)),
        "tpr_at_5fpr": tpr_at_fpr(pos_scores, neg_scores),
        "n_pos": int(np.size(pos_scores)),
        "n_neg": int(np.size(neg_scores)),
    }
    if threshold is not None:
        out.update(threshold_rates(pos_scores, neg_scores, threshold))
    return out


def depth_band_names(edges: tuple[float, ...] = DEPTH_BANDS_M) -> list[str]:
    """Names of the bands between ``edges``: "0-1 m", ..., "6+ m" (open last band)."""
    return [f"{lo:g}+ m" if math.isinf(hi) else f"{lo:g}-{hi:g} m"
            for lo, hi in itertools.pairwise(edges)]


def depth_band(depth_m: np.ndarray, edges: tuple[float, ...] = DEPTH_BANDS_M) -> np.ndarray:
    """Band index of each depth (int64, same shape): band k holds edges[k] <= d <
    edges[k + 1]; -1 for no depth (not finite or <= 0) or outside the edges."""
    d = np.asarray(depth_m, dtype=np.float64)
    band = np.searchsorted(np.asarray(edges, dtype=np.float64), d, side="right") - 1
    valid = np.isfinite(d) & (d > 0) & (band >= 0) & (band < len(edges) - 1)
    return np.where(valid, band, -1).astype(np.int64)


def evaluate_by_depth(pos_scores: np.ndarray, neg_scores: np.ndarray, pos_depth: np.ndarray,
                      neg_depth: np.ndarray, threshold: float | None = None,
                      edges: tuple[float, ...] = DEPTH_BANDS_M) -> dict[str, Any]:
    """``evaluate_scores`` within each depth band of the samples' centre depths (m).

    Returns {band name: metrics, or ``{"n_pos", "n_neg"}`` alone where a class is missing};
    samples without depth form a "no depth" band when there are any.
    """
    pos = np.asarray(pos_scores, dtype=np.float64).ravel()
    neg = np.asarray(neg_scores, dtype=np.float64).ravel()
    pb = depth_band(np.asarray(pos_depth).ravel(), edges)
    nb = depth_band(np.asarray(neg_depth).ravel(), edges)
    if pb.shape != pos.shape or nb.shape != neg.shape:
        raise ValueError("need one depth per score")
    names = depth_band_names(edges)
    out: dict[str, Any] = {}
    for k, name in [*enumerate(names), (-1, "no depth")]:
        p, n = pos[pb == k], neg[nb == k]
        if k == -1 and not (p.size or n.size):
            continue
        out[name] = (evaluate_scores(p, n, threshold) if p.size and n.size
                     else {"n_pos": int(p.size), "n_neg": int(n.size)})
    return out


def class_key(c: int, names: Mapping[int, str] | None = None) -> str:
    """The key of class ``c`` in per-class results: its name in ``names``, else "class N"."""
    return (names or {}).get(c, f"class {c}")


def evaluate_by_class(pos_scores: np.ndarray, neg_scores: np.ndarray, neg_classes: np.ndarray,
                      names: Mapping[int, str] | None = None, threshold: float | None = None
                      ) -> dict[str, Any]:
    """``evaluate_scores`` of each class's negatives against all the positives: which
    hazards a detector misses, which one number over all negatives hides.

    ``neg_classes``: one int class per negative score; ``names`` maps a class to its key
    (default: "class N"). Returns {key: metrics}, classes in ascending order; the metrics
    are None for every class when there are no positives.
    """
    neg = np.asarray(neg_scores, dtype=np.float64).ravel()
    cls = np.asarray(neg_classes).ravel()
    if cls.shape != neg.shape:
        raise ValueError(f"{cls.size} classes for {neg.size} negative scores")
    has_pos = np.size(pos_scores) > 0
    return {class_key(int(c), names):
            evaluate_scores(pos_scores, neg[cls == c], threshold) if has_pos else None
            for c in np.unique(cls)}


def threshold_line(metrics: dict[str, Any]) -> str:
    """One line of ``threshold_rates`` for people: "at the model's threshold 1.23: ..."."""
    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f} %"

    return (f"at the model's threshold {metrics['threshold']:.4g}: traversable rejected "
            f"{pct(metrics['traversable_rejected'])}, untraversable accepted "
            f"{pct(metrics['untraversable_accepted'])}")


def group_lines(title: str, groups: dict[str, Any]) -> str:
    """``evaluate_by_depth``'s or ``evaluate_by_class``'s result as aligned lines under
    ``title``, one per band or class."""
    lines = [title]
    width = max([9, *map(len, groups)])
    for name, m in groups.items():
        head = f"  {name:<{width}} n_pos {m['n_pos']:>6} n_neg {m['n_neg']:>6}"
        if "auroc" not in m:
            lines.append(f"{head}  (one class missing)")
            continue
        rates = ""
        if "traversable_rejected" in m:
            rates = (f"  rejected {100 * m['traversable_rejected']:5.1f} %  accepted "
                     f"{100 * m['untraversable_accepted']:5.1f} %")
        lines.append(f"{head}  AUROC {m['auroc']:.4f}{rates}")
    return "\n".join(lines)
