"""Learning while walking (issue 16): pixel AUROC over time on a sortie whose light changes.

A site sortie (848x480, D435-like, world 0; ``--world valsite``: the validation set's
ground, materials and hazards no training sortie has) is walked once while the condition changes
(``--schedule``, default sun, then twilight, then rain, equal spans of time). Its frames are
scored, in time order, by:

- **frozen**: the gauss model trained offline on the footholds of sunny ``base`` sorties
  (park, forest, farm; never the site);
- **adapted**: ``anomalynav online`` starting from the frozen model;
- **scratch**: ``anomalynav online --from-scratch``;
- **retrained**: for each span, the gauss model trained offline on the same sunny sorties
  plus ``base`` sorties of that span's condition (the paper's incremental study), scoring
  that span's frames: what a model retrained with the new condition's data would give.

Pixel AUROC (labelled pixels with a score within the map's 0.3-4 m, every 2nd row and
column) is computed over windows of ``--window`` frames. Recovery after a change: seconds
of walking from the change to the end of the first window from which the model stays
within 0.02 of the retrained model on every later window of that span. Also: AUROC over
the whole sortie per model, and the adapted learner's per-frame wall time (scoring +
update, frames read from disk beforehand, on the threads given by ``--threads``). The
learner only ever sees footholds; labels are read here, after scoring, to compute the metrics.

    .venv/bin/python benchmarks/bench_online.py [--work /tmp/anomalynav-online]
        [--schedule sun,twilight,rain] [--frames 320] [--window 10] [--threads 2]
        [--out docs/online.json] [--plot docs/online.png]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from anomalynav.cores import thread_limit
from anomalynav.data.anna import load_anna
from anomalynav.data.sortie import read_sortie
from anomalynav.models.detector import Detector
from anomalynav.online import OnlineLearner, OnlineSettings
from anomalynav.online.evaluate import (
    PerFrame,
    auroc_curves,
    condition_spans,
    learner_pixels,
    model_pixels,
    recovery,
    window_auroc,
)
from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
from anomalynav.sim import SimSettings, simulate_sortie
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.viz.figures import auroc_over_time_figure

#: Base sorties per condition (60 frames each), as bench_navigate trains.
PER_CONDITION = 3


def base_patches(work: Path, cond: str, ci: int) -> list[str]:
    """Simulate and extract ``PER_CONDITION`` base sorties of ``cond`` (cached)."""
    names = []
    for i in range(PER_CONDITION):
        name = f"base_{cond}_{i}"
        sortie, patches = work / "sorties" / name, work / "patches" / name
        if not (patches / "summary.json").exists():
            simulate_sortie(sortie, SimSettings(world="base", condition=cond, frames=60,
                                                seed=1000 + 10 * ci + i), progress=False)
            extract_sortie(sortie, patches, ExtractSettings(seed=0), progress=False)
        names.append(f"{name}/pos")
    return names


def gauss_model(work: Path, conditions: tuple[str, ...]) -> Detector:
    """A gauss RGB+G+N model on the base sorties of ``conditions`` (sun first)."""
    names = [n for c in conditions for n in base_patches(work, c, list(CONDITIONS).index(c))]
    train = load_anna(work / "patches", names, modalities="RGB+G+N", progress=False)
    return Detector(method="gauss", modalities="RGB+G+N", seed=0).fit(train, progress=False)


def score_streams(work: Path, sortie_path: Path) -> tuple[dict[str, PerFrame], list[float]]:
    """Labelled scores per frame of every model; the adapted learner's per-frame seconds
    (cached in ``work/<sortie>-streams.npz``)."""
    cache = work / f"{sortie_path.name}-streams.npz"
    if cache.exists():
        return _read_cache(cache)
    sortie = read_sortie(sortie_path)
    spans = condition_spans(sortie)
    frozen = gauss_model(work, ("sun",))
    out: dict[str, PerFrame] = {}
    out["frozen"] = model_pixels(frozen, sortie, progress=True)
    out["retrained"] = {}
    for span in spans:
        det = frozen if span["condition"] == "sun" else gauss_model(
            work, ("sun", span["condition"]))
        frames = range(span["first_frame"], span["last_frame"] + 1)
        out["retrained"].update(model_pixels(det, sortie, frames=list(frames)))
    streamed = {name: learner_pixels(OnlineLearner(base, sortie.K, sortie.width,
                                                   sortie.height, OnlineSettings()), sortie)
                for name, base in (("adapted", frozen), ("scratch", None))}
    out.update({name: st.pixels for name, st in streamed.items()})
    seconds = streamed["adapted"].seconds
    _write_cache(cache, out, seconds)
    return out, seconds


def _write_cache(path: Path, streams: dict[str, PerFrame], seconds: list[float]) -> None:
    """Store every stream's per-frame labelled scores and the per-frame seconds (npz)."""
    arrays = {f"{name}/{i}/{k}": v[k] for name, per in streams.items()
              for i, v in per.items() for k in (0, 1)}
    np.savez(path, seconds=np.array(seconds), **arrays)


def _read_cache(path: Path) -> tuple[dict[str, PerFrame], list[float]]:
    """Inverse of ``_write_cache``."""
    data = np.load(path)
    streams: dict[str, PerFrame] = {}
    for key in data.files:
        if key == "seconds":
            continue
        name, i, k = key.split("/")
        pair = streams.setdefault(name, {}).setdefault(int(i), (np.zeros(0), np.zeros(0)))
        streams[name][int(i)] = (data[key], pair[1]) if k == "0" else (pair[0], data[key])
    return streams, data["seconds"].tolist()


def main() -> None:
    """Simulate (cached), score the four streams (cached), print and write the results."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/anomalynav-online"))
    ap.add_argument("--world", default="site", choices=("site", "valsite"),
                    help="valsite: ground materials and hazards training never saw")
    ap.add_argument("--schedule", default="sun,twilight,rain")
    ap.add_argument("--frames", type=int, default=320)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    schedule = tuple(args.schedule.split(","))
    sortie_path = (args.work / "sorties"
                   / f"{args.world}_{'-'.join(schedule)}_{args.frames}")
    t0 = time.perf_counter()
    with thread_limit(args.threads, load_torch=True):
        if not (sortie_path / "sortie.json").exists():
            simulate_sortie(sortie_path, SimSettings(world=args.world, condition=args.schedule,
                                                     frames=args.frames, seed=7))
        streams, seconds = score_streams(args.work, sortie_path)
    sortie = read_sortie(sortie_path)
    stamps = sortie.stamps
    spans = condition_spans(sortie)
    n = len(sortie)
    curves = auroc_curves(streams, stamps, args.window)
    result = {
        "sortie": str(sortie_path), "frames": n, "resolution": [sortie.width, sortie.height],
        "duration_s": float(stamps[-1] - stamps[0]), "window_frames": args.window,
        "threads": args.threads,
        "overall": {name: window_auroc(per, range(n)) for name, per in streams.items()},
        "spans": recovery(streams, spans, stamps, args.window, "retrained"),
        "frame_seconds": {"median": float(np.median(seconds)),
                          "p90": float(np.quantile(seconds, 0.9)), "max": float(max(seconds))},
        "curves": curves, "wall_s": time.perf_counter() - t0}
    print(json.dumps({k: v for k, v in result.items() if k != "curves"}, indent=1))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    if args.plot:
        changes = [(float(stamps[sp["first_frame"]] - stamps[0]), sp["condition"])
                   for sp in spans]
        args.plot.write_bytes(auroc_over_time_figure(curves, changes))


if __name__ == "__main__":
    main()
