"""The demo's online step: a walk whose light changes, scored by the frozen gauss model,
by online adaptation from it and by online learning from scratch (issue 16)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from anomalynav.data.sortie import read_sortie
from anomalynav.models.detector import Detector
from anomalynav.online import OnlineLearner
from anomalynav.online.evaluate import (
    PerFrame,
    auroc_curves,
    condition_spans,
    learner_pixels,
    model_pixels,
    window_auroc,
)
from anomalynav.sim import SimSettings, simulate_sortie
from anomalynav.viz.figures import auroc_over_time_figure

#: The conditions the demo's online walk goes through, in equal spans of time.
SCHEDULE = "sun,twilight,rain"
#: Frames per AUROC window.
WINDOW = 10


def online_walk(run: Path, out: Path, frames: int, seed: int, progress: bool = True
                ) -> dict[str, Any]:
    """Simulate the site walk through ``SCHEDULE`` (``frames`` frames, 424x240) into
    ``out``, score it three ways and return each span's pixel AUROC per stream, the
    windowed curves and ``figure`` (PNG bytes of AUROC over walking time)."""
    simulate_sortie(out, SimSettings(world="site", condition=SCHEDULE, frames=frames,
                                     seed=seed, resolution=(424, 240)), progress=progress)
    sortie = read_sortie(out)
    base = Detector.load(run, device="cpu")
    streams: dict[str, PerFrame] = {"frozen": model_pixels(base, sortie)}
    updates = {}
    for name, start in (("adapted", base), ("from scratch", None)):
        streamed = learner_pixels(OnlineLearner(start, sortie.K, sortie.width, sortie.height),
                                  sortie)
        streams[name], updates[name] = streamed.pixels, streamed.refits
    spans = condition_spans(sortie)
    stamps = sortie.stamps
    rows = [{"condition": sp["condition"], "frames": [sp["first_frame"], sp["last_frame"]],
             **{name: window_auroc(per, range(sp["first_frame"], sp["last_frame"] + 1))
                for name, per in streams.items()}} for sp in spans]
    overall = {name: window_auroc(per, range(len(sortie))) for name, per in streams.items()}
    curves = auroc_curves(streams, stamps, WINDOW)
    changes = [(float(stamps[sp["first_frame"]] - stamps[0]), sp["condition"]) for sp in spans]
    print("  online: pixel AUROC frozen / adapted / from scratch: " + ", ".join(
        f"{r['condition']} " + " / ".join(f"{r[n]:.3f}" if r[n] is not None else "–"
                                          for n in streams) for r in rows), flush=True)
    return {"sortie": str(out), "frames": frames, "window": WINDOW, "spans": rows,
            "overall": overall, "refits": updates, "curves": curves,
            "figure": auroc_over_time_figure(curves, changes)}
