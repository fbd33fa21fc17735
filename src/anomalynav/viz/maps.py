"""Figures of 2D maps: the fused P(traversable) grid, the ground-truth hazards, planned paths.

Axes in metres in the world frame (x right, y up); PNG bytes, matplotlib's Agg backend.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from anomalynav.data.grid import PlannedPath, TraversabilityMap
from anomalynav.data.sortie import HAZARD_NAMES, WorldTruth

__all__ = ["HAZARD_COLOURS", "map_figure"]

#: Colours of the hazard classes in figures (Hazard id -> RGB in [0, 1]).
HAZARD_COLOURS = {0: (0.93, 0.93, 0.90), 1: (0.35, 0.20, 0.15), 2: (0.55, 0.45, 0.35),
                  3: (0.80, 0.55, 0.20), 4: (0.75, 0.70, 0.25), 5: (0.15, 0.45, 0.15),
                  6: (0.35, 0.65, 0.25), 7: (0.20, 0.45, 0.85), 8: (0.45, 0.30, 0.10),
                  9: (0.95, 0.25, 0.05)}


def _prob_rgba(tmap: TraversabilityMap) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["RdYlGn"]
    p = np.nan_to_num(tmap.prob, nan=0.5)
    rgba = cmap(p)
    rgba[~tmap.known] = (0.6, 0.6, 0.6, 1.0)
    return rgba


def _truth_panel(ax: Any, truth: WorldTruth, ext: tuple[float, float, float, float]) -> None:
    """The ground-truth hazard classes (vertex cells), cropped to the map's extent."""
    from matplotlib.patches import Patch

    hz = truth.hazard
    rgb = np.ones((*hz.shape, 3))
    for cls, col in HAZARD_COLOURS.items():
        rgb[hz == cls] = col
    r = truth.resolution
    o = truth.origin
    t_ext = (o[0] - r / 2, o[0] + (hz.shape[1] - 0.5) * r,
             o[1] - r / 2, o[1] + (hz.shape[0] - 0.5) * r)
    ax.imshow(rgb, origin="lower", extent=t_ext, interpolation="nearest")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_title("ground-truth hazards")
    present = sorted(set(np.unique(hz).tolist()) & set(HAZARD_COLOURS))
    ax.add_artist(ax.legend(handles=[Patch(color=HAZARD_COLOURS[c],
                                           label=HAZARD_NAMES[c]) for c in present],
                            fontsize=6, loc="upper right", framealpha=0.8))


def _map_panel(fig: Any, ax: Any, tmap: TraversabilityMap, truth: WorldTruth | None,
               title: str | None) -> None:
    """The fused P(traversable) grid (unknown grey), with the truth's hazard outlines."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    ext = tmap.grid.extent
    ax.imshow(_prob_rgba(tmap), origin="lower", extent=ext, interpolation="nearest")
    sm = plt.cm.ScalarMappable(norm=Normalize(0, 1), cmap="RdYlGn")
    fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="P(traversable); grey unknown")
    if truth is not None:
        r, o = truth.resolution, truth.origin
        xs = o[0] + np.arange(truth.hazard.shape[1]) * r
        ys = o[1] + np.arange(truth.hazard.shape[0]) * r
        ax.contour(xs, ys, (truth.hazard != 0).astype(float), levels=[0.5],
                   colors="k", linewidths=0.4)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    ax.set_title(title or f"fused traversability ({tmap.resolution:g} m cells)")


def _paths(ax: Any, path: PlannedPath | None, truth_path: PlannedPath | None,
           path_label: str = "planned") -> None:
    """The path (solid) and the truth's shortest safe path (dashed), metre axes."""
    for p, style, label in ((truth_path, "--", "shortest safe (truth)"),
                            (path, "-", path_label)):
        if p is None:
            continue
        ax.plot(p.xy[:, 0], p.xy[:, 1], style, color="tab:blue" if style == "-" else "k",
                linewidth=1.6 if style == "-" else 1.0, label=f"{label}: {p.length:.1f} m")
        ax.plot(*p.xy[0], "o", color="tab:blue", markersize=4)
        ax.plot(*p.xy[-1], "*", color="tab:blue", markersize=8)
    if path is not None or truth_path is not None:
        ax.legend(fontsize=6, loc="lower left", framealpha=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def map_figure(tmap: TraversabilityMap, *, hazard_truth: WorldTruth | None = None,
               path: PlannedPath | None = None, truth_path: PlannedPath | None = None,
               title: str | None = None, path_label: str = "planned") -> bytes:
    """PNG bytes of the fused map (and the planned path), beside the ground-truth hazards.

    With ``hazard_truth``: two panels, the ground-truth hazard map (classes coloured,
    traversable light) and the fused P(traversable) map (unknown grey) with the
    ground-truth hazard outlines; the path (and ``truth_path``, the shortest safe path on
    the ground truth, dashed) on both. Without it: the fused map alone. Axes in metres,
    world frame (x right, y up). ``path_label`` names the solid path in the legend.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 if hazard_truth is not None else 1
    h, w = tmap.shape
    aspect = h / max(w, 1)
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, max(3.0, 4.6 * aspect) + 0.8),
                             dpi=110, squeeze=False)
    axes = axes[0]
    if hazard_truth is not None:
        _truth_panel(axes[0], hazard_truth, tmap.grid.extent)
    _map_panel(fig, axes[-1], tmap, hazard_truth, title)
    for a in axes:
        _paths(a, path, truth_path, path_label)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
