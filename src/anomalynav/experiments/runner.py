"""One run of a study: load (cached) data, train a Detector, score the test sets.

Everything a run needs travels in a ``RunTask`` (plain, picklable, hashable values), so the
same function runs in the driver process, in a local worker process or in a Ray task, and
gives the same numbers for the same task on the same number of torch threads.

Data are loaded once per process: ``load_data`` caches each folder's raw patches (all
modalities; ``load_anna`` reads every raw array anyway) and each assembled training / test
set, keyed by the data spec.
"""

from __future__ import annotations

import functools
import os
import socket
import time
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError
from anomalynav.experiments.db import EvalResult
from anomalynav.experiments.grid import RunKey
from anomalynav.models.methods import DEFAULT_PRESET


@dataclass(frozen=True)
class TestSpec:
    """One test set: a name (``test`` for Table I, a condition in the incremental study)."""

    name: str
    pos: str
    neg: str


@dataclass(frozen=True)
class DataSpec:
    """Where a run's data live and how the training set is cut down.

    Args:
        root: the data root (absolute path); folders are relative to it.
        train: training folders, concatenated in order.
        tests: the test sets.
        train_limit: keep at most this many training patches (None: all). The subsample is
            seeded by ``limit_seed`` only, so every run of a study trains on the same patches.
        limit_per_folder: apply ``train_limit`` to each training folder separately (the
            incremental study: ~500 patches per sortie, as in the paper) instead of to the
            concatenation.
        limit_seed: seed of the subsample (the study seed).
    """

    root: str
    train: tuple[str, ...]
    tests: tuple[TestSpec, ...]
    train_limit: int | None = None
    limit_per_folder: bool = False
    limit_seed: int = 0


@dataclass(frozen=True)
class TrainConfig:
    """Detector settings shared by every run of a study (see ``anomalynav.models.train``)."""

    preset: str = DEFAULT_PRESET
    epochs: int | None = None
    ae_epochs: int | None = None
    device: str = "auto"
    #: torch intra-op threads for the run (None: leave torch's setting alone).
    threads: int | None = None

    def __post_init__(self) -> None:
        for name, value in (("epochs", self.epochs), ("ae-epochs", self.ae_epochs)):
            if value is not None and value < 1:
                raise InputError(f"--{name} must be at least 1, got {value}")


@dataclass(frozen=True)
class RunTask:
    """Everything one run needs: its key, its seed, the data and the training settings."""

    key: RunKey
    seed: int
    data: DataSpec
    config: TrainConfig


@dataclass
class RunOutcome:
    """A finished run: the database row (without results) and one result per test set."""

    key: RunKey
    row: dict[str, Any]
    results: list[EvalResult] = field(default_factory=list)


@dataclass(frozen=True)
class LoadedData:
    """Raw patches of a data spec (modalities are applied per run)."""

    train: PatchSet
    tests: tuple[tuple[str, PatchSet, PatchSet], ...]


def subsample_index(n: int, limit: int | None, seed: int, salt: str = "") -> np.ndarray:
    """Sorted indices of a seeded subsample of ``limit`` out of ``n`` (all if n <= limit)."""
    if limit is None or n <= limit:
        return np.arange(n)
    rng = np.random.default_rng([int(seed), zlib.crc32(f"train_limit|{salt}".encode())])
    return np.sort(rng.choice(n, size=int(limit), replace=False))


@functools.lru_cache(maxsize=32)
def _folder(root: str, folder: str) -> PatchSet:
    """Raw patches of one folder, loaded once per process."""
    from anomalynav.data.anna import load_anna

    return load_anna(root, [folder], modalities="RGB", progress=False)


@functools.lru_cache(maxsize=8)
def load_data(spec: DataSpec) -> LoadedData:
    """Load (once per process) the training and test patches of ``spec``."""
    if spec.limit_per_folder:
        parts = [_folder(spec.root, f) for f in spec.train]
        parts = [p.subset(subsample_index(len(p), spec.train_limit, spec.limit_seed, f))
                 for p, f in zip(parts, spec.train, strict=True)]
        train = parts[0] if len(parts) == 1 else PatchSet.concat(parts)
    else:
        parts = [_folder(spec.root, f) for f in spec.train]
        train = parts[0] if len(parts) == 1 else PatchSet.concat(parts)
        train = train.subset(subsample_index(len(train), spec.train_limit, spec.limit_seed))
    tests = tuple((t.name, _folder(spec.root, t.pos), _folder(spec.root, t.neg))
                  for t in spec.tests)
    return LoadedData(train=train, tests=tests)


def training_folder(root: str | Path, folder: str) -> str:
    """``folder``, or ``folder/pos`` when it is an extracted sortie (has ``pos/`` and ``neg/``).

    Training must never see negatives: ``load_anna`` searches folders recursively, so an
    extract output given whole would mix its ``neg/`` patches into the training set. Any
    other folder holding a ``neg`` or ``*_neg`` folder (ANNA's naming) is refused.
    """
    path = Path(root) / folder
    if (path / "pos").is_dir() and (path / "neg").is_dir():
        return (Path(folder) / "pos").as_posix()
    for dirpath, dirnames, _ in os.walk(path, followlinks=True):
        for d in dirnames:
            if d == "neg" or d.endswith("_neg"):
                raise InputError("training folder holds negatives (a neg/ or *_neg folder); "
                                 "give only folders of traversable patches",
                                 Path(dirpath) / d)
    return folder


def _clean_scores(scores: np.ndarray) -> tuple[np.ndarray, int]:
    """Scores with NaN / +inf mapped to the largest float (most anomalous), -inf to lowest.

    A diverged model can give non-finite scores; ranking them as most anomalous keeps the
    run in the table (its AUROC shows the damage) and the count is recorded.
    """
    s = np.asarray(scores, dtype=np.float64)
    bad = ~np.isfinite(s)
    if not bad.any():
        return s, 0
    big = np.finfo(np.float64).max
    return np.nan_to_num(s, nan=big, posinf=big, neginf=-big), int(bad.sum())


def execute(task: RunTask, data: LoadedData | None = None) -> RunOutcome:
    """Train and evaluate one run; ``data`` if preloaded (Ray), else the process cache."""
    import torch

    from anomalynav import __version__
    from anomalynav.metrics import evaluate_scores
    from anomalynav.models.detector import Detector

    started = time.time()
    cpu0 = time.process_time()
    old_threads = torch.get_num_threads()
    if task.config.threads is not None:
        torch.set_num_threads(int(task.config.threads))
    try:
        data = data if data is not None else load_data(task.data)
        ms = task.key.modalities
        cfg = task.config
        det = Detector(method=task.key.method, modalities=ms, preset=cfg.preset,
                       epochs=cfg.epochs, ae_epochs=cfg.ae_epochs, seed=task.seed,
                       device=cfg.device)
        t0 = time.perf_counter()
        det.fit(data.train.with_modalities(ms), progress=False)
        train_s = time.perf_counter() - t0
        results = []
        t0 = time.perf_counter()
        for name, pos, neg in data.tests:
            s_pos, bad_pos = _clean_scores(det.score(pos.with_modalities(ms)))
            s_neg, bad_neg = _clean_scores(det.score(neg.with_modalities(ms)))
            m = evaluate_scores(s_pos, s_neg)
            results.append(EvalResult(test=name, auroc=m["auroc"], tpr_at_5fpr=m["tpr_at_5fpr"],
                                      n_pos=len(s_pos), n_neg=len(s_neg), scores_pos=s_pos,
                                      scores_neg=s_neg, n_nonfinite=bad_pos + bad_neg))
        test_s = time.perf_counter() - t0
        cpu_s = time.process_time() - cpu0
        row = {"seed": task.seed, "n_train": len(data.train), "threshold": det.threshold_,
               "train_s": train_s,
               "test_s": test_s, "cpu_s": cpu_s, "version": __version__,
               "host": socket.gethostname(),
               "worker": f"pid {os.getpid()}", "started_at": started,
               "settings": {**asdict(cfg), "threads": torch.get_num_threads(),
                            "device_used": str(det.device_), "training": det.settings_,
                            "train_limit": task.data.train_limit,
                            "limit_per_folder": task.data.limit_per_folder,
                            "train_folders": list(task.data.train),
                            "threshold": det.threshold_}}
        return RunOutcome(key=task.key, row=row, results=results)
    finally:
        torch.set_num_threads(old_threads)


def check_folders(root: str | Path, folders: Sequence[str]) -> None:
    """InputError for a data root or folder that does not exist (before any work starts)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("data root not found" if not root.exists() else "not a folder", root)
    for f in folders:
        if not (root / f).is_dir():
            raise InputError("folder not found" if not (root / f).exists() else
                             "not a folder", root / f)


__all__ = ["DataSpec", "LoadedData", "RunOutcome", "RunTask", "TestSpec", "TrainConfig",
           "check_folders", "execute", "load_data", "subsample_index", "training_folder"]
