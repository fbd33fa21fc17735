"""Closed-loop navigation judged by ground truth, across site worlds (issue 13).

For each site world (``--worlds``, default seeds 0..9) one random start/goal pair 15-30 m
apart is drawn (start with 1.2 m of clear ground, a safe path for the robot's footprint on
the true grid), the same pair in every condition (``--conditions``, default sun, twilight,
rain). ``anomalynav navigate`` walks it with the model, and again with the frames' ground-
truth labels as the upper bound (``--upper-bound``, default sun and rain: the labels do not
depend on the light). Reported per condition:
success rate (goal reached), footholds on hazard cells, walked length over the shortest
hazard-free path on the true grid (point robot) and over the shortest path the robot's
footprint fits through; and the map's error rates over observed cells (free cells marked
untraversable, hazard cells marked traversable) when the map records them.

The model is trained once into ``--work`` (cached), as a robot would have it: positives
only, from the footholds of simulated ``base`` sorties (park/forest/farm, never a site
world) walked in each of the conditions, with the default method (``--method``); or pass
``--run``. ``--online`` lets a gauss run learn while it walks; ``--decisive-range`` overrides
the fusion's (0: off); ``--set NAME=VALUE`` any numeric ``NavigateSettings`` field (e.g.
``--set despeckle_cells=1``); each tags the run folders, so the variants sit side by side in one
``--work``. Worlds 10-12 are the validation worlds the defaults were chosen on.
Issue 13's acceptance: >= 90 % success in sun, >= 80 % in twilight and rain, 0 footholds
on hazards in every run, mean length <= 1.3 x the true shortest path.

    .venv/bin/python benchmarks/bench_navigate.py [--work /tmp/anomalynav-navigate]
        [--worlds 0-9] [--conditions sun,twilight,rain] [--run RUN] [--online]
        [--decisive-range M] [--set NAME=VALUE ...] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.data.anna import load_anna
from anomalynav.data.artifacts import load_map
from anomalynav.data.sortie import read_sortie
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector
from anomalynav.models.methods import DEFAULT_METHOD
from anomalynav.navigation.closed_loop import NavigateSettings, start_is_clear
from anomalynav.navigation.navigate import navigate
from anomalynav.online.learner import OnlineSettings
from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
from anomalynav.pipeline.mapping import map_errors
from anomalynav.pipeline.planning import inflate, truth_shortest_path
from anomalynav.sim import SimSettings, simulate_sortie
from anomalynav.sim.world import build_world
from anomalynav.sim.world_site import SIZE

TRAIN_CONDITIONS = ("sun", "twilight", "rain")


def train_model(work: Path, per_condition: int, frames: int, method: str) -> Path:
    """Simulate base sorties in each training condition, extract footholds, train ``method``
    on RGB+G+N with the default preset (cached in ``work/model-<method>``)."""
    run = work / f"model-{method}"
    if (run / "model.json").exists():
        return run
    names = []
    for ci, cond in enumerate(TRAIN_CONDITIONS):
        for i in range(per_condition):
            name = f"base_{cond}_{i}"
            sortie, patches = work / "sorties" / name, work / "patches" / name
            if not (patches / "summary.json").exists():
                simulate_sortie(sortie, SimSettings(world="base", condition=cond,
                                                    frames=frames, seed=1000 + 10 * ci + i))
                extract_sortie(sortie, patches, ExtractSettings(seed=0), progress=False)
            names.append(f"{name}/pos")
    train = load_anna(work / "patches", names, modalities="RGB+G+N", progress=False)
    det = Detector(method=method, modalities="RGB+G+N", seed=0)
    det.fit(train, log_dir=None, progress=True)
    det.save(run)
    return run


def footprint_shortest(world: Any, start: np.ndarray, goal: np.ndarray, radius: float
                       ) -> float | None:
    """Shortest path length (m) for the body centre kept ``radius`` from every hazard."""
    truth = world.truth_for(True)
    blocked = inflate(truth.hazard != 0, radius / truth.resolution)
    fat = replace(truth, hazard=np.where(blocked, 1, 0).astype(np.uint8))
    try:
        return truth_shortest_path(fat, start, goal).length
    except InputError:
        return None


def pick_pair(world_seed: int, footprint: float, clear: float) -> dict[str, Any]:
    """A random start/goal pair 15-30 m apart on the world, the robot's footprint able to
    pass between them on the true grid (``world_seed`` seeds the draw)."""
    world = build_world("site", world_seed)
    rng = np.random.default_rng([world_seed, 13])
    wet = world.truth_for(True)  # the hazards of every condition (puddles hold water)
    for _ in range(2000):
        s = rng.uniform([2.0, 2.0], [SIZE[0] - 2.0, SIZE[1] - 2.0])
        g = rng.uniform([2.0, 2.0], [SIZE[0] - 2.0, SIZE[1] - 2.0])
        if not 15.0 <= float(np.hypot(*(g - s))) <= 30.0:
            continue
        if not (start_is_clear(wet, s, clear) and start_is_clear(wet, g, footprint)):
            continue
        fit = footprint_shortest(world, s, g, footprint)
        if fit is None:
            continue
        point = truth_shortest_path(wet, s, g).length
        return {"world": world_seed, "start": s.round(2).tolist(), "goal": g.round(2).tolist(),
                "shortest_m": point, "shortest_footprint_m": fit}
    raise RuntimeError(f"no start/goal pair found in site world {world_seed}")


def one_run(job: tuple[str | None, Path, dict[str, Any], str, bool, dict[str, float]]
            ) -> dict[str, Any]:
    """Navigate one (pair, condition) with the model or the truth labels (run None),
    the model learning while it walks when ``online``, with ``NavigateSettings`` overrides."""
    run, out, pair, cond, online, overrides = job
    settings = NavigateSettings(world_seed=pair["world"], condition=cond,
                                start_xy=tuple(pair["start"]), goal_xy=tuple(pair["goal"]),
                                online=OnlineSettings() if online else None, **overrides)
    if (out / "navigate.json").exists():
        r = json.loads((out / "navigate.json").read_text())
    else:
        r = navigate(run, out, settings, progress=False)
    keep = ("reached", "outcome", "detail", "path_length_m", "footholds", "hazard_footholds",
            "hazard_footholds_by_class", "frames", "sim_time_s", "wall_s")
    row = {"world": pair["world"], "condition": cond,
           "labels": "model" if run else "truth", **{k: r[k] for k in keep}}
    row["ratio"] = r["path_length_m"] / pair["shortest_m"] if r["reached"] else None
    row["ratio_footprint"] = (r["path_length_m"] / pair["shortest_footprint_m"]
                              if r["reached"] else None)
    row["map_errors"] = map_quality(out)
    return row


def map_quality(out: Path) -> dict[str, Any]:
    """The final map's error rates over observed cells against the world's truth."""
    errors = json.loads((out / "map" / "map.json").read_text())["meta"].get("errors")
    if errors is None:  # navigate folders written before navigate recorded them
        errors = map_errors(load_map(out / "map"), read_sortie(out / "sortie").world)
    return {k: errors[k] for k in ("observed_cells", "free_untraversable",
                                   "hazard_traversable")}


def _mean(values: Any) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (labels, condition): runs, success rate, hazard footholds, mean length ratios."""
    out = []
    for labels in ("model", "truth"):
        for cond in dict.fromkeys(r["condition"] for r in rows):
            sel = [r for r in rows if r["labels"] == labels and r["condition"] == cond]
            if not sel:
                continue
            ok = [r for r in sel if r["reached"]]
            out.append({
                "labels": labels, "condition": cond, "runs": len(sel),
                "success": len(ok) / len(sel),
                "hazard_footholds": sum(r["hazard_footholds"] for r in sel),
                "runs_with_hazard_footholds": sum(r["hazard_footholds"] > 0 for r in sel),
                "mean_ratio": float(np.mean([r["ratio"] for r in ok])) if ok else None,
                "mean_ratio_footprint": (float(np.mean([r["ratio_footprint"] for r in ok]))
                                         if ok else None),
                "map_free_untraversable": _mean(r["map_errors"]["free_untraversable"]
                                                for r in sel),
                "map_hazard_traversable": _mean(r["map_errors"]["hazard_traversable"]
                                                for r in sel),
                "outcomes": {o: sum(r["outcome"] == o for r in sel)
                             for o in dict.fromkeys(r["outcome"] for r in sel)}})
    return out


def _write_results(work: Path, run: Path | str, pairs: list[dict[str, Any]],
                   rows: list[dict[str, Any]], t0: float) -> None:
    """results.json: the pairs, every run so far and the summary."""
    (work / "results.json").write_text(json.dumps(
        {"model": str(run), "pairs": pairs, "rows": rows, "summary": summarise(rows),
         "wall_s": time.perf_counter() - t0}, indent=1) + "\n")


def _one_thread(enabled: bool) -> None:
    """Parallel runs: one torch thread each (two busy cores run two runs best that way)."""
    if enabled:
        import torch

        torch.set_num_threads(1)


def markdown(summary: list[dict[str, Any]]) -> str:
    """The summary as a markdown table (docs/benchmarks.md)."""
    def num(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = ["| labels | condition | runs | reached | runs with hazard footholds | hazard "
             "footholds | length / shortest | length / shortest for the footprint | "
             "map: free marked untraversable | map: hazard marked traversable | outcomes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        outcomes = ", ".join(f"{k} {v}" for k, v in s["outcomes"].items())
        lines.append(f"| {s['labels']} | {s['condition']} | {s['runs']} | "
                     f"{s['success']:.0%} | {s['runs_with_hazard_footholds']} | "
                     f"{s['hazard_footholds']} | {num(s['mean_ratio'], '.2f')} | "
                     f"{num(s['mean_ratio_footprint'], '.2f')} | "
                     f"{num(s['map_free_untraversable'], '.1%')} | "
                     f"{num(s['map_hazard_traversable'], '.2%')} | {outcomes} |")
    return "\n".join(lines)


def _overrides(items: list[str], decisive: float | None) -> dict[str, float]:
    """``--set NAME=VALUE`` pairs (and ``--decisive-range``) as NavigateSettings fields."""
    numeric = {f.name for f in fields(NavigateSettings)
               if f.type in ("float", "int", "float | None") and f.name != "world_seed"}
    out: dict[str, float] = {} if decisive is None else {"decisive_range_m": decisive}
    for item in items:
        name, _, value = item.partition("=")
        if name not in numeric:
            raise SystemExit(f"--set {item}: not a numeric NavigateSettings field "
                             f"({', '.join(sorted(numeric))})")
        try:
            out[name] = int(value) if value.lstrip("-").isdigit() else float(value)
        except ValueError:
            raise SystemExit(f"--set {item}: {value!r} is not a number") from None
    return out


def _worlds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/anomalynav-navigate"))
    ap.add_argument("--worlds", default="0-9", help="site world seeds, e.g. 0-9 or 0,3,5")
    ap.add_argument("--conditions", default="sun,twilight,rain")
    ap.add_argument("--run", type=Path, help="a trained model (default: train one in --work)")
    ap.add_argument("--method", default=DEFAULT_METHOD,
                    help=f"method trained when no --run is given (default {DEFAULT_METHOD})")
    ap.add_argument("--train-sorties", type=int, default=1, help="base sorties per condition")
    ap.add_argument("--train-frames", type=int, default=60)
    ap.add_argument("--upper-bound", default="sun,rain",
                    help="conditions also walked on ground-truth labels ('' for none); the "
                         "labels do not depend on the light, so twilight repeats sun")
    ap.add_argument("--online", action="store_true",
                    help="the model (a gauss run) learns while it walks (navigate --online)")
    ap.add_argument("--decisive-range", type=float,
                    help="override the fusion's decisive range (m; 0: off; default: keep)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override a numeric NavigateSettings field, e.g. despeckle_cells=1 "
                         "(repeatable)")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    args = ap.parse_args()
    overrides = _overrides(args.set, args.decisive_range)
    t0 = time.perf_counter()
    args.work.mkdir(parents=True, exist_ok=True)
    run = args.run or train_model(args.work, args.train_sorties, args.train_frames, args.method)
    defaults = NavigateSettings()
    pairs = [pick_pair(w, defaults.footprint_m, defaults.start_clear_m)
             for w in _worlds(args.worlds)]
    conds = [c for c in args.conditions.split(",") if c]
    tag = ("_online" if args.online else "") + "".join(
        "_d" + format(v, "g") if k == "decisive_range_m" else f"_{k}{v:g}"
        for k, v in overrides.items())
    jobs = [(str(run), args.work / "runs" / f"w{p['world']}_{c}{tag}", p, c, args.online,
             overrides) for p in pairs for c in conds]
    jobs += [(None, args.work / "runs" / f"w{p['world']}_{c}_truth", p, c, False,
              overrides) for p in pairs for c in args.upper_bound.split(",") if c]
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs, initializer=_one_thread,
                             initargs=(args.jobs > 1,)) as pool:
        for row in pool.map(one_run, jobs):
            rows.append(row)
            print(f"  world {row['world']} {row['condition']:<8} {row['labels']:<5} "
                  f"{row['outcome']:<10} {row['path_length_m']:6.1f} m  hazard footholds "
                  f"{row['hazard_footholds']}  ({row['wall_s']:.0f} s)", flush=True)
            _write_results(args.work, run, pairs, rows, t0)  # partial results survive a stop
    print(markdown(summarise(rows)))
    print(f"results: {args.work / 'results.json'} ({(time.perf_counter() - t0) / 60:.1f} min)")


if __name__ == "__main__":
    main()
