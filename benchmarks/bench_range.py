"""Scores by range and class on a labelled sortie: what the detector says near and far.

Scores every ``--every``-th frame of a sortie with ground-truth labels (a simulated sortie,
or the ``sortie/`` folder ``anomalynav navigate`` writes) densely, divides each pixel's
score by the model's threshold (1 = the decision boundary; higher = more anomalous) and
prints, per depth band and per class (free ground, each hazard class), the pixel count,
the median and 95 % quantile of score / threshold and the share accepted (score <=
threshold). The map's range rules (``FusionParams.decisive_range_m``, the range limit,
the confidence) rest on these numbers; docs/mapping.md holds one such table.

    .venv/bin/python benchmarks/bench_range.py RUN SORTIE [--every 2]
        [--edges 0.3,1,1.5,2,2.5,3,4] [--min-pixels 50]
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from anomalynav.data.sortie import HAZARD_NAMES, LABEL_TRAVERSABLE, read_sortie
from anomalynav.deploy.runtime import load_model
from anomalynav.pipeline.infer import infer_frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a trained run folder or an exported .onnx model")
    ap.add_argument("sortie", help="a sortie folder with label and hazard frames")
    ap.add_argument("--every", type=int, default=2, help="score every n-th frame")
    ap.add_argument("--edges", default="0.3,1,1.5,2,2.5,3,4", help="depth band edges (m)")
    ap.add_argument("--min-pixels", type=int, default=50,
                    help="leave out (class, band) cells with fewer pixels")
    args = ap.parse_args()
    t0 = time.perf_counter()
    edges = np.array([float(v) for v in args.edges.split(",")])
    det = load_model(args.run)
    sortie = read_sortie(args.sortie)
    t = float(det.threshold_)
    parts: dict[tuple[str, int], list[np.ndarray]] = defaultdict(list)
    frames = 0
    for _, frame, scores in infer_frames(det, sortie, every=args.every, progress=True):
        if frame.label is None or frame.hazard is None:
            raise SystemExit(f"{args.sortie}: frame without ground-truth labels")
        frames += 1
        band = np.digitize(frame.depth, edges) - 1
        ok = np.isfinite(scores) & (frame.depth > 0) & (band >= 0) & (band < len(edges) - 1)
        rel = scores / t
        for b in range(len(edges) - 1):
            here = ok & (band == b)
            parts["free", b].append(rel[here & (frame.label == LABEL_TRAVERSABLE)])
            for c in np.unique(frame.hazard[here]).tolist():
                if c:
                    name = HAZARD_NAMES.get(int(c), f"class {c}")
                    parts[name, b].append(rel[here & (frame.hazard == c)])
    print(f"{args.sortie}: {frames} frames, model {args.run}, threshold {t:.4g}")
    print("| class | range (m) | pixels | median / 95 % of score / threshold | accepted |")
    print("|---|---|---|---|---|")
    for (name, b), chunks in sorted(parts.items(), key=lambda kv: (kv[0][0] != "free", kv[0])):
        v = np.concatenate(chunks)
        if len(v) < args.min_pixels:
            continue
        q50, q95 = np.quantile(v, [0.5, 0.95])
        print(f"| {name} | {edges[b]:g}-{edges[b + 1]:g} | {len(v)} | {q50:.2f} / {q95:.2f} "
              f"| {np.mean(v <= 1):.1%} |")
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
