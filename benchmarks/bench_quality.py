"""Detection quality on the hard validation set: every method x five conditions x seeds.

The validation set (``anomalynav.sim.validation``; built into ``--data`` on first use, never
committed) trains every method on 3,000 foothold positives of one camera in sun and tests
on 300 + 300 patches per condition (sun, twilight, rain, wet, fire) of another camera, on
ground materials and hazards that training never saw, with label noise at hazard borders.
Every decision about defaults is made on it, never on a test set.

Each (method, preset, seed) run trains with the CLI's settings (``anomalynav.experiments
.runner.execute``, the study's own run) in a pool of ``--jobs`` worker processes with
``--threads`` torch threads each. Results are kept in ``--out`` (JSON, one record per run,
written after every run; a second call skips runs already there) and printed as a markdown
table: AUROC mean ± standard deviation over seeds per condition, the mean over conditions,
sun TPR@5%FPR, training wall time, and the worst seed's mean and worst condition (the
acceptance is per seed); then a second table of the rates at each model's own threshold
(traversable rejected / untraversable accepted), which AUROC does not show; then AUROC by
hazard class (each class's negatives, from the condition's ``patches.csv``, against all of
its traversable patches), which shows what a method misses rather than how much.

    .venv/bin/python benchmarks/bench_quality.py [--data build/validation] [--methods all]
        [--presets robust] [--seeds 0,1,2] [--jobs 2] [--threads 1] [--out build/quality.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.atomic import atomic_file
from anomalynav.data.sortie import HAZARD_NAMES
from anomalynav.experiments.backends import make_backend
from anomalynav.experiments.grid import RunKey, parse_methods
from anomalynav.experiments.runner import DataSpec, RunTask, TestSpec, TrainConfig
from anomalynav.metrics import evaluate_by_class, threshold_rates
from anomalynav.models.methods import DEFAULT_PRESET
from anomalynav.pipeline.extract import read_sample_hazards

CONDITIONS = ("sun", "twilight", "rain", "wet", "fire")


def ensure_data(root: Path, seed: int) -> Path:
    """The validation set in ``root``, built there first if it has no manifest."""
    if not (root / "manifest.json").is_file():
        from anomalynav.sim.validation import build_validation_set

        print(f"building the validation set in {root} (seed {seed}) ...", flush=True)
        build_validation_set(root, seed=seed)
    return root


def _run_id(method: str, preset: str, modalities: str, seed: int) -> str:
    return f"{method}|{preset}|{modalities}|{seed}"


def _record(task: RunTask, outcome: Any, classes: dict[str, np.ndarray]) -> dict[str, Any]:
    thr = float(outcome.row["threshold"])
    res = {r.test: {"auroc": r.auroc, "tpr_at_5fpr": r.tpr_at_5fpr,
                    **threshold_rates(r.scores_pos, r.scores_neg, thr),
                    "by_class": {k: m["auroc"] for k, m in evaluate_by_class(
                        r.scores_pos, r.scores_neg, classes[r.test], HAZARD_NAMES).items()}}
           for r in outcome.results}
    return {"method": task.key.method, "preset": task.config.preset,
            "modalities": task.key.modalities, "seed": task.seed,
            "train_s": outcome.row["train_s"], "threads": outcome.row["settings"]["threads"],
            "results": res}


def data_identity(root: Path) -> dict[str, Any]:
    """What names the validation set a result was measured on: its folder and its
    manifest's hash and time (a set rebuilt in place, by other code, is another set)."""
    manifest = root / "manifest.json"
    return {"root": str(root), "manifest_sha256": hashlib.sha256(
        manifest.read_bytes()).hexdigest(), "manifest_mtime_ns": manifest.stat().st_mtime_ns}


def earlier_runs(out: Path, data: dict[str, Any]) -> dict[str, Any]:
    """The runs ``out`` holds for the validation set ``data`` (``data_identity``), to be
    resumed; none when it holds another set's (they are set aside, never mixed in)."""
    if not out.is_file():
        return {"data": data, "runs": {}}
    saved = json.loads(out.read_text(encoding="utf-8"))
    if saved.get("data") == data:
        return saved
    print(f"{out} holds runs of another validation set (or an older format): starting anew",
          flush=True)
    return {"data": data, "runs": {}}


def run_all(tasks: list[RunTask], jobs: int, threads: int, out: Path,
            records: dict[str, Any], classes: dict[str, np.ndarray]) -> None:
    """Run ``tasks`` not yet in ``records["runs"]``; save ``records`` to ``out`` after each
    run (``classes``: each condition's negatives' hazard classes)."""
    runs = records["runs"]
    todo = [t for t in tasks if _run_id(t.key.method, t.config.preset, t.key.modalities,
                                        t.seed) not in runs]
    print(f"{len(tasks) - len(todo)} runs already in {out}; {len(todo)} to do "
          f"({jobs} jobs x {threads} threads)", flush=True)
    backend = make_backend("local", jobs=jobs, threads=threads)
    pending: dict[Any, RunTask] = {}
    queue = list(todo)
    start = time.perf_counter()
    try:
        while queue or pending:
            while queue and len(pending) < backend.slots:
                task = queue.pop(0)
                pending[backend.submit(task)] = task
            for handle in backend.wait(list(pending), timeout=5.0):
                task = pending.pop(handle)
                rec = _record(task, backend.result(handle), classes)
                runs[_run_id(rec["method"], rec["preset"], rec["modalities"],
                             rec["seed"])] = rec
                with atomic_file(out) as tmp:
                    tmp.write_text(json.dumps(records, indent=1) + "\n", encoding="utf-8")
                mean = statistics.fmean(r["auroc"] for r in rec["results"].values())
                print(f"[{time.perf_counter() - start:6.0f} s] {rec['method']} "
                      f"{rec['preset']} seed {rec['seed']}: mean AUROC {mean:.3f}, "
                      f"trained in {rec['train_s']:.1f} s", flush=True)
    finally:
        backend.close()


def _cell(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.fmean(values):.3f} ± {statistics.stdev(values):.3f}"


def table(records: list[dict[str, Any]]) -> str:
    """Markdown table, one row per (method, preset, modalities), in the order given."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["method"], r["preset"], r["modalities"]), []).append(r)
    head = ("| method | preset | modalities | seeds | " + " | ".join(CONDITIONS)
            + " | mean | sun TPR@5%FPR | train s | worst seed: mean / worst condition |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for (method, preset, mods), runs in groups.items():
        per = {c: [r["results"][c]["auroc"] for r in runs] for c in CONDITIONS}
        means = [statistics.fmean(r["results"][c]["auroc"] for c in CONDITIONS) for r in runs]
        worst = min(range(len(runs)), key=lambda i: means[i])
        worst_cond = min(runs[worst]["results"][c]["auroc"] for c in CONDITIONS)
        tpr = [r["results"]["sun"]["tpr_at_5fpr"] for r in runs]
        lines.append(
            f"| {method} | {preset} | {mods} | {len(runs)} | "
            + " | ".join(_cell(per[c]) for c in CONDITIONS)
            + f" | {_cell(means)} | {_cell(tpr)} | "
            f"{statistics.fmean(r['train_s'] for r in runs):.1f} | "
            f"{means[worst]:.3f} / {worst_cond:.3f} |")
    return "\n".join(lines)


def threshold_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of the rates at each model's own threshold, mean over seeds:
    traversable rejected / untraversable accepted per condition (records that have them)."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        if all("traversable_rejected" in r["results"][c] for c in CONDITIONS):
            groups.setdefault((r["method"], r["preset"], r["modalities"]), []).append(r)
    head = "| method | preset | modalities | seeds | " + " | ".join(CONDITIONS) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for (method, preset, mods), runs in groups.items():
        cells = []
        for c in CONDITIONS:
            rej = statistics.fmean(r["results"][c]["traversable_rejected"] for r in runs)
            acc = statistics.fmean(r["results"][c]["untraversable_accepted"] for r in runs)
            cells.append(f"{100 * rej:.1f} % / {100 * acc:.1f} %")
        lines.append(f"| {method} | {preset} | {mods} | {len(runs)} | " + " | ".join(cells)
                     + " |")
    return "\n".join(lines)


def class_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of AUROC by hazard class, mean over conditions and seeds, one row per
    (method, preset, modalities) whose records have it; "none" is the negatives whose
    noisy label is wrong (traversable ground at a hazard's border)."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        if all("by_class" in r["results"][c] for c in CONDITIONS):
            groups.setdefault((r["method"], r["preset"], r["modalities"]), []).append(r)
    names = [n for n in HAZARD_NAMES.values()
             if any(n in r["results"][c]["by_class"] for rs in groups.values() for r in rs
                    for c in CONDITIONS)]
    head = "| method | preset | modalities | seeds | " + " | ".join(names) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for (method, preset, mods), runs in groups.items():
        cells = []
        for n in names:
            vals = [r["results"][c]["by_class"][n] for r in runs for c in CONDITIONS
                    if n in r["results"][c]["by_class"]]
            cells.append(f"{statistics.fmean(vals):.3f}" if vals else "-")
        lines.append(f"| {method} | {preset} | {mods} | {len(runs)} | " + " | ".join(cells)
                     + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("build/validation"))
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the validation set")
    ap.add_argument("--methods", default="all")
    ap.add_argument("--presets", default=DEFAULT_PRESET, help="comma-separated presets")
    ap.add_argument("--modalities", default="RGB+G+N")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per run")
    ap.add_argument("--out", type=Path, default=Path("build/quality.json"))
    args = ap.parse_args()

    root = ensure_data(args.data.resolve(), args.data_seed)
    spec = DataSpec(root=str(root), train=("train/pos",),
                    tests=tuple(TestSpec(c, f"{c}/pos", f"{c}/neg") for c in CONDITIONS))
    seeds = [int(s) for s in args.seeds.split(",")]
    tasks = [RunTask(RunKey("quality", preset, method, args.modalities, i), seed, spec,
                     TrainConfig(preset=preset, threads=args.threads))
             for method in parse_methods(args.methods)
             for preset in args.presets.split(",") for i, seed in enumerate(seeds)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    records = earlier_runs(args.out, data_identity(root))
    classes = {c: read_sample_hazards(root / c) for c in CONDITIONS}
    run_all(tasks, args.jobs, args.threads, args.out, records, classes)
    wanted = [records["runs"][_run_id(t.key.method, t.config.preset, t.key.modalities, t.seed)]
              for t in tasks]
    manifest = json.loads((root / "manifest.json").read_text())
    print(f"\nvalidation set {root} (seed {manifest.get('seed')}); AUROC, traversable = "
          f"positive class\n")
    print(table(wanted))
    print("\nAt each model's own threshold (traversable rejected / untraversable accepted, "
          "mean over seeds):\n")
    print(threshold_table(wanted))
    print("\nAUROC by hazard class (its negatives against all positives), mean over the "
          "conditions and seeds:\n")
    print(class_table(wanted))


if __name__ == "__main__":
    main()
