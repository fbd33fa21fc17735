"""Pixel-level AUROC of nvp-fixed RGB+G+N on the simulated sun site sortie (issue 5).

Trains as the demo does (positives only, from the footholds of simulated ``base`` sorties:
simulate, ``extract_sortie``, ``load_anna``, ``Detector("nvp-fixed", "RGB+G+N").fit`` with
the default fast preset), then scores every frame of a simulated ``site`` sun sortie densely
and prints per-pixel AUROC and TPR@5%FPR over pixels labelled traversable (1) or
untraversable (2) with a finite score (no depth = unknown, left out), overall and per hazard
class (each class vs all traversable pixels), with the share of each class's labelled pixels
that were scored, and the same by distance band. It then fuses the map of the sortie and
plans between points of the robot's route, reporting ground-truth hazard cells crossed and
the length ratio to the shortest safe path on the ground truth. Issue 5's acceptance:
overall pixel AUROC >= 0.90. Stages are cached in ``--work``.

    .venv/bin/python benchmarks/bench_pixel_auroc.py [--work /tmp/anomalynav-pixel]
        [--base 3] [--base-frames 60] [--site-frames 50] [--every 1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from anomalynav.data.anna import load_anna
from anomalynav.data.sortie import read_sortie
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector
from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
from anomalynav.pipeline.infer import PixelEvaluation, infer_frames, score_maps
from anomalynav.pipeline.mapping import MapSettings, build_map
from anomalynav.pipeline.planning import (
    CostModel,
    hazard_cells_crossed,
    plan,
    truth_shortest_path,
)
from anomalynav.sim import SimSettings, simulate_sortie
from anomalynav.viz.maps import map_figure

BANDS = ((0.0, 3.0), (3.0, 6.0), (6.0, 20.0))


def _fmt(m: dict | None) -> str:
    if m is None:
        return "-"
    return f"AUROC {m['auroc']:.3f}  TPR@5%FPR {m['tpr_at_5fpr']:.3f}  (pos {m['n_pos']}, " \
           f"neg {m['n_neg']})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/anomalynav-pixel"))
    ap.add_argument("--base", type=int, default=3, help="base sorties for training")
    ap.add_argument("--base-frames", type=int, default=60)
    ap.add_argument("--site-frames", type=int, default=50)
    ap.add_argument("--map-frames", type=int, default=100,
                    help="frames of the (denser) site sun sortie used for map and plans")
    ap.add_argument("--every", type=int, default=1, help="score every n-th site frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=2, help="pixel subsampling step")
    args = ap.parse_args()
    w = args.work
    t0 = time.perf_counter()

    bases = []
    for i in range(args.base):
        s = w / "sorties" / f"base_{i}"
        if not (s / "sortie.json").exists():
            simulate_sortie(s, SimSettings(world="base", condition="sun",
                                           frames=args.base_frames, seed=args.seed + i),
                            progress=False)
        p = w / "patches" / f"base_{i}"
        if not (p / "summary.json").exists():
            extract_sortie(s, p, ExtractSettings(seed=args.seed), progress=False)
        bases.append(f"base_{i}/pos")
    site = w / "sorties" / "site_sun"
    if not (site / "sortie.json").exists():
        simulate_sortie(site, SimSettings(world="site", condition="sun",
                                          frames=args.site_frames, seed=args.seed + 100),
                        progress=False)
    map_site = w / "sorties" / f"site_sun_{args.map_frames}"
    if not (map_site / "sortie.json").exists():
        simulate_sortie(map_site, SimSettings(world="site", condition="sun",
                                              frames=args.map_frames, seed=args.seed + 100),
                        progress=False)
    print(f"data ready ({time.perf_counter() - t0:.0f} s)", flush=True)

    run = w / "runs" / "nvp-fixed_RGB+G+N"
    if (run / "model.json").exists():
        det = Detector.load(run)
    else:
        train = load_anna(w / "patches", bases, modalities="RGB+G+N", progress=False)
        t1 = time.perf_counter()
        det = Detector("nvp-fixed", "RGB+G+N", seed=args.seed).fit(train, progress=True)
        det.save(run)
        print(f"trained on {len(train)} patches in {time.perf_counter() - t1:.0f} s",
              flush=True)
    print(f"threshold {det.threshold_:.2f} ({det.threshold_info_.get('rule')}); held-out "
          f"quantiles {det.threshold_info_.get('score_quantiles')}")

    sortie = read_sortie(site)
    overall = PixelEvaluation(args.stride)
    strict = PixelEvaluation(args.stride)
    bands = {b: PixelEvaluation(args.stride) for b in BANDS}
    t1 = time.perf_counter()
    n = 0
    from anomalynav.data.modalities import frame_stack

    for _, frame, scores in infer_frames(det, sortie, every=args.every):
        overall.add(scores, frame.label, frame.hazard)
        _, valid = frame_stack(det.modalities_, frame.rgb, frame.depth, sortie.K,
                               frame.T_world_camera[:3, :3])
        strict.add(np.where(valid, scores, np.nan), frame.label, frame.hazard)
        for (lo, hi), ev in bands.items():
            inside = (frame.depth > lo) & (frame.depth <= hi)
            ev.add(np.where(inside, scores, np.nan), frame.label, frame.hazard)
        n += 1
    secs = time.perf_counter() - t1
    res = overall.result()
    print(f"\nscored {n} site frames densely in {secs:.1f} s ({1e3 * secs / n:.0f} ms/frame "
          f"incl. reading and modalities)")
    print(f"overall (valid depth):  {_fmt(res['overall'])}")
    print(f"overall (depth and normals valid): {_fmt(strict.result()['overall'])}")
    for name, m in res["per_class"].items():
        print(f"  {name:16s} {_fmt(m)}   scored {100 * res['coverage'].get(name, 0):.0f} %")
    print(f"  traversable scored {100 * res['coverage'].get('none', 0):.0f} % of labelled")
    for (lo, hi), ev in bands.items():
        print(f"depth {lo:g}-{hi:g} m: {_fmt(ev.result()['overall'])}")

    # Map and plans between points of the robot's route (a denser sortie of the same walk).
    sortie = read_sortie(map_site)
    t1 = time.perf_counter()
    tmap = build_map(score_maps(det, sortie), MapSettings(resolution=0.1))
    print(f"\nmap of {len(sortie)} frames: {tmap.shape} at 0.1 m in "
          f"{time.perf_counter() - t1:.0f} s; {int(tmap.known.sum())} known cells; max range "
          f"{tmap.meta['fusion']['max_range_m']} m ({tmap.meta['max_range_source']}); ramp "
          f"{tmap.meta['ramp']}")
    truth = sortie.world
    hz = truth.hazard
    r, c, inside = tmap.grid.cell_of(np.stack(np.meshgrid(
        truth.origin[0] + np.arange(hz.shape[1]) * truth.resolution,
        truth.origin[1] + np.arange(hz.shape[0]) * truth.resolution), -1).reshape(-1, 2))
    known = np.zeros(r.shape, bool)
    known[inside] = tmap.known[r[inside], c[inside]]
    p = np.full(r.shape, np.nan)
    p[known] = tmap.prob[r[known], c[known]]
    flat_hz = hz.reshape(-1)
    for name, sel in (("traversable", flat_hz == 0), ("hazard", flat_hz != 0)):
        k = sel & known
        print(f"  truth {name:11s} cells seen: {k.sum()}, mean P {np.nanmean(p[k]):.2f}, "
              f"P<0.5: {100 * np.mean(p[k] < 0.5):.1f} %")
    pos = sortie.poses[:, :2, 3]
    m = len(sortie)
    pairs = [(a, min(a + m // 5, m - 1)) for a in range(m // 10, m - m // 5, m // 5)]
    results = []
    last = None
    for a, b in pairs:
        best = truth_shortest_path(truth, pos[a], pos[b])
        for inflate in (0.0, 0.1, 0.2):
            try:
                path = plan(tmap, pos[a], pos[b], CostModel(inflate_m=inflate))
            except InputError as exc:
                print(f"  frames {a}->{b} inflate {inflate}: {exc}")
                continue
            crossed = hazard_cells_crossed(path.xy, truth)
            ratio = path.length / best.length
            results.append({"a": a, "b": b, "inflate_m": inflate, "crossed": crossed,
                            "ratio": ratio, "length": path.length, "best": best.length})
            print(f"  frames {a:2d}->{b:2d} inflate {inflate:.1f} m: planned {path.length:5.1f} m"
                  f", shortest safe {best.length:5.1f} m, ratio {ratio:.3f}, hazard cells "
                  f"crossed {crossed}")
            if inflate == 0.1:
                last = (path, best)
    if last is not None:
        png = map_figure(tmap, hazard_truth=truth, path=last[0], truth_path=last[1])
        (w / "map_plan.png").write_bytes(png)
        print(f"figure: {w / 'map_plan.png'}")
    (w / "pixel_auroc.json").write_text(json.dumps(
        {"pixel": res, "strict": strict.result(),
         "bands": {f"{lo}-{hi}": ev.result() for (lo, hi), ev in bands.items()},
         "plans": results}, indent=1, default=str))
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
