"""Table I from a study's database: Markdown, LaTeX or HTML, with the paper's values beside.

Rows are modality sets (the paper's order first), columns the methods (the paper's order);
each cell is the mean ± sample standard deviation over the finished runs, in AUROC %, with
the paper's value in parentheses. The best cell (highest mean) is bold; LaTeX and HTML cells
get the paper's background gradient (``anomalynav.viz.figures.auroc_rgb``: white at 50 %,
green towards 100 %, red towards 0 %, fitted to the paper's own ``\\cellcolor`` values). A
second table gives TPR@5%FPR (the share of traversable patches accepted when 5 % of
untraversable ones are), then the paper's main findings checked on our numbers, and the
settings used.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

from anomalynav.atomic import atomic_file
from anomalynav.errors import InputError
from anomalynav.experiments.db import ResultsDB, open_study_db
from anomalynav.experiments.grid import METHOD_ORDER, METHOD_TITLES, TABLE1_MODALITIES
from anomalynav.experiments.incremental import render_incremental
from anomalynav.models.methods import METHODS, PAPER_METHODS
from anomalynav.viz.figures import auroc_css, auroc_rgb
from anomalynav.viz.html import Cell, Section, Table, render_html

Format = Literal["md", "latex", "html"]
FORMATS = ("md", "latex", "html")
_STUDY = "table1"


# ---------------------------------------------------------------------- paper values
def paper_table1() -> dict[tuple[str, str], tuple[float, float]]:
    """The paper's Table I: (modalities, method) -> (AUROC mean %, std %), 10 runs, sun test."""
    text = resources.files("anomalynav.experiments").joinpath("paper_table1.csv").read_text(
        encoding="utf-8")
    return {(r["modalities"], r["method"]): (float(r["auroc_mean"]), float(r["auroc_std"]))
            for r in csv.DictReader(io.StringIO(text))}


# ---------------------------------------------------------------------- aggregation
@dataclass(frozen=True)
class Stats:
    """Mean and sample standard deviation (0 for one run) of a metric over runs, in [0, 1]."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Stats:
        """The statistics of one cell's per-run values."""
        v = np.asarray(list(values), dtype=np.float64)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size))


@dataclass
class Table1:
    """Everything the renderers need, read from the database."""

    rows: list[str]
    cols: list[str]
    auroc: dict[tuple[str, str], Stats]
    tpr: dict[tuple[str, str], Stats]
    paper: dict[tuple[str, str], tuple[float, float]]
    settings: dict[str, Any]
    request: dict[str, Any]
    runs: list[dict[str, Any]]
    failures: list[dict[str, Any]] = field(default_factory=list)

    def best(self, metric: str) -> set[tuple[str, str]]:
        """Cells with the highest mean of ``metric`` (``auroc`` or ``tpr``)."""
        cells = getattr(self, metric)
        if not cells:
            return set()
        top = max(s.mean for s in cells.values())
        return {k for k, s in cells.items() if math.isclose(s.mean, top, abs_tol=1e-12)}


def _order(present: Iterable[str], preferred: Iterable[str]) -> list[str]:
    present = list(dict.fromkeys(present))
    first = [p for p in preferred if p in present]
    return first + [p for p in present if p not in first]


def collect(db: ResultsDB, study: str = _STUDY) -> Table1:
    """Aggregate the finished runs of a Table I study."""
    settings = db.study_settings(study)
    if settings is None:
        raise InputError(f"no {study} study in this database", db.path)
    runs = db.runs(study)
    request = db.stored_json(db.get_meta(f"request:{study}"), {})
    if not isinstance(request, dict):
        raise InputError("damaged results database: the study request is not an object",
                         db.path)
    by_cell: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        by_cell.setdefault((r["modalities"], r["method"]), []).append(r)
    rows = _order([*request.get("modalities", []), *(k[0] for k in by_cell)], TABLE1_MODALITIES)
    cols = _order([*request.get("methods", []), *(k[1] for k in by_cell)], METHOD_ORDER)
    return Table1(
        rows=rows, cols=cols,
        auroc={k: Stats.of(r["auroc"] for r in v) for k, v in by_cell.items()},
        tpr={k: Stats.of(r["tpr_at_5fpr"] for r in v) for k, v in by_cell.items()},
        paper=paper_table1(), settings=settings, request=request, runs=runs,
        failures=db.failures(study))


# ---------------------------------------------------------------------- text pieces
def _num(stats: Stats | None, scale: float = 100.0) -> str:
    if stats is None:
        return "–"
    if stats.n == 1:
        return f"{scale * stats.mean:.2f}"
    return f"{scale * stats.mean:.2f} ± {scale * stats.std:.2f}"


def _mean(values: Iterable[float]) -> float:
    v = list(values)
    return float(np.mean(v)) if v else float("nan")


def findings(t: Table1) -> list[tuple[str, str, str]]:
    """The paper's three main findings, checked on the paper's numbers and on ours.

    Returns (finding, paper, ours) rows: (1) geometry beats RGB alone (the RGB row has the
    lowest mean over methods); (2) NVP with fixed features is the best method (highest
    column mean, and the best cell); (3) RGB+G+N is among the best sets (top 3 of the rows by
    the nvp-fixed column).
    """
    def check(cells: Mapping[tuple[str, str], float]) -> tuple[str, str, str]:
        rows = [r for r in t.rows if any((r, c) in cells for c in t.cols)]
        # The paper's claims are about its eight methods: the baselines beside them do not
        # enter these checks (they have their own column in the tables).
        cols = [c for c in t.cols if c in PAPER_METHODS
                and any((r, c) in cells for r in t.rows)]
        cells = {k: v for k, v in cells.items() if k[1] in cols}
        row_mean = {r: _mean(cells[(r, c)] for c in cols if (r, c) in cells) for r in rows}
        col_mean = {c: _mean(cells[(r, c)] for r in rows if (r, c) in cells) for c in cols}
        if "RGB" in row_mean and len(row_mean) > 1:
            others = {r: m for r, m in row_mean.items() if r != "RGB"}
            low = min(others, key=lambda r: others[r])
            ok = row_mean["RGB"] < others[low]
            geo = (f"{'yes' if ok else 'no'}: RGB row mean {row_mean['RGB']:.2f} vs lowest "
                   f"geometric row {low} {others[low]:.2f}, mean of geometric rows "
                   f"{_mean(others.values()):.2f}")
        else:
            geo = "n/a (needs the RGB row and a geometric row)"
        if "nvp-fixed" in col_mean and len(col_mean) > 1:
            best_col = max(col_mean, key=lambda c: col_mean[c])
            best_cell = max(cells, key=lambda k: cells[k])
            ok = best_col == "nvp-fixed"
            nvp = (f"{'yes' if ok else 'no'}: best column mean {best_col} "
                   f"{col_mean[best_col]:.2f} (nvp-fixed {col_mean['nvp-fixed']:.2f}); best "
                   f"cell {best_cell[1]} {best_cell[0]} {cells[best_cell]:.2f}")
        else:
            nvp = "n/a (needs nvp-fixed and another method)"
        fixed = {r: cells[(r, "nvp-fixed")] for r in rows if (r, "nvp-fixed") in cells}
        if "RGB+G+N" in fixed and len(fixed) > 1:
            ranked = sorted(fixed, key=lambda r: -fixed[r])
            rank = ranked.index("RGB+G+N") + 1
            rgn = (f"{'yes' if rank <= 3 else 'no'}: RGB+G+N ranks {rank} of {len(ranked)} "
                   f"with nvp-fixed ({fixed['RGB+G+N']:.2f}; best {ranked[0]} "
                   f"{fixed[ranked[0]]:.2f})")
        else:
            rgn = "n/a (needs RGB+G+N and another set with nvp-fixed)"
        return geo, nvp, rgn

    ours = check({k: 100 * s.mean for k, s in t.auroc.items()})
    paper = check({k: v[0] for k, v in t.paper.items()
                   if k[0] in t.rows and k[1] in t.cols})
    names = ("Geometry beats RGB alone", "NVP with fixed features is the best method",
             "RGB+G+N is among the best modality sets")
    return [(n, p, o) for n, p, o in zip(names, paper, ours, strict=True)]


def _col_index(method: str) -> int:
    return METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)


def _stage_epochs(method: str, training: Mapping[str, Any]) -> str:
    """``nvp-pre: 30+30``: the epochs of a method's autoencoder and main stages."""
    pre = training.get("pretrain", {}).get("epochs")
    main = training.get("main", {}).get("epochs")
    spec = METHODS.get(method)
    if spec is None or spec.head == "ae":
        return f"{method}: {pre}"
    return f"{method}: {pre}+{main}" if spec.pretrain else f"{method}: {main}"


def settings_rows(t: Table1) -> list[tuple[str, str]]:
    """(name, value) lines describing how the numbers were made."""
    s = t.settings
    runs = t.runs
    per_cell = [v.n for v in t.auroc.values()]
    planned = (len(t.request.get("methods", t.cols)) * len(t.request.get("modalities", t.rows))
               * int(t.request.get("runs", max(per_cell, default=0))))
    epochs = ", ".join(_stage_epochs(m, r["settings"].get("training", {}))
                       for m, r in sorted({r["method"]: r for r in runs}.items(),
                                          key=lambda kv: _col_index(kv[0])))
    out = [
        ("data", f"{s.get('data_root')}: train {', '.join(s.get('train', []))}; test "
                 f"pos {s.get('pos')}, neg {s.get('neg')}"),
        ("preset", str(s.get("preset"))),
        ("epochs (--epochs)", "preset" if s.get("epochs") is None else str(s["epochs"])),
        ("autoencoder epochs (--ae-epochs)",
         "preset" if s.get("ae_epochs") is None else str(s["ae_epochs"])),
        ("epochs per method (pretraining+main)", epochs or "–"),
        ("train limit (--train-limit)",
         "all patches" if s.get("train_limit") is None else str(s["train_limit"])),
        ("seed", str(s.get("seed"))),
        ("runs per cell", (f"{min(per_cell)}–{max(per_cell)}" if per_cell and
                           min(per_cell) != max(per_cell) else str(max(per_cell, default=0)))
         + f" (requested {t.request.get('runs', '?')})"),
        ("finished runs", f"{len(runs)} of {planned} planned"
         + (f"; {len(t.failures)} failed attempts" if t.failures else "")),
    ]
    if runs:
        n_train = sorted({r["n_train"] for r in runs})
        res = runs[0]
        train_h = sum(r["train_s"] or 0 for r in runs) / 3600
        span_h = (max(r["finished_at"] for r in runs)
                  - min(r["started_at"] or r["finished_at"] for r in runs)) / 3600
        out += [
            ("training patches", ", ".join(map(str, n_train))),
            ("training time (sum over runs)", f"{train_h:.2f} h"),
            ("wall time (first start to last finish)", f"{span_h:.2f} h"),
            ("device, torch threads per run",
             ", ".join(sorted({f"{r['settings'].get('device_used')} x"
                               f"{r['settings'].get('threads')}" for r in runs}))),
            ("hosts", ", ".join(sorted({str(r["host"]) for r in runs}))),
            ("anomalynav version", ", ".join(sorted({str(r["version"]) for r in runs}))),
            ("first run", f"{res['method']} {res['modalities']} #{res['run']}"),
        ]
    return out


# ---------------------------------------------------------------------- renderers
def _md_table(t: Table1, metric: str, paper: bool) -> str:
    cells = getattr(t, metric)
    best = t.best(metric)
    head = "| | " + " | ".join(METHOD_TITLES.get(c, c) for c in t.cols) + " |"
    lines = [head, "|---" * (len(t.cols) + 1) + "|"]
    for r in t.rows:
        items = []
        for c in t.cols:
            text = _num(cells.get((r, c)))
            if (r, c) in best:
                text = f"**{text}**"
            if paper and (r, c) in t.paper:
                text += f" ({t.paper[(r, c)][0]:.2f})"
            items.append(text)
        lines.append(f"| {r} | " + " | ".join(items) + " |")
    return "\n".join(lines)


def render_markdown(t: Table1) -> str:
    """Table I, TPR@5%FPR, findings and settings as Markdown."""
    parts = [
        "# Table I: anomaly detection methods x input modalities",
        "",
        "AUROC in %, mean ± standard deviation over runs (one number: a single run); in "
        "parentheses the paper's value (Wellhausen et al. 2020, Table I, 10 runs, sun test "
        "sortie). Bold: the best cell.",
        "",
        _md_table(t, "auroc", paper=True),
        "",
        "## TPR at 5 % FPR",
        "",
        "Share of traversable test patches accepted (in %) when 5 % of untraversable ones are "
        "(the paper reports this only for its incremental study). Bold: the best cell.",
        "",
        _md_table(t, "tpr", paper=False),
        "",
        "## The paper's findings on these numbers",
        "",
        "| finding | paper | ours |",
        "|---|---|---|",
        *(f"| {n} | {p} | {o} |" for n, p, o in findings(t)),
        "",
        "## Settings",
        "",
        "| setting | value |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in settings_rows(t)),
    ]
    if t.failures:
        parts += ["", "## Failed attempts (retried on the next start)", ""]
        parts += [f"- {f['method']} {f['modalities']} #{f['run']}: {f['error']}"
                  for f in t.failures]
    return "\n".join(parts) + "\n"


def _latex_cell(stats: Stats | None, best: bool, paper: tuple[float, float] | None,
                color: bool) -> str:
    if stats is None:
        text = "--"
    elif stats.n == 1:
        text = f"{100 * stats.mean:.2f}"
    else:
        text = f"{100 * stats.mean:.2f}$\\pm${100 * stats.std:.2f}"
    if best:
        text = f"\\textbf{{{text}}}"
    if paper is not None:
        text += f" {{\\scriptsize({paper[0]:.2f})}}"
    if color and stats is not None:
        r, g, b = auroc_rgb(stats.mean)
        text = f"\\cellcolor[rgb]{{{r:.2f},{g:.2f},{b:.2f}}}{text}"
    return text


def _latex_tabular(t: Table1, metric: str, paper: bool, color: bool) -> str:
    cells = getattr(t, metric)
    best = t.best(metric)
    lines = [f"\\begin{{tabular}}{{l|{'c' * len(t.cols)}}}",
             " & " + " & ".join(f"\\textbf{{{METHOD_TITLES.get(c, c)}}}" for c in t.cols)
             + " \\\\ \\hline"]
    for r in t.rows:
        lines.append(f"{r} & " + " & ".join(
            _latex_cell(cells.get((r, c)), (r, c) in best,
                        t.paper.get((r, c)) if paper else None, color) for c in t.cols)
            + " \\\\")
    lines.append("\\end{tabular}")
    return "\n".join(lines)


def render_latex(t: Table1) -> str:
    """Table I and TPR@5%FPR as LaTeX tables (needs ``\\usepackage[table]{xcolor}``)."""
    s = t.settings
    runs = max((v.n for v in t.auroc.values()), default=0)
    limit = "all" if s.get("train_limit") is None else s["train_limit"]
    over = f"up to {runs} runs" if runs > 1 else f"{runs} run"
    caption = (f"AUROC (\\%) of anomaly detection methods and input modalities, mean $\\pm$ "
               f"std over {over}; in parentheses the paper's value. Background: the "
               f"paper's gradient by AUROC; bold: best cell. Settings: preset {s.get('preset')}, "
               f"epochs {s.get('epochs') or 'preset'}, autoencoder epochs "
               f"{s.get('ae_epochs') or 'preset'}, training patches {limit}, seed "
               f"{s.get('seed')}.")
    return "\n".join([
        "% Requires \\usepackage[table]{xcolor} and \\usepackage{graphicx}. Generated by "
        "anomalynav study report.",
        "\\begin{table*}", "\\centering", f"\\caption{{{caption}}}", "\\label{tab:auroc}",
        "\\resizebox{\\textwidth}{!}{%", _latex_tabular(t, "auroc", paper=True, color=True),
        "}", "\\end{table*}", "",
        "\\begin{table*}", "\\centering",
        "\\caption{TPR at 5\\,\\% FPR (\\%), mean $\\pm$ std over runs; bold: best cell.}",
        "\\label{tab:tpr5}", "\\resizebox{\\textwidth}{!}{%",
        _latex_tabular(t, "tpr", paper=False, color=False), "}", "\\end{table*}", ""])


def _html_sections(t: Table1) -> list[Section]:
    def table(metric: str, paper: bool, color: bool) -> Table:
        cells = getattr(t, metric)
        best = t.best(metric)
        rows = []
        for r in t.rows:
            row = [Cell(r)]
            for c in t.cols:
                st = cells.get((r, c))
                text = _num(st)
                if paper and (r, c) in t.paper:
                    text += f" ({t.paper[(r, c)][0]:.2f})"
                row.append(Cell(text, best=(r, c) in best,
                                color=auroc_css(st.mean) if color and st is not None else None))
            rows.append(row)
        return Table(header=["", *(METHOD_TITLES.get(c, c) for c in t.cols)], rows=rows)

    paper_rows = []
    for r in t.rows:
        row = [Cell(r)]
        for c in t.cols:
            p = t.paper.get((r, c))
            row.append(Cell("–" if p is None else f"{p[0]:.2f} ± {p[1]:.2f}",
                            color=None if p is None else auroc_css(p[0] / 100)))
        paper_rows.append(row)
    return [
        Section("Table I: AUROC (%)", text=[
            "Mean ± standard deviation over runs (one number: a single run); in parentheses "
            "the paper's value. Background: the paper's gradient (white at 50, green towards "
            "100, red towards 0); bold: the best cell."],
            table=table("auroc", paper=True, color=True), table_id="table1-auroc"),
        Section("TPR at 5 % FPR (%)", text=[
            "Share of traversable test patches accepted when 5 % of untraversable ones are."],
            table=table("tpr", paper=False, color=False), table_id="table1-tpr"),
        Section("The paper's Table I", text=[
            "Wellhausen et al. 2020, 10 runs, sun test sortie, same gradient."],
            table=Table(header=["", *(METHOD_TITLES.get(c, c) for c in t.cols)],
                        rows=paper_rows), table_id="paper-table1"),
        Section("The paper's findings on these numbers",
                table=Table(header=["finding", "paper", "ours"],
                            rows=[[Cell(n), Cell(p), Cell(o)] for n, p, o in findings(t)]),
                table_id="findings"),
        Section("Settings", table=Table(header=["setting", "value"],
                                        rows=[[Cell(k), Cell(v)] for k, v in settings_rows(t)]),
                table_id="settings"),
        *([Section("Failed attempts", text=[
            f"{f['method']} {f['modalities']} #{f['run']}: {f['error']}"
            for f in t.failures])] if t.failures else []),
    ]


def render_report(study: str | Path, fmt: Format = "md", out: str | Path | None = None) -> str:
    """Render a study folder's results: Table I (or the incremental study's tables).

    Args:
        study: a folder written by ``run_table`` or ``run_incremental``.
        fmt: ``md``, ``latex`` or ``html`` (one self-contained page).
        out: also write the text here (atomically).
    Returns:
        The rendered text.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    out_path = None if out is None else Path(out)
    db = open_study_db(study, must_exist=True)
    try:
        studies = db.studies()
        if _STUDY not in studies and "incremental" in studies:
            return render_incremental(db, fmt, out_path, Path(study))
        t = collect(db)
    finally:
        db.close()
    if fmt == "html":
        text = render_html("anomalynav study: Table I", _html_sections(t), intro=[
            f"Study folder {Path(study).resolve()}: {len(t.runs)} finished runs."])
    else:
        text = render_markdown(t) if fmt == "md" else render_latex(t)
    if out_path is not None:
        with atomic_file(out_path) as tmp:
            tmp.write_text(text, encoding="utf-8")
    return text


__all__ = ["FORMATS", "Stats", "Table1", "collect", "findings", "paper_table1", "render_latex",
           "render_markdown", "render_report"]
