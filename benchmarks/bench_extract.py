"""Benchmark: ``extract_sortie`` on a 300-frame 848x480 site sortie (acceptance: < 2 min).

    .venv/bin/python benchmarks/bench_extract.py                 # simulate, then extract
    .venv/bin/python benchmarks/bench_extract.py --sortie PATH   # reuse a sortie

Prints the sortie, the patch counts, the total seconds and frames per second of the
extraction (negatives from ground truth, as for a test sortie; ``--negatives none`` for a
training sortie). Simulation time is reported separately and not counted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from anomalynav.pipeline.extract import ExtractSettings, extract_sortie


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sortie", type=Path, help="existing sortie (default: simulate one)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--resolution", default="848x480", help="WxH for the simulated sortie")
    ap.add_argument("--condition", default="sun")
    ap.add_argument("--negatives", default="gt", help="gt, none or a label file")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_extract.") as tmp:
        sortie = args.sortie
        if sortie is None:
            from anomalynav.sim import SimSettings, simulate_sortie

            w, h = (int(x) for x in args.resolution.lower().split("x"))
            sortie = Path(tmp) / "sortie"
            t0 = time.perf_counter()
            simulate_sortie(sortie, SimSettings(world="site", condition=args.condition,
                                                frames=args.frames, seed=args.seed,
                                                resolution=(w, h)), progress=False)
            print(f"simulated {args.frames} frames {w}x{h} in "
                  f"{time.perf_counter() - t0:.1f} s (not counted)")
        negatives = None if args.negatives == "none" else args.negatives
        t0, c0 = time.perf_counter(), time.process_time()
        settings = ExtractSettings(negatives=negatives, limit=args.limit, seed=args.seed)
        summary = extract_sortie(sortie, Path(tmp) / "patches", settings, progress=False)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = summary["frames"]
    c, v = summary["counts"], summary["views"]
    print(f"sortie: {sortie} ({n} frames, {summary['size'][0]}x{summary['size'][1]})")
    print(f"patches: {c['pos']} pos, {c['neg']} neg; views in horizon {v['in_horizon']}, "
          f"out of view {v['out_of_view']}, no depth {v['no_depth']}, occluded {v['occluded']}")
    gt = summary["ground_truth"]
    if "pos_on_traversable" in gt:
        print(f"positive centres on traversable pixels: {100 * gt['pos_on_traversable']:.2f} %")
    print(f"extract_sortie: {dt:.1f} s total, {n / dt:.1f} frames/s, {cpu:.1f} s CPU "
          f"(acceptance: < 120 s for 300 frames at 848x480)")


if __name__ == "__main__":
    main()
