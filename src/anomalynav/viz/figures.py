"""Figures and colours the reports share: the paper's AUROC colour scale, ROC curves, patch
grids, and matplotlib figures encoded as PNG bytes.

One owner per picture rule: the HTML pages (``anomalynav.viz.html``), the study's Markdown /
LaTeX / HTML tables and the ``evaluate`` command all draw with these functions.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from anomalynav.metrics import FPR_TARGET, evaluate_scores, roc


# ---------------------------------------------------------------------- colour scale
def auroc_rgb(auroc: float) -> tuple[float, float, float]:
    """The paper's Table I cell colour for an AUROC in [0, 1] as (r, g, b) in [0, 1].

    Fitted to its 104 ``\\cellcolor`` values (to their two printed decimals): with
    t = |AUROC - 0.5| / 0.5, green (1 - t, 1 - t/3, 1 - t) above 0.5, red (1, 1 - t/2,
    1 - t/2) below; values outside [0, 1] are clipped.
    """
    a = float(np.clip(auroc, 0.0, 1.0))
    if a >= 0.5:
        t = (a - 0.5) / 0.5
        return 1.0 - t, 1.0 - t / 3.0, 1.0 - t
    t = (0.5 - a) / 0.5
    return 1.0, 1.0 - t / 2.0, 1.0 - t / 2.0


def auroc_css(auroc: float) -> str:
    """``auroc_rgb`` as a CSS colour, ``rgb(R,G,B)`` with 0-255 integer channels."""
    r, g, b = auroc_rgb(auroc)
    return f"rgb({round(255 * r)},{round(255 * g)},{round(255 * b)})"


# ---------------------------------------------------------------------- figures
def figure_png(fig: object) -> bytes:
    """Encode a matplotlib figure as PNG bytes and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return buf.getvalue()


@dataclass(frozen=True)
class RocStyle:
    """How a ROC figure is drawn: size (inches), resolution, axis labels and extras.

    ``legend_auroc`` appends each curve's AUROC to its legend entry; ``chance_line`` draws
    the diagonal of a random scorer.
    """

    size: tuple[float, float] = (4.2, 4.0)
    dpi: int = 100
    xlabel: str = "FPR (untraversable accepted)"
    ylabel: str = "TPR (traversable accepted)"
    legend_auroc: bool = False
    chance_line: bool = False


#: ROC panels inside the HTML reports (the demo, the incremental study).
REPORT_ROC = RocStyle()
#: The stand-alone ROC plot of ``anomalynav evaluate``.
EVALUATE_ROC = RocStyle(size=(4.5, 4.5), dpi=120,
                        xlabel="false positive rate (untraversable accepted)",
                        ylabel="true positive rate (traversable accepted)",
                        legend_auroc=True, chance_line=True)


def auroc_over_time_figure(curves: Mapping[str, Sequence[tuple[float, float]]],
                           changes: Sequence[tuple[float, str]]) -> bytes:
    """Windowed AUROC over walking time, one line per model, as PNG bytes.

    ``curves`` maps a legend name to (seconds, AUROC) points; ``changes`` gives the
    seconds and name of each condition's start, drawn as labelled vertical lines.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
    for name, pts in curves.items():
        if pts:
            t, a = zip(*pts, strict=True)
            ax.plot(t, a, marker="o", ms=3, label=name)
    for t0, name in changes:
        ax.axvline(t0, color="0.6", lw=0.8)
        ax.text(t0 + 1, 0.02, name, transform=ax.get_xaxis_transform())
    ax.set(xlabel="walking time (s)", ylabel="pixel AUROC (windows of frames)")
    ax.legend(loc="lower left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return figure_png(fig)


def roc_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str,
               style: RocStyle = REPORT_ROC) -> bytes:
    """ROC curves with the dashed 5 % FPR line, as PNG bytes.

    ``curves`` maps a legend name to (traversable scores, untraversable scores), each a
    1-D float array of anomaly scores (higher = more anomalous); traversable is positive.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=style.size, dpi=style.dpi)
    for name, (pos, neg) in curves.items():
        fpr, tpr = roc(pos, neg)
        label = (f"{name} (AUROC {evaluate_scores(pos, neg)['auroc']:.3f})"
                 if style.legend_auroc else name)
        ax.plot(fpr, tpr, label=label)
    ax.axvline(FPR_TARGET, color="grey", linestyle="--", linewidth=1, label="5 % FPR")
    if style.chance_line:
        ax.plot([0, 1], [0, 1], color="lightgrey", linewidth=0.8)
    ax.set(xlim=(0, 1), ylim=(0, 1.01), xlabel=style.xlabel, ylabel=style.ylabel,
           title=title)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return figure_png(fig)


def patch_grid(rgb: np.ndarray, traversable: np.ndarray, scale: int = 2, cols: int = 8
               ) -> bytes:
    """PNG grid of (N, 32, 32, 3) uint8 RGB patches, framed green (traversable) or red.

    ``traversable``: (N,) bool, the frame colour of each patch.
    """
    import cv2

    n = len(rgb)
    rows = max(1, -(-n // cols))
    size = 32 * scale + 6
    canvas = np.full((rows * size, cols * size, 3), 255, np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        tile = cv2.resize(rgb[i], (32 * scale, 32 * scale), interpolation=cv2.INTER_NEAREST)
        color = (40, 170, 40) if traversable[i] else (210, 40, 40)
        y, x = r * size, c * size
        canvas[y + 1:y + size - 1, x + 1:x + size - 1] = color
        canvas[y + 3:y + 3 + 32 * scale, x + 3:x + 3 + 32 * scale] = tile
    ok, buf = cv2.imencode(".png", canvas[..., ::-1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


__all__ = ["EVALUATE_ROC", "REPORT_ROC", "RocStyle", "auroc_css", "auroc_over_time_figure",
           "auroc_rgb", "figure_png",
           "patch_grid", "roc_figure"]
