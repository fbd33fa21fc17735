"""Negatives at the positives' depths: depth bands, quotas and the matched selection.

Footholds are seen from 0.5-3 m; hazards are labelled wherever they are, mostly farther.
Negatives drawn without regard to depth (a held-out world gave a median centre depth of
3.85 m against the positives' 1.77 m) let a patch AUROC measure distance as much as terrain.
So ``extract --negatives gt`` stratifies by centre depth: bands at quantiles of the depths
the positives are expected to have (known from the foothold views before any frame is
read), negatives planned per band in proportion, and the written selection keeps the same
number of positives and negatives in every band. Depths are camera z in metres.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from anomalynav.pipeline.footholds import Views

#: Relative gap between the negatives' and positives' median centre depths above which
#: extract warns that the sets are not depth-matched.
MEDIAN_TOLERANCE = 0.10
#: Negatives planned per band, relative to the positives expected in it (the occlusion
#: test and the view cap make the expectation approximate).
PLAN_SLACK = 1.25

__all__ = ["MEDIAN_TOLERANCE", "PLAN_SLACK", "band_edges", "band_index", "band_quotas",
           "depth_stats", "depth_warnings", "expected_positive_depths", "matched_counts"]


def expected_positive_depths(views: Views, priority: np.ndarray, max_views: int | None
                             ) -> np.ndarray:
    """(n,) float64 projected depths (m) of the views the view cap can keep: every in-view
    view, at most ``max_views`` per foothold, lowest ``priority`` first (as the cap)."""
    idx = np.flatnonzero(views.in_view)
    if max_views is not None and len(idx):
        idx = idx[np.lexsort((priority[idx], views.foothold[idx]))]
        foot = views.foothold[idx]
        starts = np.flatnonzero(np.r_[True, foot[1:] != foot[:-1]])
        rank = np.arange(len(idx)) - np.repeat(starts, np.diff(np.r_[starts, len(idx)]))
        idx = idx[rank < max_views]
    return np.asarray(views.z[idx], dtype=np.float64)


def band_edges(depths: np.ndarray, bands: int) -> np.ndarray:
    """(k + 1,) increasing edges (m), k <= ``bands``: quantiles of ``depths`` from their
    minimum to their maximum, so each band holds about the same share of them."""
    d = np.asarray(depths, dtype=np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if not d.size:
        raise ValueError("no valid depth to place bands on")
    edges = np.unique(np.quantile(d, np.linspace(0.0, 1.0, bands + 1)))
    if len(edges) == 1:  # every depth the same: one band around it
        edges = np.array([edges[0] * (1 - 1e-6), edges[0] * (1 + 1e-6)])
    return edges


def band_index(depth_m: np.ndarray, edges: np.ndarray, clip: bool = False) -> np.ndarray:
    """Band of each depth (int64): band k holds edges[k] <= d <= edges[k + 1] (a depth on
    an inner edge goes to the upper band); -1 outside the edges or for no depth, unless
    ``clip`` puts valid depths beyond them into the outer bands."""
    d = np.asarray(depth_m, dtype=np.float64)
    k = len(edges) - 1
    band = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, k - 1)
    valid = np.isfinite(d) & (d > 0)
    if not clip:
        valid &= (d >= edges[0]) & (d <= edges[-1])
    return np.where(valid, band, -1).astype(np.int64)


def band_quotas(expected: np.ndarray, edges: np.ndarray, budget: int, available: np.ndarray
                ) -> np.ndarray:
    """(k,) negatives to plan per band: ``PLAN_SLACK`` x the positives expected there,
    scaled down in proportion when the bands that have candidates expect more than
    ``budget`` (a band without candidates keeps no positive either), at most the
    ``available`` candidates."""
    band = band_index(expected, edges, clip=True)
    counts = np.bincount(band[band >= 0], minlength=len(edges) - 1)
    counts = np.where(np.asarray(available) > 0, counts, 0).astype(np.float64)
    scale = min(1.0, budget / max(1.0, float(counts.sum())))
    return np.minimum(np.ceil(counts * scale * PLAN_SLACK).astype(np.int64), available)


def matched_counts(pos_per_band: np.ndarray, neg_per_band: np.ndarray, limit: int | None
                   ) -> np.ndarray:
    """(k,) samples per class to keep in each band: as many positives as negatives there,
    scaled down in proportion (largest remainders) to at most ``limit`` in all."""
    n = np.minimum(np.asarray(pos_per_band), np.asarray(neg_per_band)).astype(np.int64)
    total = int(n.sum())
    if limit is None or total <= limit:
        return n
    exact = n * (limit / total)
    keep = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - keep), kind="stable")
    keep[order[: limit - int(keep.sum())]] += 1
    return keep


def depth_stats(depths: list[float | None]) -> dict[str, Any]:
    """Count and quantiles (5, 25, 50, 75, 95 %) of the valid centre depths (m)."""
    d = np.array([x for x in depths if x is not None], dtype=np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if not d.size:
        return {"n": 0}
    q = np.quantile(d, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"n": int(d.size), **{k: round(float(v), 4) for k, v in
                                 zip(("p05", "p25", "median", "p75", "p95"), q, strict=True)}}


def depth_warnings(pos: dict[str, Any], neg: dict[str, Any], matched: bool,
                   kept_pos: int, matchable_pos: int) -> list[str]:
    """Loud warnings on a test set whose negatives are not at the positives' depths, or
    whose depth match had to drop most positives."""
    out = []
    if pos.get("n") and neg.get("n"):
        gap = abs(neg["median"] - pos["median"]) / pos["median"]
        if gap > MEDIAN_TOLERANCE:
            hint = ("" if matched else "; match them with --depth-bands (default 8)")
            out.append(f"negatives' median centre depth is {neg['median']:.2f} m against the "
                       f"positives' {pos['median']:.2f} m ({100 * gap:.0f} % apart): an AUROC "
                       f"on this set measures distance as well as terrain{hint}")
    if matched and matchable_pos and kept_pos < 0.5 * matchable_pos:
        out.append(f"depth matching kept {kept_pos} of {matchable_pos} positives: few pixels "
                   "labelled untraversable at the footholds' depths")
    return out
