"""A single self-contained HTML report (images embedded as data URIs), rendered with Jinja2.

Used by the demo; any stage that wants people to look rather than read can add sections.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jinja2 import Environment, select_autoescape

from anomalynav.atomic import atomic_file
from anomalynav.metrics import FPR_TARGET, roc

_TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{{ title }}</title>
<style>
 body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
 table { border-collapse: collapse; margin: 1em 0; }
 th, td { border: 1px solid #ccc; padding: 4px 10px; text-align: right; }
 th:first-child, td:first-child { text-align: left; }
 td.best { font-weight: bold; }
 figure { display: inline-block; margin: 0.5em; vertical-align: top; }
 figcaption { font-size: 0.85em; color: #555; max-width: 520px; }
 img { max-width: 100%; }
 .note { color: #555; font-size: 0.9em; }
</style></head>
<body>
<h1>{{ title }}</h1>
{% for p in intro %}<p>{{ p }}</p>{% endfor %}
{% for section in sections %}
<h2>{{ section.title }}</h2>
{% for p in section.text %}<p class="note">{{ p }}</p>{% endfor %}
{% if section.table %}
<table id="{{ section.table_id }}">
<tr>{% for h in section.table.header %}<th>{{ h }}</th>{% endfor %}</tr>
{% for row in section.table.rows %}<tr>{% for cell in row %}
<td{% if cell.best %} class="best"{% endif %}
{%- if cell.color %} style="background:{{ cell.color }}"{% endif %}>{{ cell.text }}</td>
{%- endfor %}</tr>
{% endfor %}</table>
{% endif %}
{% for fig in section.figures %}
<figure><img alt="{{ fig.caption }}" src="data:image/png;base64,{{ fig.data }}">
<figcaption>{{ fig.caption }}</figcaption></figure>
{% endfor %}
{% endfor %}
</body></html>
"""


@dataclass
class Cell:
    """One table cell: text, optional bold and background colour."""

    text: str
    best: bool = False
    color: str | None = None


@dataclass
class Table:
    header: Sequence[str]
    rows: Sequence[Sequence[Cell]]


@dataclass
class Figure:
    """A PNG embedded in the page."""

    png: bytes
    caption: str

    @property
    def data(self) -> str:
        return base64.b64encode(self.png).decode("ascii")


@dataclass
class Section:
    title: str
    text: Sequence[str] = ()
    table: Table | None = None
    table_id: str = ""
    figures: list[Figure] = field(default_factory=list)


def write_html(path: str | Path, title: str, sections: Sequence[Section],
               intro: Sequence[str] = ()) -> Path:
    """Render the report to ``path`` atomically."""
    env = Environment(autoescape=select_autoescape(default=True))
    html = env.from_string(_TEMPLATE).render(title=title, intro=intro, sections=sections)
    path = Path(path)
    with atomic_file(path) as tmp:
        tmp.write_text(html, encoding="utf-8")
    return path


def auroc_color(auroc: float) -> str:
    """The paper's Table I background: white at 0.5, to green (1) and to red (0)."""
    a = float(np.clip(auroc, 0.0, 1.0))
    if a >= 0.5:
        t = (a - 0.5) / 0.5
        rgb = (1.0 - t, 1.0 - t / 3.0, 1.0 - t)
    else:
        t = (0.5 - a) / 0.5
        rgb = (1.0, 1.0 - t / 2.0, 1.0 - t / 2.0)
    return "rgb({},{},{})".format(*(round(255 * c) for c in rgb))


def figure_png(fig: object) -> bytes:
    """Encode a matplotlib figure as PNG bytes and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return buf.getvalue()


def roc_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str) -> bytes:
    """ROC curves (one per model) with the dashed 5 % FPR line, as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.0), dpi=100)
    for name, (pos, neg) in curves.items():
        fpr, tpr = roc(pos, neg)
        ax.plot(fpr, tpr, label=name)
    ax.axvline(FPR_TARGET, color="grey", linestyle="--", linewidth=1, label="5 % FPR")
    ax.set(xlim=(0, 1), ylim=(0, 1.01), xlabel="FPR (untraversable accepted)",
           ylabel="TPR (traversable accepted)", title=title)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return figure_png(fig)


def patch_grid(rgb: np.ndarray, traversable: np.ndarray, scale: int = 2, cols: int = 8
               ) -> bytes:
    """PNG grid of (N, 32, 32, 3) uint8 RGB patches, framed green (traversable) or red."""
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
