"""The demo report is one self-contained HTML file that a browser renders with its images."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import cv2
import numpy as np
from browser import render
from synthetic import make_patches

from anomalynav.apps.demo_config import DemoConfig
from anomalynav.apps.demo_report import (
    export_section,
    map_section,
    navigate_section,
    online_section,
    write_demo_report,
)
from anomalynav.viz.figures import auroc_css

THRESHOLD = 1.0


def _fake_inputs(tmp: Path) -> dict:
    rng = np.random.default_rng(0)
    conditions = ["sun", "rain"]
    models = ["nvp-fixed RGB+G+N", "nvp-fixed RGB"]
    scores, results = {}, []
    for c in conditions:
        scores[c] = {}
        for k, m in enumerate(models):
            pos, neg = rng.normal(0, 1, 40), rng.normal(2 - k, 1, 40)
            scores[c][m] = (pos, neg)
            results.append({"model": m, "condition": c, "auroc": 0.9 - 0.2 * k,
                            "tpr_at_5fpr": 0.5 - 0.2 * k, "n_pos": 40, "n_neg": 40,
                            "threshold": THRESHOLD,
                            "traversable_rejected": float(np.mean(pos > THRESHOLD)),
                            "untraversable_accepted": float(np.mean(neg <= THRESHOLD))})
    test = (make_patches(40, "flat", seed=1), make_patches(40, "wall", seed=2))
    sheet = tmp / "sheet.png"
    cv2.imwrite(str(sheet), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    route_map = {"map": str(tmp / "map_site_sun"), "cells_known": 50, "cells": 100,
                 "shown": [15, 45], "figure": sheet.read_bytes(),
                 "errors": {"observed_cells": 40, "free_untraversable": 0.075,
                            "hazard_traversable": 0.25},
                 "segments": [{"frames": [15, 45], "truth_m": 19.68, "planned_m": 21.06,
                               "ratio": 1.07, "hazard_cells": 0},
                              {"frames": [45, 75], "truth_m": 15.3,
                               "failure": "no path: the goal cannot be reached"}]}
    return {"results": results, "scores": scores,
            "test_sets": dict.fromkeys(conditions, test), "sheets": {"site_sun": sheet},
            "timings": {"simulate": 1.0, "train": 2.0}, "config": DemoConfig(),
            "extra_sections": [map_section(route_map, models[0]),
                               navigate_section(_navigation(tmp), sheet.read_bytes(),
                                                models[0]),
                               export_section({"model": str(tmp / "onnx" / "m.onnx"),
                                               "every": 5, "difference": 6.8e-9,
                                               "pixel_auroc": {"torch": 0.8945571557,
                                                               "onnxruntime": 0.8945571625}},
                                              "nvp-fixed RGB+G+N"),
                               online_section(_online(sheet.read_bytes()), "gauss RGB+G+N")]}


def _online(figure: bytes) -> dict:
    spans = [{"condition": "sun", "frames": [0, 39], "frozen": 0.99, "adapted": 0.995,
              "from scratch": None},
             {"condition": "rain", "frames": [40, 79], "frozen": 0.8123, "adapted": 0.9871,
              "from scratch": 0.97}]
    return {"frames": 80, "window": 10, "spans": spans, "refits": {"adapted": 77},
            "overall": {"frozen": 0.9, "adapted": 0.99, "from scratch": 0.98},
            "figure": figure}


def _navigation(tmp: Path) -> dict:
    return {"reached": False, "outcome": "stuck", "detail": "did not move for 8 frames",
            "path_length_m": 23.44, "shortest_safe_m": 36.1, "length_ratio": None,
            "footholds": 166, "hazard_footholds": 2,
            "hazard_footholds_by_class": {"mud": 2}, "frames": 44, "sim_time_s": 43.0,
            "wall_s": 120.0, "start_xy": [4.2, 6.1], "goal_xy": [34.5, 25.5],
            "folder": str(tmp / "navigate_site_sun")}


def test_report_is_self_contained_and_renders(tmp_path: Path) -> None:
    inputs = _fake_inputs(tmp_path)
    path = write_demo_report(tmp_path / "report.html", **inputs)
    html = path.read_text()
    assert "src=\"http" not in html and "href=\"http" not in html, "external resource"
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    assert len(images) == 2 + 2 + 1 + 1 + 1 + 1  # ROCs, patch grids, map, navigate, online,
    # one sheet
    for data in images:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0

    dom, shot = render(path, tmp_path)
    assert '<table id="results">' in dom
    assert "pixel AUROC 0.894557 and 0.894557, a difference of 6.8e-09" in dom
    assert "0.900 / 0.500" in dom and "0.700 / 0.300" in dom
    assert '<table id="at-threshold">' in dom  # the rates at the models' own thresholds
    for scores in inputs["scores"].values():
        for pos, neg in scores.values():  # counted by hand: 40 scores each
            rejected = sum(1 for v in pos if v > THRESHOLD) / 40
            accepted = sum(1 for v in neg if v <= THRESHOLD) / 40
            assert f"{100 * rejected:.1f} % / {100 * accepted:.1f} %" in dom
    assert dom.count("<img") == len(images)
    assert '<table id="planning">' in dom
    assert "frame 15 → 45" in dom and "21.1" in dom and "1.07" in dom
    assert "no path: the goal cannot be reached" in dom
    assert ("against the world's truth (40 observed cells): traversable rejected 7.5 % of free "
            "cells (untraversable on the map), untraversable accepted 25.0 % of hazard") in dom
    assert '<table id="navigate">' in dom
    assert "stuck (did not move for 8 frames)" in dom and "2 of 166 (mud: 2)" in dom
    assert "did not reach the goal safely" in dom
    assert '<table id="online">' in dom and "77 refits" in dom
    assert "0.812" in dom and "0.987" in dom and "whole walk" in dom
    screenshot = cv2.imread(str(shot))
    assert screenshot is not None and screenshot.std() > 5, "blank page"


def test_gradient_matches_the_papers_table() -> None:
    # (AUROC, the paper's \\cellcolor[rgb]) pairs from Table I
    for auroc, paper in [(0.9514, (0.10, 0.70, 0.10)), (0.1855, (1.00, 0.69, 0.69)),
                         (0.4972, (1.00, 1.00, 1.00)), (0.7352, (0.53, 0.84, 0.53))]:
        ours = [int(v) for v in auroc_css(auroc)[4:-1].split(",")]
        assert np.allclose(ours, np.array(paper) * 255, atol=6), (auroc, ours)
