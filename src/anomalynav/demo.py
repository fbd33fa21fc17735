"""The end-to-end demo behind ``make demo``: simulate, extract, train, evaluate, report.

Training data come from ``base`` sorties (park/forest/farm, positives only: footholds);
test data from one ``site`` sortie per condition (positives from footholds, negatives from
the simulator's ground truth). Three models are compared: nvp-fixed on RGB+G+N (the
paper's best), the autoencoder on RGB+G+N, and nvp-fixed on RGB alone.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from anomalynav import __version__
from anomalynav.atomic import atomic_file

CONDITIONS = ("sun", "twilight", "rain", "wet", "fire")


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo; the defaults finish in about 15 minutes on 2 cores."""

    base_sorties: int = 3
    base_frames: int = 60
    site_frames: int = 50
    test_limit: int = 400
    seed: int = 0
    models: tuple[tuple[str, str], ...] = (("nvp-fixed", "RGB+G+N"), ("ae", "RGB+G+N"),
                                           ("nvp-fixed", "RGB"))


class _Timer:
    """Wall time per named stage, for the report."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        print(f"== {name}", flush=True)
        t0 = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def model_name(method: str, modalities: str) -> str:
    return f"{method} {modalities}"


def run_demo(out: str | Path, config: DemoConfig = DemoConfig(), progress: bool = True
             ) -> Path:
    """Run the whole demo into ``out``; returns the path of ``report.html``."""
    from anomalynav.data.anna import load_anna
    from anomalynav.detector import Detector
    from anomalynav.extract import extract_sortie
    from anomalynav.metrics import evaluate_scores
    from anomalynav.sim import contact_sheet, simulate_sortie

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    sorties, patches = out / "sorties", out / "patches"
    base_names = [f"base_{i}" for i in range(config.base_sorties)]
    site_names = [f"site_{c}" for c in CONDITIONS]

    with timer.stage("simulate"):
        for i, name in enumerate(base_names):
            simulate_sortie(sorties / name, world="base", condition="sun",
                            frames=config.base_frames, seed=config.seed + i, progress=progress)
        for cond, name in zip(CONDITIONS, site_names, strict=True):
            simulate_sortie(sorties / name, world="site", condition=cond,
                            frames=config.site_frames, seed=config.seed + 100,
                            progress=progress)
    summaries = {}
    with timer.stage("extract"):
        for name in base_names:
            summaries[name] = extract_sortie(sorties / name, patches / name,
                                             seed=config.seed, progress=progress)
        for name in site_names:
            summaries[name] = extract_sortie(sorties / name, patches / name, negatives="gt",
                                             limit=config.test_limit, seed=config.seed,
                                             progress=progress)
    with timer.stage("contact sheets"):
        sheets = {name: contact_sheet(sorties / name, out / "sheets" / f"{name}.png")
                  for name in [base_names[0], *site_names]}

    results: list[dict] = []
    scores: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {c: {} for c in CONDITIONS}
    test_sets = {}
    for method, modalities in config.models:
        name = model_name(method, modalities)
        run = out / "runs" / name.replace(" ", "_")
        with timer.stage(f"train {name}"):
            train = load_anna(patches, [f"{b}/pos" for b in base_names], modalities=modalities,
                              progress=progress)
            det = Detector(method=method, modalities=modalities, seed=config.seed)
            det.fit(train, log_dir=None, progress=progress)
            det.save(run)
        with timer.stage("evaluate"):
            for cond, site in zip(CONDITIONS, site_names, strict=True):
                pos = load_anna(patches, [f"{site}/pos"], modalities=modalities,
                                progress=False)
                neg = load_anna(patches, [f"{site}/neg"], modalities=modalities,
                                progress=False)
                test_sets[cond] = (pos, neg)
                s_pos, s_neg = det.score(pos), det.score(neg)
                scores[cond][name] = (s_pos, s_neg)
                results.append({"model": name, "method": method, "modalities": modalities,
                                "condition": cond, **evaluate_scores(s_pos, s_neg),
                                "threshold": float(det.threshold_), "run": str(run)})
                print(f"  {name:<20} {cond:<9} AUROC {results[-1]['auroc']:.3f}  "
                      f"TPR@5%FPR {results[-1]['tpr_at_5fpr']:.3f}", flush=True)

    payload = {"version": __version__, "config": asdict(config), "results": results,
               "stage_seconds": timer.seconds, "extraction": summaries}
    with atomic_file(out / "results.json") as tmp:
        tmp.write_text(json.dumps(payload, indent=1, default=str) + "\n")
    from anomalynav.demo_report import write_demo_report

    report = write_demo_report(out / "report.html", results=results, scores=scores,
                               test_sets=test_sets, sheets=sheets, timings=timer.seconds,
                               config=config)
    total = sum(timer.seconds.values())
    print(f"demo finished in {total / 60:.1f} min; report: {report.resolve()}")
    return report
