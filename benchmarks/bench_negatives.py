"""Gain from a few labelled negatives (``train --negatives``) on the hard validation set.

A user who has labelled a handful of hazards on their own terrain trains with them; the
model is then used on new walks of that terrain. Here: ``k`` negatives drawn (seeded) from
the validation set's sun test negatives train the detector beside the 3,000 positives, and
AUROC is measured on the four other conditions' test patches (new sorties of the same
world, other light), never on a patch that was trained on. ``k = 0`` is the one-class model.

    .venv/bin/python benchmarks/bench_negatives.py [--data build/validation]
        [--method ae-gauss] [--counts 0,10,30,100] [--seeds 0] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from anomalynav.data.anna import load_anna
from anomalynav.data.patchset import PatchSet
from anomalynav.metrics import evaluate_scores
from anomalynav.models.detector import Detector

CONDITIONS = ("twilight", "rain", "wet", "fire")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="build/validation")
    ap.add_argument("--method", default="ae-gauss")
    ap.add_argument("--modalities", default="RGB+G+N")
    ap.add_argument("--counts", default="0,10,30,100")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    def load(folder: str) -> PatchSet:
        return load_anna(args.data, [folder], modalities=args.modalities, progress=False)

    train, pool = load("train/pos"), load("sun/neg")
    tests = {c: (load(f"{c}/pos"), load(f"{c}/neg")) for c in CONDITIONS}
    print(f"{args.method} {args.modalities}; negatives from sun/neg ({len(pool)}), tested on "
          f"{', '.join(CONDITIONS)}; {args.threads} torch threads\n")
    print("| negatives | seed | " + " | ".join(CONDITIONS) + " | mean | train s |")
    print("|---|---|" + "---|" * (len(CONDITIONS) + 2))
    for seed in (int(s) for s in args.seeds.split(",")):
        for k in (int(c) for c in args.counts.split(",")):
            pick = np.sort(np.random.default_rng(seed).permutation(len(pool))[:k])
            negatives = pool.subset(pick) if k else None
            start = time.perf_counter()
            det = Detector(args.method, args.modalities, seed=seed).fit(
                train, progress=False, negatives=negatives)
            seconds = time.perf_counter() - start
            aurocs = [evaluate_scores(det.score(p), det.score(n))["auroc"]
                      for p, n in tests.values()]
            print(f"| {k} | {seed} | " + " | ".join(f"{a:.3f}" for a in aurocs)
                  + f" | {statistics.fmean(aurocs):.3f} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
