"""The map's calibration figure: reliability against ground truth and the foothold evidence.

Drawn from the plain numbers a map records (``pipeline.mapping``: ``meta["calibration"]``,
``meta["decision"]`` and, on simulated sorties, ``meta["truth"]["reliability"]``), so the
figure needs neither the sortie nor the fusion state. PNG bytes, matplotlib's Agg backend.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["calibration_figure"]


def _no_data(ax: Any, title: str, text: str) -> None:
    ax.set_title(title)
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])


def _levels(ax: Any, decision: Mapping[str, Any] | None) -> None:
    """Vertical lines at the decision levels (untraversable below, traversable from)."""
    if not decision:
        return
    for key, colour, label in (("untraversable_below", "tab:red", "untraversable below"),
                               ("traversable_from", "tab:green", "traversable from")):
        if decision.get(key) is not None:
            v = float(decision[key])
            ax.axvline(v, color=colour, linestyle="--", linewidth=1.0,
                       label=f"{label} {v:.2f}")


def _reliability_panel(ax: Any, reliability: Mapping[str, Any] | None,
                       decision: Mapping[str, Any] | None) -> None:
    """Fraction of truly traversable cells per P bin (dots, with counts) and the diagonal."""
    title = "reliability over observed cells"
    if not reliability or not reliability.get("cells"):
        _no_data(ax, title, "no ground truth for this sortie")
        return
    edges = np.asarray(reliability["edges"], dtype=np.float64)
    n = np.asarray(reliability["cells"], dtype=np.int64)
    frac = np.array([np.nan if v is None else v for v in reliability["traversable_fraction"]],
                    dtype=np.float64)
    mid = (edges[:-1] + edges[1:]) / 2
    ax.plot([0, 1], [0, 1], color="0.6", linewidth=0.8, label="calibrated")
    ax.plot(mid[n > 0], frac[n > 0], "o-", color="tab:blue", markersize=4,
            label="truly traversable")
    for x, y, c in zip(mid, frac, n, strict=True):
        if c > 0:
            ax.annotate(f"{c}", (x, y), textcoords="offset points", xytext=(0, 5),
                        ha="center", fontsize=6)
    _levels(ax, decision)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.08)
    ax.set_xlabel("map P(traversable)")
    ax.set_ylabel("fraction of cells truly traversable")
    ax.set_title(title)
    ax.legend(fontsize=6, loc="lower right", framealpha=0.8)


def _foothold_panel(ax: Any, calibration: Mapping[str, Any] | None,
                    decision: Mapping[str, Any] | None) -> None:
    """Histogram of the frames-only P over the calibration (foothold) cells, with levels."""
    title = "frames-only P over foothold cells"
    hist = (calibration or {}).get("histogram")
    if not hist or not sum(hist["counts"]):
        _no_data(ax, title, "no observed foothold cells")
        return
    edges = np.asarray(hist["edges"], dtype=np.float64)
    counts = np.asarray(hist["counts"], dtype=np.float64)
    ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="tab:olive",
           edgecolor="white", linewidth=0.3, label=f"{int(counts.sum())} cells")
    _levels(ax, decision)
    rate = (decision or {}).get("target_rate")
    ax.set_xlim(0, 1)
    ax.set_yscale("log")
    ax.set_xlabel("P(traversable) from the frames alone")
    ax.set_ylabel("cells")
    ax.set_title(title)
    ax.legend(fontsize=6, loc="upper left", framealpha=0.8, title_fontsize=6,
              title=None if rate is None else f"target: {float(rate):.3g} of cells below")


def calibration_figure(decision: Mapping[str, Any] | None,
                       calibration: Mapping[str, Any] | None,
                       reliability: Mapping[str, Any] | None) -> bytes:
    """PNG bytes: the reliability diagram and the foothold cells' P with the decision levels.

    Args:
        decision: the map's decision rule (``untraversable_below``, ``traversable_from``,
            ``target_rate``), or None.
        calibration: ``{"histogram": {"edges": [...], "counts": [...]}}`` of the frames-only
            P(traversable) over the calibration cells, or None.
        reliability: ``{"edges": [...], "cells": [...], "traversable_fraction": [...]}``
            per P bin over observed cells (None where a bin is empty), or None without
            ground truth.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9.6, 4.0), dpi=110)
    _reliability_panel(axes[0], reliability, decision)
    _foothold_panel(axes[1], calibration, decision)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
