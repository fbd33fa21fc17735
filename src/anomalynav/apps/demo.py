"""The end-to-end demo behind ``make demo``: simulate, extract, train, evaluate, report.

Training data come from ``base`` sorties (park/forest/farm, positives only: footholds);
test data from one ``site`` sortie per condition (positives from footholds, negatives from
the simulator's ground truth). Three models are compared on RGB+G+N: ae-gauss (the
default), nvp-fixed (the paper's best) and gauss (the trivial baseline). The first model then
maps the sunny site sortie and plans along stretches of the robot's route, checked against
the ground-truth hazard map.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav import __version__
from anomalynav.apps.demo_config import CONDITIONS, DemoConfig
from anomalynav.apps.demo_online import online_walk
from anomalynav.apps.demo_report import (
    export_section,
    map_section,
    navigate_section,
    online_section,
    write_demo_report,
)
from anomalynav.atomic import atomic_file
from anomalynav.data.anna import load_anna
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError
from anomalynav.metrics import evaluate_scores
from anomalynav.models.detector import Detector
from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
from anomalynav.sim import SimSettings, contact_sheet, simulate_sortie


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
    """A model's name in the demo's output: ``nvp-fixed RGB+G+N``."""
    return f"{method} {modalities}"


#: The folder of the exported ONNX model.
ONNX_FOLDER = "onnx"
#: What the demo writes into its folder (each part atomically): an interrupted demo leaves a
#: subset of these, which a rerun may replace; a folder holding anything else is refused.
DEMO_ENTRIES = frozenset({"sorties", "patches", "sheets", "runs", "infer_site_sun",
                          "map_site_sun", "map_site_sun_plan", "navigate_site_sun",
                          ONNX_FOLDER, "results.json", "report.html"})


def check_out_folder(out: Path) -> None:
    """Refuse an output folder that is not the demo's own (absent, empty or an earlier demo)."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is a file, not a demo output folder", out)
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir()
                         if p.name not in DEMO_ENTRIES and not p.name.startswith("."))
        if foreign:
            raise InputError(f"exists and holds files the demo does not write ({foreign[0]}, "
                             "...); refusing to write into it", out)


@dataclass
class DemoRun:
    """One demo in progress: where it writes, and what its steps have produced so far."""

    out: Path
    config: DemoConfig
    progress: bool
    timer: _Timer = field(default_factory=_Timer)
    #: extraction summary per sortie name
    summaries: dict[str, Any] = field(default_factory=dict)
    #: contact sheet PNG per sortie name
    sheets: dict[str, Path] = field(default_factory=dict)
    #: one row per (model, condition): metrics, threshold, run folder
    results: list[dict] = field(default_factory=list)
    #: condition -> model name -> (traversable scores, untraversable scores), float arrays
    scores: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = field(
        default_factory=lambda: {c: {} for c in CONDITIONS})
    #: condition -> (traversable, untraversable) test patches (the last model's modalities)
    test_sets: dict[str, tuple[PatchSet, PatchSet]] = field(default_factory=dict)
    #: model name -> its run folder
    runs: dict[str, Path] = field(default_factory=dict)

    @property
    def sorties(self) -> Path:
        """Folder of the simulated sorties."""
        return self.out / "sorties"

    @property
    def patches(self) -> Path:
        """Folder of the extracted patches (one subfolder per sortie)."""
        return self.out / "patches"

    @property
    def base_names(self) -> list[str]:
        """Names of the training sorties: ``base_0``, ``base_1``, ..."""
        return [f"base_{i}" for i in range(self.config.base_sorties)]

    @property
    def site_names(self) -> list[str]:
        """Names of the test sorties, one per condition: ``site_sun``, ..."""
        return [f"site_{c}" for c in CONDITIONS]


def _simulate(d: DemoRun) -> None:
    """Simulate the base sorties (training) and one site sortie per condition (testing)."""
    config, progress = d.config, d.progress
    with d.timer.stage("simulate"):
        for i, name in enumerate(d.base_names):
            simulate_sortie(d.sorties / name, SimSettings(
                world="base", condition="sun", frames=config.base_frames, seed=config.seed + i),
                progress=progress)
        for cond, name in zip(CONDITIONS, d.site_names, strict=True):
            simulate_sortie(d.sorties / name, SimSettings(
                world="site", condition=cond, seed=config.seed + 100,
                frames=config.map_frames if cond == "sun" else config.site_frames),
                progress=progress)


def _extract(d: DemoRun) -> None:
    """Extract foothold patches (base: positives only; site: ground-truth negatives too)
    and draw the contact sheets."""
    config, progress, sorties, patches = d.config, d.progress, d.sorties, d.patches
    with d.timer.stage("extract"):
        for name in d.base_names:
            d.summaries[name] = extract_sortie(sorties / name, patches / name,
                                               ExtractSettings(seed=config.seed),
                                               progress=progress)
        for name in d.site_names:
            settings = ExtractSettings(negatives="gt", limit=config.test_limit,
                                       seed=config.seed)
            d.summaries[name] = extract_sortie(sorties / name, patches / name, settings,
                                               progress=progress)
    with d.timer.stage("contact sheets"):
        d.sheets = {name: contact_sheet(sorties / name, d.out / "sheets" / f"{name}.png")
                    for name in [d.base_names[0], *d.site_names]}


def _train(d: DemoRun, method: str, modalities: str) -> Detector:
    """Train one model on the base sorties' footholds and save it under ``runs/``."""
    name = model_name(method, modalities)
    run = d.runs[name] = d.out / "runs" / name.replace(" ", "_")
    with d.timer.stage(f"train {name}"):
        train = load_anna(d.patches, [f"{b}/pos" for b in d.base_names], modalities=modalities,
                          progress=d.progress)
        det = Detector(method=method, modalities=modalities, seed=d.config.seed)
        det.fit(train, log_dir=None, progress=d.progress)
        det.save(run)
    return det


def _evaluate(d: DemoRun, det: Detector, method: str, modalities: str) -> None:
    """Score every site sortie's test patches with ``det``; record and print the metrics."""
    name = model_name(method, modalities)
    with d.timer.stage("evaluate"):
        for cond, site in zip(CONDITIONS, d.site_names, strict=True):
            pos = load_anna(d.patches, [f"{site}/pos"], modalities=modalities, progress=False)
            neg = load_anna(d.patches, [f"{site}/neg"], modalities=modalities, progress=False)
            d.test_sets[cond] = (pos, neg)
            s_pos, s_neg = det.score(pos), det.score(neg)
            d.scores[cond][name] = (s_pos, s_neg)
            d.results.append({"model": name, "method": method, "modalities": modalities,
                              "condition": cond,
                              **evaluate_scores(s_pos, s_neg, float(det.threshold_)),
                              "run": str(d.runs[name])})
            r = d.results[-1]
            print(f"  {name:<20} {cond:<9} AUROC {r['auroc']:.3f}  "
                  f"TPR@5%FPR {r['tpr_at_5fpr']:.3f}  rejected "
                  f"{100 * r['traversable_rejected']:.1f} %  accepted "
                  f"{100 * r['untraversable_accepted']:.1f} %", flush=True)


def _report(d: DemoRun, route_map: dict[str, Any], navigation: dict[str, Any], first: str,
            exported: dict[str, Any] | None, online: dict[str, Any] | None) -> Path:
    """Write ``results.json`` and ``report.html``; returns the report's path."""
    payload = {"version": __version__, "config": asdict(d.config), "results": d.results,
               "stage_seconds": d.timer.seconds, "extraction": d.summaries,
               "route_map": {k: v for k, v in route_map.items() if k != "figure"},
               "navigate": navigation, "export": exported,
               "online": None if online is None else {k: v for k, v in online.items()
                                                       if k != "figure"}}
    with atomic_file(d.out / "results.json") as tmp:
        tmp.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    return write_demo_report(d.out / "report.html", results=d.results, scores=d.scores,
                             test_sets=d.test_sets, sheets=d.sheets, timings=d.timer.seconds,
                             config=d.config, extra_sections=[
                                 map_section(route_map, first),
                                 navigate_section(navigation, (Path(navigation["folder"])
                                                               / "navigate.png").read_bytes(),
                                                  first),
                                 *([] if exported is None
                                   else [export_section(exported, EXPORTED)]),
                                 *([] if online is None
                                   else [online_section(online, ONLINE_MODEL)])])


#: The demo ``make demo`` runs.
DEFAULT_CONFIG = DemoConfig()


def run_demo(out: str | Path, config: DemoConfig = DEFAULT_CONFIG, progress: bool = True
             ) -> Path:
    """Run the whole demo into ``out``; returns the path of ``report.html``.

    Steps: simulate, extract, train and evaluate each model of ``config.models``, map and
    plan with the first model on the sunny site sortie, navigate the sunny site with it
    from the route's start to its end (closed loop), export nvp-fixed to ONNX and check its
    pixel AUROC against torch's, walk the site while the light changes and learn online
    from the gauss model, report.
    """
    out = Path(out)
    check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    d = DemoRun(out=out, config=config, progress=progress)
    _simulate(d)
    _extract(d)
    for method, modalities in config.models:
        det = _train(d, method, modalities)
        _evaluate(d, det, method, modalities)
    first = model_name(*config.models[0])
    with d.timer.stage(f"map and plan ({first}, site sun)"):
        route_map = map_and_plan(d.runs[first], d.sorties / "site_sun", out / "map_site_sun",
                                 progress=progress)
    with d.timer.stage(f"navigate ({first}, site sun)"):
        navigation = navigate_site(d.runs[first], out / "navigate_site_sun",
                                   progress=progress)
    exported = None
    if EXPORTED in d.runs:
        with d.timer.stage(f"export {EXPORTED} to ONNX"):
            exported = export_check(d.runs[EXPORTED], d.sorties / "site_sun",
                                    out / ONNX_FOLDER / "nvp-fixed_RGB+G+N.onnx")
    online = None
    if ONLINE_MODEL in d.runs:
        with d.timer.stage(f"online ({ONLINE_MODEL}, site sun -> twilight -> rain)"):
            online = online_walk(d.runs[ONLINE_MODEL], d.sorties / "site_changing",
                                 config.online_frames, config.seed + 200, progress)
    report = _report(d, route_map, navigation, first, exported, online)
    total = sum(d.timer.seconds.values())
    print(f"demo finished in {total / 60:.1f} min; report: {report.resolve()}")
    return report


def navigate_site(run: Path, out: Path, progress: bool = True) -> dict[str, Any]:
    """Walk the sunny site (world 0) closed loop from its route's start to its end with the
    model in ``run`` (``anomalynav navigate``); returns navigate.json's content and the
    folder."""
    from anomalynav.navigation.closed_loop import NavigateSettings
    from anomalynav.navigation.navigate import navigate

    result = navigate(run, out, NavigateSettings(world_seed=0, condition="sun"),
                      progress=progress)
    print(f"  navigate: {result['outcome']}, {result['path_length_m']:.1f} m walked, "
          f"{result['hazard_footholds']} footholds on hazards", flush=True)
    return {**result, "folder": str(out)}


#: The demo model exported to ONNX and checked against torch (issue 15).
EXPORTED = "nvp-fixed RGB+G+N"
#: The demo model online learning starts from (issue 16: its Gaussian refits exactly).
ONLINE_MODEL = "gauss RGB+G+N"


def export_check(run: Path, sortie_dir: Path, to: Path, every: int = 5) -> dict[str, Any]:
    """Export ``run`` to ``to`` (``anomalynav export-model``) and score every ``every``-th
    frame of ``sortie_dir`` with torch and with ONNX Runtime: pixel AUROC of both."""
    from anomalynav.deploy.export import export_onnx
    from anomalynav.pipeline.infer import evaluate_pixels

    det = Detector.load(run, device="cpu")
    to.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(det, to)
    aurocs = {backend: evaluate_pixels(model, sortie_dir, every=every)["overall"]["auroc"]
              for backend, model in (("torch", det), ("onnxruntime", to))}
    print(f"  export: pixel AUROC torch {aurocs['torch']:.6f}, ONNX Runtime "
          f"{aurocs['onnxruntime']:.6f} ({to})", flush=True)
    return {"model": str(to), "every": every, "pixel_auroc": aurocs,
            "difference": abs(aurocs["torch"] - aurocs["onnxruntime"])}


ROUTE_SEGMENTS = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9))
"""Stretches of the route to plan along, as fractions of the sortie's frames."""


def map_and_plan(run: Path, sortie_dir: Path, out: Path, progress: bool = True
                 ) -> dict[str, Any]:
    """Map ``sortie_dir`` with the model in ``run``, plan along ``ROUTE_SEGMENTS``, judge.

    The sortie is scored once (an ``anomalynav infer`` folder, ``infer_<site>`` beside
    ``out``, without overlays; every ``NavigateSettings.cell_step``-th cell, the rest
    interpolated, as ``navigate`` scores) and the map fused from those score maps. The robot walked
    the route safely, so two of its poses are joined by a safe path; each plan (unknown and
    anomalous cells impassable, 0.1 m inflation) is compared with the shortest safe path on
    the ground-truth map: length ratio and hazard cells crossed. The map goes to ``out``
    (``anomalynav map`` files) and the first successful plan beside it.
    Returns per-segment results and ``figure`` (PNG bytes of map, truth and that plan).
    """
    from anomalynav.data.sortie import read_sortie
    from anomalynav.navigation.closed_loop import NavigateSettings
    from anomalynav.pipeline.infer import infer_sortie
    from anomalynav.pipeline.mapping import build_map, save_map
    from anomalynav.pipeline.planning import (
        CostModel,
        hazard_cells_crossed,
        plan,
        save_plan,
        truth_shortest_path,
    )
    from anomalynav.viz.maps import map_figure

    sortie = read_sortie(sortie_dir)
    scores = out.with_name("infer_" + out.name.removeprefix("map_"))
    infer_sortie(run, sortie_dir, scores, overlays=False,
                 cell_step=NavigateSettings().cell_step, progress=progress)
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
            path = plan(tmap, start, goal, CostModel(inflate_m=0.1))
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
    errors = tmap.meta.get("errors") or {}
    return {"map": str(out), "cells_known": int(known.sum()), "cells": int(known.size),
            "segments": segments, "shown": shown[2]["frames"] if shown else None,
            "errors": {k: errors.get(k) for k in ("observed_cells", "free_untraversable",
                                                  "hazard_traversable")},
            "figure": figure}
