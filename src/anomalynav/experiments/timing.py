"""Inference time per method on a full frame, as the paper's Table III (ms and Hz at 848x480).

Each method is fitted for one epoch per stage on random patches (inference time does not
depend on the weights), then ``Detector.score_image`` is timed on a random frame stack of
the requested size: a few warm-up calls, then ``repeats`` timed calls (CUDA synchronised);
the table gives the median. The paper measured on an Nvidia Jetson Xavier (15 W mode):
autoencoder 9.4 ms, SVDD 4.6 ms, Real-NVP 42.9 ms.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anomalynav.errors import InputError
from anomalynav.experiments.grid import parse_methods

#: Table III of the paper (ms on a Jetson Xavier, 15 W, 848x480, RGB+G+N), by head.
PAPER_MS = {"ae": 9.4, "svdd": 4.6, "nvp": 42.9}
HEAD_TITLES = {"ae": "Autoencoder", "svdd": "SVDD", "nvp": "Real-NVP", "gauss": "Gauss baseline"}
DEFAULT_METHODS = ("ae", "svdd-hard", "nvp-fixed")


@dataclass
class TimingTable:
    """Median inference time per method; ``markdown()`` renders it as Table III."""

    modalities: str
    size: tuple[int, int]
    device: str
    threads: int
    repeats: int
    rows: list[dict[str, Any]] = field(default_factory=list)

    def markdown(self) -> str:
        """Table III layout: one column per method; ms, Hz and the paper's ms."""
        w, h = self.size
        cols = [f"{r['method']} ({HEAD_TITLES.get(r['head'], r['head'])})" for r in self.rows]
        ms = [f"{r['ms']:.1f}" for r in self.rows]
        hz = [f"{r['hz']:.1f}" for r in self.rows]
        paper = [f"{PAPER_MS[r['head']]:.1f}" if r["head"] in PAPER_MS else "–"
                 for r in self.rows]
        return "\n".join([
            f"Inference time, {self.modalities}, {w}x{h}, {self.device} "
            f"({self.threads} torch threads), median of {self.repeats} calls of "
            "Detector.score_image.",
            "",
            f"| {self.modalities} | " + " | ".join(cols) + " |",
            "|---" * (len(cols) + 1) + "|",
            "| time [ms] | " + " | ".join(ms) + " |",
            "| rate [Hz] | " + " | ".join(hz) + " |",
            "| paper, Jetson Xavier 15 W [ms] | " + " | ".join(paper) + " |", ""])

    def __str__(self) -> str:
        return self.markdown()


def _random_patches(n: int, modalities: str, seed: int) -> Any:
    from anomalynav.data.patchset import PatchSet

    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 32, 32, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return PatchSet(rgb=rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
                    depth=rng.uniform(0.5, 8.0, (n, 32, 32)).astype(np.float32),
                    points=rng.uniform(-3, 3, (n, 32, 32, 3)).astype(np.float32),
                    normals=normals, names=tuple(f"random/{i}" for i in range(n)),
                    modalities=modalities)


def run_timing(*, methods: Sequence[str] | str = DEFAULT_METHODS, modalities: str = "RGB+G+N",
               size: tuple[int, int] = (848, 480), device: str = "auto", repeats: int = 20,
               warmup: int = 3, seed: int = 0) -> TimingTable:
    """Time ``Detector.score_image`` per method on a ``size`` = (width, height) frame.

    Args:
        methods: method names (default: one per base approach, as Table III) or ``"all"``.
        modalities: the modality set of the frame stack.
        size: (width, height) of the frame (the paper: 848x480).
        device: ``auto``, ``cpu``, ``cuda``.
        repeats, warmup: timed and untimed calls per method.
    Returns:
        A ``TimingTable`` (``str()`` / ``.markdown()`` gives Table III).
    Raises:
        InputError: when this version of the Detector has no ``score_image`` (dense
            full-frame scoring), or for a bad option.
    """
    import torch

    from anomalynav.data.modalities import ModalitySet
    from anomalynav.models.detector import Detector
    from anomalynav.models.methods import METHODS

    if not callable(getattr(Detector, "score_image", None)):
        raise InputError("timing needs Detector.score_image (dense scoring of a full frame), "
                         "which this version of anomalynav does not have yet")
    method_list = parse_methods(methods)
    ms = ModalitySet.parse(modalities)
    w, h = (int(v) for v in size)
    if w < 32 or h < 32:
        raise InputError(f"frame size {w}x{h} is too small (at least 32x32)")
    if repeats < 1 or warmup < 0:
        raise InputError("repeats must be >= 1 and warmup >= 0")
    patches = _random_patches(64, str(ms), seed)
    frame = np.random.default_rng(seed).uniform(0, 1, (ms.n_channels, h, w)).astype(np.float32)
    table = TimingTable(modalities=str(ms), size=(w, h), device="", threads=0, repeats=repeats)
    for m in method_list:
        det = Detector(method=m, modalities=str(ms), epochs=1, ae_epochs=1, seed=seed,
                       device=device).fit(patches, progress=False)
        dev = det.device_
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        for _ in range(warmup):
            det.score_image(frame)
        sync()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            det.score_image(frame)
            sync()
            times.append(1000.0 * (time.perf_counter() - t0))
        med = statistics.median(times)
        table.rows.append({"method": m, "head": METHODS[m].head, "ms": med,
                           "hz": 1000.0 / med, "ms_min": min(times), "ms_max": max(times)})
        table.device = str(dev)
    table.threads = torch.get_num_threads()
    return table


__all__ = ["DEFAULT_METHODS", "PAPER_MS", "TimingTable", "run_timing"]
