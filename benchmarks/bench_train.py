"""Training speed per method: seconds per epoch of the pretraining and main stages.

Trains every method of Table I for a few epochs on synthetic RGB+G+N patches (flat ground
from tests/synthetic.py; 3,000 by default, the fast preset's batch size and learning rate)
and prints a table. ``--full`` also times one complete ``nvp-fixed`` fit with the fast
preset and reports its AUROC on held-out synthetic steps and walls. Not a test.

    .venv/bin/python benchmarks/bench_train.py [--n 3000] [--epochs 2] [--full]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from synthetic import make_patches, make_split

from anomalynav.metrics import evaluate_scores
from anomalynav.models.detector import Detector
from anomalynav.models.methods import METHODS


def _per_epoch(history: list[dict], stage: str) -> float | None:
    times = [r["seconds"] for r in history if r["stage"] == stage]
    return statistics.median(times) if times else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="training patches")
    ap.add_argument("--epochs", type=int, default=2, help="epochs per stage")
    ap.add_argument("--modalities", default="RGB+G+N")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--device", default="auto")
    ap.add_argument("--full", action="store_true", help="also time a full nvp-fixed fast fit")
    args = ap.parse_args()

    train = make_patches(args.n, "flat", seed=0, modalities=args.modalities)
    print(f"{args.n} {args.modalities} patches, fast preset, {args.epochs} epochs per stage, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'method':15s} {'s/epoch pretrain':>17s} {'s/epoch main':>13s} {'fit s':>7s}")
    for method in args.methods.split(","):
        start = time.perf_counter()
        det = Detector(method, args.modalities, epochs=args.epochs, ae_epochs=args.epochs,
                       device=args.device).fit(train, progress=False)
        total = time.perf_counter() - start
        pre, main_ = (_per_epoch(det.history_, s) for s in ("pretrain", "main"))
        cells = [f"{v:.3f}" if v is not None else "-" for v in (pre, main_)]
        print(f"{method:15s} {cells[0]:>17s} {cells[1]:>13s} {total:7.1f}")

    if args.full:
        train, pos, neg = make_split(args.n, 500, seed=0, modalities=args.modalities)
        start = time.perf_counter()
        det = Detector("nvp-fixed", args.modalities, device=args.device).fit(train)
        total = time.perf_counter() - start
        auroc = evaluate_scores(det.score(pos), det.score(neg))["auroc"]
        s = det.settings_
        print(f"full nvp-fixed fast fit ({s['pretrain']['epochs']} AE + {s['main']['epochs']} "
              f"flow epochs): {total:.1f} s; AUROC flat vs step/wall {auroc:.4f}")
        for stage in ("pretrain", "main"):
            val = [r["val_loss"] for r in det.history_ if r["stage"] == stage]
            marks = sorted({0, len(val) // 4, len(val) // 2, 3 * len(val) // 4, len(val) - 1})
            print(f"  held-out {stage} loss by epoch: "
                  + ", ".join(f"{i + 1}: {val[i]:.4g}" for i in marks))


if __name__ == "__main__":
    main()
