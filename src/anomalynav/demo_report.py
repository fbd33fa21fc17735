"""The demo's HTML report: results table, ROC curves, extreme patches, sheets, timings."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anomalynav.report import (
    Cell,
    Figure,
    Section,
    Table,
    auroc_color,
    patch_grid,
    roc_figure,
    write_html,
)

if TYPE_CHECKING:
    from anomalynav.data.patchset import PatchSet
    from anomalynav.demo import DemoConfig


def _results_table(results: Sequence[Mapping[str, Any]], conditions: Sequence[str]) -> Table:
    models = list(dict.fromkeys(r["model"] for r in results))
    by = {(r["model"], r["condition"]): r for r in results}
    best = {c: max((by[m, c]["auroc"] for m in models if (m, c) in by), default=None)
            for c in conditions}
    rows = []
    for m in models:
        row = [Cell(m)]
        for c in conditions:
            r = by.get((m, c))
            if r is None:
                row.append(Cell("–"))
                continue
            row.append(Cell(f"{r['auroc']:.3f} / {r['tpr_at_5fpr']:.3f}",
                            best=r["auroc"] == best[c], color=auroc_color(r["auroc"])))
        rows.append(row)
    return Table(header=["model", *conditions], rows=rows)


def _extremes(scores: tuple[np.ndarray, np.ndarray], test: tuple[PatchSet, PatchSet],
              k: int = 16) -> tuple[bytes, bytes]:
    pos, neg = test
    s = np.concatenate(scores)
    rgb = np.concatenate([pos.rgb, neg.rgb])
    trav = np.concatenate([np.ones(len(pos), bool), np.zeros(len(neg), bool)])
    order = np.argsort(s, kind="stable")
    low, high = order[:k], order[::-1][:k]
    return patch_grid(rgb[low], trav[low]), patch_grid(rgb[high], trav[high])


def write_demo_report(path: str | Path, *, results: Sequence[Mapping[str, Any]],
                      scores: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]],
                      test_sets: Mapping[str, tuple[PatchSet, PatchSet]],
                      sheets: Mapping[str, Path], timings: Mapping[str, float],
                      config: DemoConfig, extra_sections: Sequence[Section] = ()) -> Path:
    """Write the self-contained demo report to ``path``."""
    conditions = list(scores)
    models = list(dict.fromkeys(r["model"] for r in results))
    table = Section(
        "Anomaly detection on the site sorties", table=_results_table(results, conditions),
        table_id="results",
        text=["Each cell: AUROC / TPR at 5 % FPR (traversable = positive class); the best "
              "AUROC per condition in bold; background from red (0) over white (0.5) to green "
              "(1), as in the paper's Table I. Trained on the base sorties' footholds only; "
              "thresholds and epochs never see test data."])
    rocs = Section("ROC curves", text=["One panel per test condition, dashed line at 5 % FPR."],
                   figures=[Figure(roc_figure(scores[c], f"{c}"), f"ROC, {c}")
                            for c in conditions])
    best_model = models[0]
    sun = conditions[0]
    low, high = _extremes(scores[sun][best_model], test_sets[sun])
    extremes = Section(
        f"Most normal and most anomalous test patches ({best_model}, {sun})",
        text=["Frame colour: green = traversable ground truth, red = untraversable."],
        figures=[Figure(low, "16 lowest scores (most normal)"),
                 Figure(high, "16 highest scores (most anomalous)")])
    sheet_sec = Section("The sorties", text=["RGB with the footholds it sees, depth, "
                                             "ground-truth labels and hazard classes."],
                        figures=[Figure(Path(p).read_bytes(), name)
                                 for name, p in sheets.items()])
    total = sum(timings.values())
    time_rows = [[Cell(k), Cell(f"{v:.1f}")] for k, v in timings.items()]
    time_rows.append([Cell("total"), Cell(f"{total:.1f}", best=True)])
    times = Section("How long each stage took", table=Table(["stage", "seconds"], time_rows),
                    table_id="timings")
    settings = Section("Settings", text=[", ".join(f"{k}={v}" for k, v in asdict(config).items())])
    return write_html(path, "anomalynav demo: safe terrain from footsteps",
                      [table, rocs, extremes, *extra_sections, sheet_sec, times, settings],
                      intro=["A simulated legged robot walks park, forest and farm terrain "
                             "(base sorties); patches where its feet landed are the only "
                             "training data. The models then look at a search-and-rescue "
                             "site under five conditions and flag what they have not seen."])
