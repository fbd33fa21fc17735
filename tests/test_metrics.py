"""Metrics at the model's threshold and per depth band, and the depth-match arithmetic
(``anomalynav.metrics``, ``anomalynav.pipeline.depthmatch``), against hand computations."""

from __future__ import annotations

import numpy as np
import pytest

from anomalynav.metrics import (
    depth_band,
    depth_band_names,
    evaluate_by_class,
    evaluate_by_depth,
    evaluate_scores,
    threshold_rates,
)
from anomalynav.pipeline.depthmatch import band_index, band_quotas, matched_counts


def test_threshold_rates_by_hand() -> None:
    """Anomalous = score > threshold: 2 of 5 traversable scores lie above 1.0 (one sits on
    it and is accepted), 1 of 4 untraversable scores at or below it."""
    pos = np.array([0.1, 0.5, 1.0, 1.5, 3.0])
    neg = np.array([0.9, 2.0, 4.0, 5.0])
    rates = threshold_rates(pos, neg, 1.0)
    assert rates == {"threshold": 1.0, "traversable_rejected": 2 / 5,
                     "untraversable_accepted": 1 / 4}
    full = evaluate_scores(pos, neg, 1.0)
    assert full["traversable_rejected"] == 2 / 5 and full["untraversable_accepted"] == 1 / 4
    # AUROC by hand: of the 20 (pos, neg) pairs, 4 rank the traversable score as more
    # anomalous (0.9 below 1.0, 1.5 and 3.0; 2.0 below 3.0).
    assert full["auroc"] == pytest.approx(16 / 20)
    assert "traversable_rejected" not in evaluate_scores(pos, neg)
    # A collapsed threshold: the ranking is perfect, yet every traversable score is rejected.
    collapsed = evaluate_scores(pos, neg + 10.0, threshold=0.0)
    assert collapsed["auroc"] == 1.0 and collapsed["traversable_rejected"] == 1.0


def test_depth_bands_by_hand() -> None:
    assert depth_band_names() == ["0-1 m", "1-2 m", "2-3 m", "3-4 m", "4-6 m", "6+ m"]
    band = depth_band(np.array([0.0, 0.5, 1.0, 2.99, 5.0, 40.0, np.nan, -1.0]))
    assert band.tolist() == [-1, 0, 1, 2, 4, 5, -1, -1]
    pos = np.array([0.0, 0.2, 0.4, 5.0])
    pos_z = np.array([1.5, 1.5, 1.2, 7.0])
    neg = np.array([1.0, 0.1, 9.0, 9.0])
    neg_z = np.array([1.1, 1.9, 0.0, 3.5])
    by = evaluate_by_depth(pos, neg, pos_z, neg_z, threshold=0.3)
    # 1-2 m: pos (0.0, 0.2, 0.4) against neg (1.0, 0.1): 4 of 6 pairs ranked right.
    assert by["1-2 m"]["auroc"] == pytest.approx(4 / 6)
    assert by["1-2 m"]["traversable_rejected"] == pytest.approx(1 / 3)
    assert by["1-2 m"]["untraversable_accepted"] == pytest.approx(1 / 2)
    assert by["6+ m"] == {"n_pos": 1, "n_neg": 0}
    assert by["3-4 m"] == {"n_pos": 0, "n_neg": 1}
    assert by["no depth"] == {"n_pos": 0, "n_neg": 1}
    assert sum(b["n_pos"] for b in by.values()) == 4


def test_by_class_by_hand() -> None:
    """Each class's negatives against all positives: class 8 lies among the positives
    (AUROC 1/2 by hand) while class 1 is above them all, and the pooled AUROC sits between."""
    pos = np.array([0.0, 1.0, 2.0, 3.0])
    neg = np.array([10.0, 11.0, 0.5, 2.5])
    by = evaluate_by_class(pos, neg, np.array([1, 1, 8, 8]), {8: "mud"}, threshold=2.0)
    assert list(by) == ["class 1", "mud"]
    assert by["class 1"]["auroc"] == 1.0 and by["class 1"]["n_neg"] == 2
    # mud: of the 8 (pos, neg) pairs, 0.5 ranks above 0.0 only, 2.5 above 0.0, 1.0, 2.0.
    assert by["mud"]["auroc"] == pytest.approx(4 / 8)
    assert by["mud"]["untraversable_accepted"] == 1 / 2
    assert evaluate_scores(pos, neg)["auroc"] == pytest.approx(12 / 16)
    assert evaluate_by_class(pos[:0], neg, np.array([1, 1, 8, 8])) == {"class 1": None,
                                                                        "class 8": None}
    with pytest.raises(ValueError, match="3 classes for 4"):
        evaluate_by_class(pos, neg, np.array([1, 1, 8]))


def test_depth_match_arithmetic() -> None:
    edges = np.array([1.0, 2.0, 3.0, 4.0])
    assert band_index(np.array([0.5, 1.0, 2.0, 4.0, 4.5, 0.0]), edges).tolist() == [
        -1, 0, 1, 2, -1, -1]
    assert band_index(np.array([0.5, 4.5, 0.0]), edges, clip=True).tolist() == [0, 2, -1]
    # 6 positives expected in band 0, 3 in band 1, 1 in band 2; band 1 has no candidates
    expected = np.array([1.2] * 6 + [2.5] * 3 + [3.5])
    quotas = band_quotas(expected, edges, budget=100, available=np.array([50, 0, 1]))
    assert quotas.tolist() == [8, 0, 1]  # ceil(1.25 x 6), none, capped by the 1 candidate
    assert band_quotas(expected, edges, 3, np.array([50, 9, 9])).tolist() == [3, 2, 1]
    # as many of each class per band, the limit shared in proportion
    assert matched_counts(np.array([10, 5, 0]), np.array([4, 9, 3]), None).tolist() == [4, 5, 0]
    assert matched_counts(np.array([10, 5, 0]), np.array([4, 9, 3]), 6).tolist() == [3, 3, 0]
