"""The paper's incremental study (Section IV-D, Fig. 5): more training data, condition by condition.

Step 0 trains on the base set; step k on the base set plus the first k added sets
(cumulative). Every step is tested on every test condition. The report has one ROC figure
per condition (one curve per step, the dashed 5 % FPR line, as Fig. 5) and AUROC and
TPR@5%FPR tables (rows: steps, columns: conditions).

Works on ANNA's ``data/incremental`` layout as it is::

    run_incremental(IncrementalSettings(
        data_root="data/incremental", base="train/base",
        add=("train/wangen_sun_1_pos", "train/wangen_twilight_2_pos", "train/wangen_rain_2_pos"),
        test={"sun": ("val/wangen_sun_3_pos", "val/wangen_sun_3_neg"), ...},
        out="study-incremental", training=TrainConfig(epochs=10, ae_epochs=10)))

and on sorties extracted by this package (``extract_sortie`` writes ``<out>/pos`` and
``<out>/neg``): a training folder with ``pos/`` and ``neg/`` stands for its ``pos/``, and a
test condition may be given as one extracted folder (``parse_test_specs(["sun=site_sun"])``).

The paper used RGB+D with nvp-fixed for this study, ~500 patches per set and 10 epochs;
``modalities`` defaults to RGB+G+N (the best set of Table I).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav import __version__
from anomalynav.atomic import atomic_file
from anomalynav.errors import InputError
from anomalynav.experiments.db import ResultsDB, check_study_out, open_study_db
from anomalynav.experiments.driver import print_summary, run_study_grid
from anomalynav.experiments.grid import RunKey, derive_seed
from anomalynav.experiments.runner import (
    DataSpec,
    RunTask,
    TestSpec,
    TrainConfig,
    check_folders,
    load_data,
    training_folder,
)
from anomalynav.experiments.settings import IncrementalSettings
from anomalynav.metrics import FPR_TARGET
from anomalynav.viz.figures import auroc_css, roc_figure
from anomalynav.viz.html import Cell, Figure, Section, Table, render_html

STUDY = "incremental"
COMPARE = ("kind", "base", "test", "preset", "epochs", "ae_epochs", "train_limit", "seed")


def parse_test_specs(specs: Sequence[str]) -> dict[str, tuple[str, str]]:
    """``COND=POS,NEG`` (two folders) or ``COND=FOLDER`` (``FOLDER/pos``, ``FOLDER/neg``).

    Returns {condition: (pos folder, neg folder)} in the given order; InputError on a
    malformed or repeated condition.
    """
    out: dict[str, tuple[str, str]] = {}
    for spec in specs:
        cond, sep, rest = spec.partition("=")
        cond = cond.strip()
        parts = [p.strip() for p in rest.split(",") if p.strip()]
        if not sep or not cond or len(parts) not in (1, 2):
            raise InputError(f"--test {spec!r}: expected COND=POS,NEG or COND=FOLDER "
                             "(an extracted sortie with pos/ and neg/)")
        if cond in out:
            raise InputError(f"--test: condition {cond!r} given twice")
        if len(parts) == 1:
            parts = [f"{parts[0].rstrip('/')}/pos", f"{parts[0].rstrip('/')}/neg"]
        out[cond] = (parts[0], parts[1])
    if not out:
        raise InputError("no test condition given (--test COND=POS,NEG)")
    return out


def _variant(step: int, folders: Sequence[str]) -> str:
    return f"{step:02d}:" + "+".join(folders)


def _step_label(variant: str) -> str:
    """``00:train/base`` -> ``base``; ``02:a+b+c`` -> ``+ c`` (the set added at this step)."""
    step, _, folders = variant.partition(":")
    names = [f[: -len("/pos")] if f.endswith("/pos") else f for f in folders.split("+")]
    last = names[-1].rstrip("/").rsplit("/", 1)[-1]
    return f"base ({last})" if int(step) == 0 else f"+ {last}"


def run_incremental(settings: IncrementalSettings) -> Path:
    """Train on ``base``, then on base + each set of ``add`` cumulatively; test on every condition.

    Writes results.sqlite, incremental.md / .html and figures/ into the study folder, which
    it returns. Every check runs before the study folder is made.
    """
    s = settings
    root = s.data_root
    check_folders(root, [s.base, *s.add, *(f for pair in s.test.values() for f in pair)])
    folders = [training_folder(root, f) for f in [s.base, *s.add]]
    tests = tuple(TestSpec(c, p, n) for c, (p, n) in s.test.items())
    out = check_study_out(s.out)
    record = {"kind": STUDY, "data_root": str(root), "base": folders[0], "add": folders[1:],
              "test": {c: list(v) for c, v in s.test.items()}, **s.recorded(),
              "version": __version__}
    specs = []
    for k in range(len(folders)):
        spec = DataSpec(root=str(root), train=tuple(folders[: k + 1]), tests=tests,
                        train_limit=s.train_limit, limit_per_folder=True, limit_seed=s.seed)
        load_data(spec)  # fail on bad files before the study folder or a worker starts
        specs.append(spec)
    db = open_study_db(out)
    try:
        db.ensure_study(STUDY, record, COMPARE)
        db.set_meta(f"request:{STUDY}", json.dumps(
            {"method": s.method, "modalities": s.modalities, "runs": s.runs,
             "add": folders[1:]}))

        def tasks(config: TrainConfig) -> list[RunTask]:
            return [RunTask(key=RunKey(STUDY, _variant(k, spec.train), s.method, s.modalities, r),
                            seed=derive_seed(s.seed, s.method, s.modalities, r,
                                             _variant(k, spec.train)),
                            data=spec, config=config)
                    for r in range(s.runs) for k, spec in enumerate(specs)]

        summary = run_study_grid(db, s, tasks, desc="incremental")
        render_incremental(db, "md", out / "incremental.md", out)
        render_incremental(db, "html", out / "incremental.html", out)
    finally:
        db.close()
    if s.progress:
        print_summary(summary, out)
        print(f"report: {out / 'incremental.html'}", file=sys.stderr)
    return out


# ---------------------------------------------------------------------- report
def _collect(db: ResultsDB) -> dict[str, Any]:
    results = db.results(STUDY, scores=True)
    if not results:
        raise InputError("the incremental study has no finished runs yet", db.path)
    settings = db.study_settings(STUDY) or {}
    conds = list(settings.get("test", {})) or list(dict.fromkeys(r["test"] for r in results))
    models = list(dict.fromkeys((r["method"], r["modalities"]) for r in results))
    steps = sorted({r["variant"] for r in results})
    cells: dict[tuple[tuple[str, str], str, str], list[dict[str, Any]]] = {}
    for r in results:
        cells.setdefault(((r["method"], r["modalities"]), r["variant"], r["test"]), []).append(r)
    return {"settings": settings, "conds": conds, "models": models, "steps": steps,
            "cells": cells}


def _stat(rows: list[dict[str, Any]] | None, metric: str) -> tuple[float, float, int] | None:
    if not rows:
        return None
    v = np.array([r[metric] for r in rows], dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def _text(st: tuple[float, float, int] | None) -> str:
    if st is None:
        return "–"
    return f"{100 * st[0]:.2f}" if st[2] == 1 else f"{100 * st[0]:.2f} ± {100 * st[1]:.2f}"


def _row_label(model: tuple[str, str], step: str, several: bool) -> str:
    return f"{model[0]} {model[1]}: {_step_label(step)}" if several else _step_label(step)


def _figures(c: dict[str, Any], folder: Path) -> dict[str, Path]:
    """One ROC PNG per condition (run 0 of each step), written to ``folder``."""
    paths = {}
    several = len(c["models"]) > 1
    for cond in c["conds"]:
        curves = {}
        for model in c["models"]:
            for step in c["steps"]:
                rows = sorted(c["cells"].get((model, step, cond), []), key=lambda r: r["run"])
                if rows:
                    st = _stat(rows, "auroc")
                    assert st is not None
                    name = (f"{_row_label(model, step, several)} (AUROC {100 * st[0]:.1f}, "
                            f"run {rows[0]['run']})")
                    curves[name] = (rows[0]["scores_pos"], rows[0]["scores_neg"])
        if not curves:
            continue
        png = roc_figure(curves, f"{cond}: ROC by training set")
        path = folder / f"roc_{''.join(ch if ch.isalnum() else '_' for ch in cond)}.png"
        with atomic_file(path) as tmp:
            tmp.write_bytes(png)
        paths[cond] = path
    return paths


def render_incremental(db: ResultsDB, fmt: str, out: Path | None, study_dir: Path) -> str:
    """The incremental study's tables and ROC figures (written to ``study_dir/figures``)."""
    c = _collect(db)
    figs = _figures(c, study_dir / "figures")
    several = len(c["models"]) > 1
    s = c["settings"]
    rows = [(m, st) for m in c["models"] for st in c["steps"]]

    def stats(metric: str) -> list[list[tuple[float, float, int] | None]]:
        return [[_stat(c["cells"].get((m, st, cond)), metric) for cond in c["conds"]]
                for m, st in rows]

    auroc, tpr = stats("auroc"), stats("tpr_at_5fpr")
    labels = [_row_label(m, st, several) for m, st in rows]
    model = ", ".join(f"{m} {ms}" for m, ms in c["models"])
    info = (f"{model}; trained on {s.get('base')} then adding "
            f"{', '.join(s.get('add', [])) or 'nothing'} cumulatively; preset {s.get('preset')}, "
            f"epochs {s.get('epochs') or 'preset'}, autoencoder epochs "
            f"{s.get('ae_epochs') or 'preset'}, train limit per folder "
            f"{s.get('train_limit') or 'none'}, seed {s.get('seed')}.")
    if fmt == "html":
        def table(st: list[list[tuple[float, float, int] | None]], color: bool) -> Table:
            return Table(header=["training set", *c["conds"]], rows=[
                [Cell(lab), *(Cell(_text(x), color=auroc_css(x[0]) if color and x else None)
                              for x in row)] for lab, row in zip(labels, st, strict=True)])

        sections = [
            Section("AUROC (%) by training set and test condition", text=[info],
                    table=table(auroc, True), table_id="incremental-auroc"),
            Section(f"TPR at {100 * FPR_TARGET:.0f} % FPR (%)", table=table(tpr, False),
                    table_id="incremental-tpr"),
            Section("ROC curves (as the paper's Fig. 5)", figures=[
                Figure(p.read_bytes(), f"{cond}: one curve per training set; dashed: 5 % FPR")
                for cond, p in figs.items()]),
        ]
        text = render_html("anomalynav study: incremental learning", sections)
    elif fmt == "latex":
        def tab(st: list[list[tuple[float, float, int] | None]]) -> str:
            body = [f"{lab} & " + " & ".join(_text(x).replace(" ± ", "$\\pm$") for x in row)
                    + " \\\\" for lab, row in zip(labels, st, strict=True)]
            return "\n".join([f"\\begin{{tabular}}{{l|{'c' * len(c['conds'])}}}",
                              "training set & " + " & ".join(c["conds"]) + " \\\\ \\hline",
                              *body, "\\end{tabular}"])
        text = "\n".join(["% Generated by anomalynav study report.", "% AUROC (%)", tab(auroc),
                          "", "% TPR at 5 % FPR (%)", tab(tpr), ""])
    else:
        base = out.parent if out is not None else study_dir

        def rel(p: Path) -> str:
            try:
                return p.resolve().relative_to(base.resolve()).as_posix()
            except ValueError:
                return str(p.resolve())

        def tab(st: list[list[tuple[float, float, int] | None]]) -> list[str]:
            return ["| training set | " + " | ".join(c["conds"]) + " |",
                    "|---" * (len(c["conds"]) + 1) + "|",
                    *(f"| {lab} | " + " | ".join(_text(x) for x in row) + " |"
                      for lab, row in zip(labels, st, strict=True))]
        text = "\n".join([
            "# Incremental learning", "", info, "", "## AUROC (%)", "", *tab(auroc), "",
            "## TPR at 5 % FPR (%)", "", *tab(tpr), "", "## ROC curves", "",
            *(f"![{cond}]({rel(p)})" for cond, p in figs.items()), ""])
    if out is not None:
        with atomic_file(out) as tmp:
            tmp.write_text(text, encoding="utf-8")
    return text


__all__ = ["parse_test_specs", "render_incremental", "run_incremental"]
