"""The end-to-end demo behind ``make demo``: simulate, extract, train, evaluate, report.

Training data come from ``base`` sorties (park/forest/farm, positives only: footholds);
test data from one ``site`` sortie per condition (positives from footholds, negatives from
the simulator's ground truth). Three models are compared: nvp-fixed on RGB+G+N (the
paper's best), the autoencoder on RGB+G+N, and nvp-fixed on RGB alone. The first model then
maps the sunny site sortie and plans along stretches of the robot's route, checked against
the ground-truth hazard map.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav import __version__
from anomalynav.atomic import atomic_file
from anomalynav.errors import InputError

CONDITIONS = ("sun", "twilight", "rain", "wet", "fire")


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo; the defaults take about 9 minutes on 2 cores (15 is the budget).

    ``map_frames`` frames are simulated for the sunny site sortie (the one that is mapped),
    so that consecutive views overlap; the other conditions get ``site_frames``.
    """

    base_sorties: int = 3
    base_frames: int = 60
    site_frames: int = 50
    map_frames: int = 150
    test_limit: int = 400
    seed: int = 0
    models: tuple[tuple[str, str], ...] = (("nvp-fixed", "RGB+G+N"), ("ae", "RGB+G+N"),
                                           ("nvp-fixed", "RGB"))


class _Timer:
    """Wall time per named stage, for the report."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def model_name(method: str, modalities: str) -> str:
    return f"{method} {modalities}"


#: What the demo writes into its folder (each part atomically): an interrupted demo leaves a
#: subset of these, which a rerun may replace; a folder holding anything else is refused.
DEMO_ENTRIES = frozenset({"sorties", "patches", "sheets", "runs", "infer_site_sun",
                          "map_site_sun", "results.json", "report.html"})


def _check_out(out: Path) -> None:
    """Refuse an output folder that is not the demo's own (absent, empty or an earlier demo)."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is a file, not a demo output folder", out)
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir()
                         if p.name not in DEMO_ENTRIES and not p.name.startswith("."))
        if foreign:
            raise InputError(f"exists and holds files the demo does not write ({foreign[0]}, "
                             "...); refusing to write into it", out)


def run_demo(out: str | Path, config: DemoConfig = DemoConfig(), progress: bool = True
             ) -> Path:
    """Run the whole demo into ``out``; returns the path of ``report.html``."""
    from anomalynav.data.anna import load_anna
    from anomalynav.metrics import evaluate_scores
    from anomalynav.models.detector import Detector
    from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
    from anomalynav.sim import SimSettings, contact_sheet, simulate_sortie

    out = Path(out)
    _check_out(out)
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    sorties, patches = out / "sorties", out / "patches"
    base_names = [f"base_{i}" for i in range(config.base_sorties)]
    site_names = [f"site_{c}" for c in CONDITIONS]

    with timer.stage("simulate"):
        for i, name in enumerate(base_names):
            simulate_sortie(sorties / name, SimSettings(
                world="base", condition="sun", frames=config.base_frames, seed=config.seed + i),
                progress=progress)
        for cond, name in zip(CONDITIONS, site_names, strict=True):
            simulate_sortie(sorties / name, SimSettings(
                world="site", condition=cond, seed=config.seed + 100,
                frames=config.map_frames if cond == "sun" else config.site_frames),
                progress=progress)
    summaries = {}
    with timer.stage("extract"):
        for name in base_names:
            summaries[name] = extract_sortie(sorties / name, patches / name,
                                             ExtractSettings(seed=config.seed),
                                             progress=progress)
        for name in site_names:
            settings = ExtractSettings(negatives="gt", limit=config.test_limit,
                                       seed=config.seed)
            summaries[name] = extract_sortie(sorties / name, patches / name, settings,
                                             progress=progress)
    with timer.stage("contact sheets"):
        sheets = {name: contact_sheet(sorties / name, out / "sheets" / f"{name}.png")
                  for name in [base_names[0], *site_names]}

    results: list[dict] = []
    scores: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {c: {} for c in CONDITIONS}
    test_sets = {}
    runs: dict[str, Path] = {}
    for method, modalities in config.models:
        name = model_name(method, modalities)
        run = runs[name] = out / "runs" / name.replace(" ", "_")
        with timer.stage(f"train {name}"):
            train = load_anna(patches, [f"{b}/pos" for b in base_names], modalities=modalities,
                              progress=progress)
            det = Detector(method=method, modalities=modalities, seed=config.seed)
            det.fit(train, log_dir=None, progress=progress)
            det.save(run)
        with timer.stage("evaluate"):
            for cond, site in zip(CONDITIONS, site_names, strict=True):
                pos = load_anna(patches, [f"{site}/pos"], modalities=modalities,
                                progress=False)
                neg = load_anna(patches, [f"{site}/neg"], modalities=modalities,
                                progress=False)
                test_sets[cond] = (pos, neg)
                s_pos, s_neg = det.score(pos), det.score(neg)
                scores[cond][name] = (s_pos, s_neg)
                results.append({"model": name, "method": method, "modalities": modalities,
                                "condition": cond, **evaluate_scores(s_pos, s_neg),
                                "threshold": float(det.threshold_), "run": str(run)})
                print(f"  {name:<20} {cond:<9} AUROC {results[-1]['auroc']:.3f}  "
                      f"TPR@5%FPR {results[-1]['tpr_at_5fpr']:.3f}", flush=True)

    first = model_name(*config.models[0])
    with timer.stage(f"map and plan ({first}, site sun)"):
        route_map = map_and_plan(runs[first], sorties / "site_sun", out / "map_site_sun",
                                 progress=progress)
    payload = {"version": __version__, "config": asdict(config), "results": results,
               "stage_seconds": timer.seconds, "extraction": summaries,
               "route_map": {k: v for k, v in route_map.items() if k != "figure"}}
    with atomic_file(out / "results.json") as tmp:
        tmp.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    from anomalynav.apps.demo_report import map_section, write_demo_report

    report = write_demo_report(out / "report.html", results=results, scores=scores,
                               test_sets=test_sets, sheets=sheets, timings=timer.seconds,
                               config=config, extra_sections=[map_section(route_map, first)])
    total = sum(timer.seconds.values())
    print(f"demo finished in {total / 60:.1f} min; report: {report.resolve()}")
    return report


ROUTE_SEGMENTS = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9))
"""Stretches of the route to plan along, as fractions of the sortie's frames."""


def map_and_plan(run: Path, sortie_dir: Path, out: Path, progress: bool = True
                 ) -> dict[str, Any]:
    """Map ``sortie_dir`` with the model in ``run``, plan along ``ROUTE_SEGMENTS``, judge.

    The sortie is scored once (an ``anomalynav infer`` folder, ``infer_<site>`` beside
    ``out``, without overlays) and the map fused from those score maps. The robot walked
    the route safely, so two of its poses are joined by a safe path; each plan (unknown and
    anomalous cells impassable, 0.1 m inflation) is compared with the shortest safe path on
    the ground-truth map: length ratio and hazard cells crossed. The map goes to ``out``
    (``anomalynav map`` files) and the first successful plan beside it.
    Returns per-segment results and ``figure`` (PNG bytes of map, truth and that plan).
    """
    from anomalynav.data.artifacts import save_map, save_plan
    from anomalynav.data.sortie import read_sortie
    from anomalynav.pipeline.infer import infer_sortie
    from anomalynav.pipeline.mapping import build_map
    from anomalynav.pipeline.planning import hazard_cells_crossed, plan, truth_shortest_path
    from anomalynav.viz.maps import map_figure

    sortie = read_sortie(sortie_dir)
    scores = out.with_name("infer_" + out.name.removeprefix("map_"))
    infer_sortie(run, sortie_dir, scores, overlays=False, progress=progress)
    tmap = build_map(scores, progress=progress)
    save_map(tmap, out)
    segments: list[dict[str, Any]] = []
    shown = None
    for fa, fb in ROUTE_SEGMENTS:
        a, b = int(fa * len(sortie)), int(fb * len(sortie))
        start, goal = sortie.poses[a, :2, 3], sortie.poses[b, :2, 3]
        truth = truth_shortest_path(sortie.world, start, goal)
        seg: dict[str, Any] = {"frames": [a, b], "start_xy": start.round(2).tolist(),
                               "goal_xy": goal.round(2).tolist(), "truth_m": truth.length}
        try:
            path = plan(tmap, start, goal, inflate_m=0.1)
        except InputError as e:
            seg["failure"] = e.problem
        else:
            seg.update(planned_m=path.length, ratio=path.length / truth.length,
                       hazard_cells=hazard_cells_crossed(path.xy, sortie.world))
            if shown is None:
                shown = (path, truth, seg)
                save_plan(path, tmap, out.with_name(out.name + "_plan"),
                          hazard_truth=sortie.world)
        segments.append(seg)
    figure = map_figure(tmap, hazard_truth=sortie.world,
                        path=shown[0] if shown else None, truth_path=shown[1] if shown else None)
    known = tmap.known
    return {"map": str(out), "cells_known": int(known.sum()), "cells": int(known.size),
            "segments": segments, "shown": shown[2]["frames"] if shown else None,
            "figure": figure}
