"""The demo's HTML report: results table, ROC curves, extreme patches, sheets, timings."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anomalynav.apps.demo_config import DemoConfig
from anomalynav.pipeline.mapping import map_errors_line
from anomalynav.viz.figures import auroc_css, patch_grid, roc_figure
from anomalynav.viz.html import Cell, Figure, Section, Table, write_html

if TYPE_CHECKING:
    from anomalynav.data.patchset import PatchSet


def _by_model_and_condition(results: Sequence[Mapping[str, Any]], conditions: Sequence[str],
                            cell: Callable[[Mapping[str, Any]], Cell | None]) -> Table:
    """One row per model, one column per condition; ``cell`` renders a result ("–" where
    there is none or it gives None)."""
    models = list(dict.fromkeys(r["model"] for r in results))
    by = {(r["model"], r["condition"]): r for r in results}
    rows = []
    for m in models:
        cells = [None if (m, c) not in by else cell(by[m, c]) for c in conditions]
        rows.append([Cell(m), *(Cell("–") if x is None else x for x in cells)])
    return Table(header=["model", *conditions], rows=rows)


def _results_table(results: Sequence[Mapping[str, Any]], conditions: Sequence[str]) -> Table:
    """AUROC / TPR@5%FPR, the best AUROC per condition in bold, coloured as Table I."""
    best = {c: max((r["auroc"] for r in results if r["condition"] == c), default=None)
            for c in conditions}
    return _by_model_and_condition(results, conditions, lambda r: Cell(
        f"{r['auroc']:.3f} / {r['tpr_at_5fpr']:.3f}", best=r["auroc"] == best[r["condition"]],
        color=auroc_css(r["auroc"])))


def _threshold_table(results: Sequence[Mapping[str, Any]], conditions: Sequence[str]
                     ) -> Table:
    """Per model and condition: traversable rejected / untraversable accepted at the model's
    threshold, coloured by the worse of the two (red: a collapsed threshold)."""
    def cell(r: Mapping[str, Any]) -> Cell | None:
        rej, acc = r.get("traversable_rejected"), r.get("untraversable_accepted")
        if rej is None or acc is None:
            return None
        return Cell(f"{100 * rej:.1f} % / {100 * acc:.1f} %",
                    color=auroc_css(1.0 - max(rej, acc)))

    return _by_model_and_condition(results, conditions, cell)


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
    at_threshold = Section(
        "At the models' own thresholds", table=_threshold_table(results, conditions),
        table_id="at-threshold",
        text=["Each cell: traversable patches rejected / untraversable patches accepted, "
              "anomalous meaning a score above the threshold the model set on its own "
              "held-out training footholds. AUROC only ranks: a threshold learned in sun can "
              "reject most ground elsewhere while the ranking holds. Background: the worse "
              "of the two, from green (0 %) to red (100 %)."])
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
                      [table, at_threshold, rocs, extremes, *extra_sections, sheet_sec, times,
                       settings],
                      intro=["A simulated legged robot walks park, forest and farm terrain "
                             "(base sorties); patches where its feet landed are the only "
                             "training data. The models then look at a search-and-rescue "
                             "site under five conditions and flag what they have not seen."])


def map_section(route_map: Mapping[str, Any], model: str) -> Section:
    """The map and planning section: the fused map beside the ground truth, and a table of
    the planned route stretches (length against the shortest safe path, hazards crossed)."""
    rows = []
    for seg in route_map["segments"]:
        a, b = seg["frames"]
        head = [Cell(f"frame {a} → {b}"), Cell(f"{seg['truth_m']:.1f}")]
        if "failure" in seg:
            rows.append([*head, Cell("no path"), Cell("–"), Cell(seg["failure"])])
            continue
        ok = seg["hazard_cells"] == 0 and seg["ratio"] <= 1.3
        rows.append([*head, Cell(f"{seg['planned_m']:.1f}"), Cell(f"{seg['ratio']:.2f}"),
                     Cell(str(seg["hazard_cells"]), color=auroc_css(1.0 if ok else 0.0))])
    shown = route_map["shown"]
    caption = (f"left: ground-truth hazards; right: P(traversable) fused from {model}'s "
               "score maps (grey: never observed). "
               + (f"Path: frame {shown[0]} → {shown[1]} (solid: planned on the fused map; "
                  "dashed: shortest safe path on the ground truth)." if shown else
                  "No stretch could be planned on this map."))
    return Section(
        "From score maps to a map and a path (site, sun)",
        text=[f"Every frame's dense anomaly scores are projected to 3D with depth and pose "
              f"and fused per 0.1 m cell (log-odds, see docs/mapping.md); "
              f"{route_map['cells_known']} of {route_map['cells']} cells were observed. "
              "Between poses of the robot's own route (which is safe), a least-cost path is "
              "planned with unknown and anomalous cells impassable and 0.1 m inflation, and "
              "checked against the ground-truth hazard map. The map (PNG, arrays, nav2 YAML) "
              f"is in {Path(route_map['map']).name}/, the shown plan beside it.",
              *([f"The map's decisions {map_errors_line(route_map['errors'])}."]
                if route_map.get("errors", {}).get("observed_cells") else [])],
        table=Table(["route stretch", "shortest safe (m)", "planned (m)", "ratio",
                     "hazard cells crossed"], rows),
        table_id="planning", figures=[Figure(route_map["figure"], caption)])


def navigate_section(result: Mapping[str, Any], figure: bytes, model: str) -> Section:
    """The closed-loop section: where the robot walked, judged by where its feet landed."""
    ok = result["reached"] and result["hazard_footholds"] == 0
    ratio = result["length_ratio"]
    hazards = result["hazard_footholds_by_class"]
    rows = [[Cell(result["outcome"] + (f" ({result['detail']})" if result["detail"] else ""),
                  color=auroc_css(1.0 if result["reached"] else 0.0)),
             Cell(f"{result['path_length_m']:.1f}"),
             Cell("–" if result["shortest_safe_m"] is None
                  else f"{result['shortest_safe_m']:.1f}"),
             Cell("–" if ratio is None else f"{ratio:.2f}"),
             Cell(f"{result['hazard_footholds']} of {result['footholds']}"
                  + (" (" + ", ".join(f"{k}: {v}" for k, v in hazards.items()) + ")"
                     if hazards else ""),
                  color=auroc_css(1.0 if result["hazard_footholds"] == 0 else 0.0)),
             Cell(str(result["frames"])), Cell(f"{result['sim_time_s']:.0f}"),
             Cell(f"{result['wall_s']:.0f}")]]
    verdict = ("It reached the goal without a single foothold on a hazard." if ok else
               "It did not reach the goal safely: " + (
                   f"{result['outcome']} ({result['detail']})" if not result["reached"]
                   else f"{result['hazard_footholds']} footholds landed on hazards") + ".")
    start, goal = result["start_xy"], result["goal_xy"]
    return Section(
        "Closed loop: navigating the site (sun)",
        text=[f"anomalynav navigate: the robot starts at ({start[0]:.1f}, {start[1]:.1f}) m "
              f"with nothing but 1.2 m of ground around it known, and is sent to "
              f"({goal[0]:.1f}, {goal[1]:.1f}) m. Every second it renders a frame, scores it "
              f"with {model}, fuses it into its map with the footholds it has placed, plans "
              "on the map as its footprint sees it (uncertain ground costs more, confident "
              "anomalies are lethal, unknown ground costs 3 per metre and is only stepped on "
              "once observed) and walks on. Its footholds are judged against the simulator's "
              f"ground truth. {verdict} Folder: {Path(result['folder']).name}/ (the sortie "
              "it walked, its map, path.csv, navigate.json)."],
        table=Table(["outcome", "walked (m)", "shortest safe (m)", "ratio",
                     "footholds on hazards", "frames", "sim time (s)", "wall time (s)"],
                    rows),
        table_id="navigate",
        figures=[Figure(figure, "left: ground-truth hazards; right: the robot's final map; "
                                "solid: the path it walked; dashed: the shortest safe path "
                                "on the ground truth")])


def export_section(result: Mapping[str, Any], model: str) -> Section:
    """The deployment section: the ONNX export of ``model`` scored against torch."""
    a = result["pixel_auroc"]
    return Section(
        "On the robot: the exported model",
        text=[f"anomalynav export-model wrote {model} as one ONNX graph "
              f"({Path(result['model']).name}, threshold and pre-processing in its metadata). "
              f"Every {result['every']}th frame of the sunny site sortie scored with torch and "
              f"with ONNX Runtime (no torch): pixel AUROC {a['torch']:.6f} and "
              f"{a['onnxruntime']:.6f}, a difference of {result['difference']:.1e}."])


def online_section(result: Mapping[str, Any], model: str) -> Section:
    """The learning-while-walking section: AUROC over time on a walk whose light changes."""
    names = list(result["overall"])

    def cell(v: float | None) -> Cell:
        return Cell("–") if v is None else Cell(f"{v:.3f}", color=auroc_css(v))

    rows = [[Cell(r["condition"]), Cell(f"{r['frames'][0]}-{r['frames'][1]}"),
             *(cell(r[n]) for n in names)] for r in result["spans"]]
    rows.append([Cell("whole walk"), Cell(f"0-{result['frames'] - 1}"),
                 *(cell(result["overall"][n]) for n in names)])
    return Section(
        "Learning while walking: a walk whose light changes",
        text=[f"The site is walked once while the light goes from sun to twilight to rain "
              f"({result['frames']} frames at 424x240). Every frame is scored by the "
              f"{model} model trained on the sunny base sorties as it is (frozen), by "
              f"anomalynav online starting from it (adapted: the Gaussian refits from the "
              f"footholds that follow each frame, {result['refits']['adapted']} refits) "
              f"and by anomalynav online from scratch (unknown until its first footholds). "
              "Pixel AUROC over the labelled pixels 0.3-4 m away (the map's range); the "
              "labels are read only here, never by the learner."],
        table=Table(["condition", "frames", *names], rows), table_id="online",
        figures=[Figure(result["figure"], f"pixel AUROC over windows of {result['window']} "
                                          "frames; vertical lines: the light changes")])
