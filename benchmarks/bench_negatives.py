"""Gain from a few labelled negatives (``train --negatives``) on the hard validation set.

A user who has labelled a handful of hazards on their own terrain trains with them; the
model is then used on new walks of that terrain. Here: ``k`` negatives drawn (seeded) from
the validation set's sun test negatives (``--classes``: only of these hazard classes, e.g.
``mud``, the one hazard a one-class model cannot tell from ground) train the detector beside
the 3,000 positives, and AUROC is measured on the four other conditions' test patches (new
sorties of the same world, other light), never on a patch that was trained on: over all
negatives, and for each class drawn from (its negatives against all positives). ``k = 0`` is
the one-class model.

    .venv/bin/python benchmarks/bench_negatives.py [--data build/validation]
        [--method ae-gauss] [--counts 0,10,30,100] [--classes all] [--seeds 0] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from anomalynav.data.anna import load_anna
from anomalynav.data.patchset import PatchSet
from anomalynav.data.sortie import HAZARD_NAMES
from anomalynav.metrics import evaluate_by_class, evaluate_scores
from anomalynav.models.detector import Detector
from anomalynav.pipeline.extract import read_sample_hazards

CONDITIONS = ("twilight", "rain", "wet", "fire")


def class_numbers(spec: str) -> list[int]:
    """Hazard classes named in ``spec`` ("all" or comma-separated ``HAZARD_NAMES``)."""
    if spec == "all":
        return []
    by_name = {name: int(c) for c, name in HAZARD_NAMES.items()}
    unknown = [n for n in spec.split(",") if n not in by_name]
    if unknown:
        raise SystemExit(f"unknown hazard class {unknown[0]!r}; one of {sorted(by_name)}")
    return [by_name[n] for n in spec.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="build/validation")
    ap.add_argument("--method", default="ae-gauss")
    ap.add_argument("--modalities", default="RGB+G+N")
    ap.add_argument("--counts", default="0,10,30,100")
    ap.add_argument("--classes", default="all", help="draw negatives of these hazard classes")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    wanted = class_numbers(args.classes)

    def load(folder: str) -> PatchSet:
        return load_anna(args.data, [folder], modalities=args.modalities, progress=False)

    train, pool = load("train/pos"), load("sun/neg")
    pool_classes = read_sample_hazards(f"{args.data}/sun")
    drawable = np.flatnonzero(np.isin(pool_classes, wanted)) if wanted else np.arange(len(pool))
    tests = {c: (load(f"{c}/pos"), load(f"{c}/neg"), read_sample_hazards(f"{args.data}/{c}"))
             for c in CONDITIONS}
    shown = [HAZARD_NAMES[c] for c in wanted]
    print(f"{args.method} {args.modalities}; negatives from sun/neg ({len(drawable)} of class "
          f"{args.classes}), tested on {', '.join(CONDITIONS)}; {args.threads} torch "
          "threads\n")
    print("| negatives | seed | " + " | ".join(CONDITIONS) + " | mean | "
          + "".join(f"{n}, mean | " for n in shown) + "train s |")
    print("|---|---|" + "---|" * (len(CONDITIONS) + 2 + len(shown)))
    for seed in (int(s) for s in args.seeds.split(",")):
        for k in (int(c) for c in args.counts.split(",")):
            if k > len(drawable):
                raise SystemExit(f"{k} negatives asked, {len(drawable)} to draw from")
            pick = np.sort(np.random.default_rng(seed).permutation(drawable)[:k])
            negatives = pool.subset(pick) if k else None
            start = time.perf_counter()
            det = Detector(args.method, args.modalities, seed=seed).fit(
                train, progress=False, negatives=negatives)
            seconds = time.perf_counter() - start
            aurocs, by_class = [], []
            for p, n, classes in tests.values():
                sp, sn = det.score(p), det.score(n)
                aurocs.append(evaluate_scores(sp, sn)["auroc"])
                by_class.append(evaluate_by_class(sp, sn, classes, HAZARD_NAMES))
            per = [statistics.fmean(b[n]["auroc"] for b in by_class if n in b) for n in shown]
            print(f"| {k} | {seed} | " + " | ".join(f"{a:.3f}" for a in aurocs)
                  + f" | {statistics.fmean(aurocs):.3f} | "
                  + "".join(f"{a:.3f} | " for a in per) + f"{seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
