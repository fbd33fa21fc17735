"""A single self-contained HTML page (images embedded as data URIs), rendered with Jinja2.

The structure of a report (sections of text, one table, figures) and its template; the
pictures come from ``anomalynav.viz.figures``. Used by the demo and the study reports.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from jinja2 import Environment, select_autoescape

from anomalynav.atomic import atomic_file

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
    """A table: a header row and rows of cells (first column left-aligned)."""

    header: Sequence[str]
    rows: Sequence[Sequence[Cell]]


@dataclass
class Figure:
    """A PNG embedded in the page."""

    png: bytes
    caption: str

    @property
    def data(self) -> str:
        """The PNG as base64 text, for a data URI."""
        return base64.b64encode(self.png).decode("ascii")


@dataclass
class Section:
    """A titled part of the page: notes, an optional table (with an HTML id) and figures."""

    title: str
    text: Sequence[str] = ()
    table: Table | None = None
    table_id: str = ""
    figures: list[Figure] = field(default_factory=list)


def render_html(title: str, sections: Sequence[Section], intro: Sequence[str] = ()) -> str:
    """The whole page as text: ``title``, ``intro`` paragraphs, then the sections in order."""
    env = Environment(autoescape=select_autoescape(default=True))
    return env.from_string(_TEMPLATE).render(title=title, intro=intro, sections=sections)


def write_html(path: str | Path, title: str, sections: Sequence[Section],
               intro: Sequence[str] = ()) -> Path:
    """Render the page to ``path`` atomically; returns ``path``."""
    path = Path(path)
    with atomic_file(path) as tmp:
        tmp.write_text(render_html(title, sections, intro), encoding="utf-8")
    return path


__all__ = ["Cell", "Figure", "Section", "Table", "render_html", "write_html"]
