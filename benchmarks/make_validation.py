"""Build the generated validation set (``anomalynav.sim.validation``) into a folder.

    .venv/bin/python benchmarks/make_validation.py --out data/valset            # seed 0
    .venv/bin/python benchmarks/make_validation.py --out data/valset --seed 1 --force

Skips the build (with a message) when ``OUT/manifest.json`` already describes a set of the
same seed, version and counts, unless ``--force``. Prints the wall time and the counts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from anomalynav.errors import InputError
from anomalynav.sim.validation import FORMAT_NAME, FORMAT_VERSION, build_validation_set


def existing(out: Path, seed: int, n_train: int, n_test: int) -> bool:
    """Whether ``out`` already holds a complete set of this seed, version and size."""
    try:
        manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    counts = manifest.get("counts", {}) if isinstance(manifest, dict) else {}
    return (isinstance(manifest, dict) and manifest.get("format") == FORMAT_NAME
            and manifest.get("version") == FORMAT_VERSION and manifest.get("seed") == seed
            and counts.get("train/pos") == n_train and counts.get("sun/neg") == n_test)


def main() -> int:
    """Parse the arguments and build (or skip) the set; 2 on bad input."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-train", type=int, default=3000, help="training positives")
    ap.add_argument("--n-test", type=int, default=300,
                    help="positives and negatives per condition")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: 2 CPUs)")
    ap.add_argument("--force", action="store_true", help="rebuild even if the set exists")
    args = ap.parse_args()
    if not args.force and existing(args.out, args.seed, args.n_train, args.n_test):
        print(f"{args.out}: a validation set of seed {args.seed} (version {FORMAT_VERSION}) "
              "is already there; --force rebuilds it")
        return 0
    t0 = time.perf_counter()
    try:
        build_validation_set(args.out, seed=args.seed, n_train=args.n_train,
                             n_test=args.n_test, workers=args.workers)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    manifest = json.loads((args.out / "manifest.json").read_text(encoding="utf-8"))
    print(f"built {args.out} in {time.perf_counter() - t0:.0f} s: "
          + ", ".join(f"{k} {v}" for k, v in manifest["counts"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
