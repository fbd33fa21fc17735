"""Settings of a study, validated once when they are made (by the CLI or a script).

``StudySettings`` holds what every study shares (data root, study folder, runs, training,
training-set limit, seed, backend); ``TableSettings`` and ``IncrementalSettings`` add what
Table I and the incremental study need. A bad value is one ``InputError`` line naming the
CLI option, raised before any folder is read or written.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anomalynav.data.modalities import ModalitySet
from anomalynav.errors import InputError
from anomalynav.experiments.backends import Backend, check_backend_options, make_backend
from anomalynav.experiments.grid import parse_methods, parse_modality_sets
from anomalynav.experiments.runner import TrainConfig


@dataclass(frozen=True, kw_only=True)
class BackendSettings:
    """Where a study's runs execute.

    Args:
        kind: ``local`` (``jobs`` worker processes; 1 = in this process) or ``ray`` (Ray
            core tasks, one per run).
        jobs: local worker processes.
        address: Ray cluster address (None: start a local Ray instance).
        threads: torch threads per run on the local backend (default: CPUs // jobs; on a
            busy machine 1 avoids OpenMP oversubscription, which can be 5x slower).
        cpus_per_task: Ray only: CPUs (and torch threads) per task.
        ray_num_cpus, ray_temp_dir: Ray only, for a local instance: CPUs and session folder.
    """

    kind: str = "local"
    jobs: int = 1
    address: str | None = None
    threads: int | None = None
    cpus_per_task: int = 1
    ray_num_cpus: int | None = None
    ray_temp_dir: str | None = None

    def __post_init__(self) -> None:
        check_backend_options(self.kind, jobs=self.jobs, address=self.address,
                              threads=self.threads)

    def make(self) -> Backend:
        """Start the backend these settings describe."""
        ray = ({"cpus_per_task": self.cpus_per_task, "num_cpus": self.ray_num_cpus,
                "temp_dir": self.ray_temp_dir} if self.kind == "ray" else {})
        return make_backend(self.kind, jobs=self.jobs, address=self.address,
                            threads=self.threads, **ray)


@dataclass(frozen=True, kw_only=True)
class StudySettings:
    """What every study shares.

    Args:
        data_root: root of the patch folders (resolved to an absolute path here).
        out: the study folder; its ``results.sqlite`` holds one row per finished run.
            Rerunning with the same settings skips finished runs; other data folders or
            training settings are refused (they would mix incomparable runs).
        runs: runs per cell (Table I) or per training set (incremental study).
        training: preset, epoch overrides and device of every run (``anomalynav.models.
            train``); its ``threads`` are set from the backend. Device is recorded per run,
            not part of the settings check.
        train_limit: train on a seeded subsample of this many patches (the same for every
            run of the study; None: all).
        seed: study seed; each run's seed derives from (seed, method, modalities, run).
        backend: where the runs execute.
        progress: progress bar (a line per run when stderr is not a terminal).
    """

    data_root: Path
    out: Path
    runs: int = 1
    training: TrainConfig = field(default_factory=TrainConfig)
    train_limit: int | None = None
    seed: int = 0
    backend: BackendSettings = field(default_factory=BackendSettings)
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_root", Path(self.data_root).resolve())
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "seed", int(self.seed))
        if self.runs < 1:
            raise InputError(f"runs must be at least 1, got {self.runs}")
        if self.train_limit is not None and self.train_limit < 2:
            raise InputError(f"--train-limit must be at least 2, got {self.train_limit}")

    def recorded(self) -> dict[str, Any]:
        """The training settings a study stores and a resume must match."""
        return {"preset": self.training.preset, "epochs": self.training.epochs,
                "ae_epochs": self.training.ae_epochs, "train_limit": self.train_limit,
                "seed": self.seed}


@dataclass(frozen=True, kw_only=True)
class TableSettings(StudySettings):
    """Table I: every (method, modality set, run) trained on ``train``, tested on pos / neg.

    Args:
        train: training folders under ``data_root`` (searched recursively). An extracted
            sortie (a folder with ``pos/`` and ``neg/``) stands for its ``pos/``.
        pos, neg: test folders of traversable / untraversable patches.
        methods: ``"all"`` (the 8 columns) or a list / comma-separated string of names;
            kept as the canonical tuple in the paper's column order.
        modalities: ``"table1"`` (the paper's 13 rows in its order) or a list of sets; kept
            as a tuple of canonical sets.
        runs: runs per cell (the paper: 10). Run r of every cell is done before run r + 1.
    """

    train: tuple[str, ...]
    pos: str
    neg: str
    methods: tuple[str, ...] | str = "all"
    modalities: tuple[str, ...] | str = "table1"
    runs: int = 10

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "train", tuple(self.train))
        if not self.train:
            raise InputError("no training folder given (--train)")
        object.__setattr__(self, "methods", parse_methods(self.methods))
        object.__setattr__(self, "modalities", parse_modality_sets(self.modalities))


@dataclass(frozen=True, kw_only=True)
class IncrementalSettings(StudySettings):
    """The incremental study: ``base``, then base + each of ``add`` in turn, on every test.

    Args:
        base: the base training folder.
        add: folders added one by one (cumulative: step k trains on base + add[:k]).
        test: {condition: (positive folder, negative folder)}; see ``parse_test_specs``.
        method, modalities: the detector (paper: nvp-fixed, RGB+D); kept canonical.
        runs: runs per step (the table gives mean ± std; figures show run 0).
        train_limit: here at most this many patches *per training folder* (the paper used
            ~500 per set).
    """

    base: str
    add: tuple[str, ...] = ()
    test: Mapping[str, tuple[str, str]]
    method: str = "nvp-fixed"
    modalities: str = "RGB+G+N"
    runs: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "add", tuple(self.add))
        object.__setattr__(self, "test", dict(self.test))
        if not self.test:
            raise InputError("no test condition given (--test COND=POS,NEG)")
        object.__setattr__(self, "modalities", str(ModalitySet.parse(self.modalities)))
        object.__setattr__(self, "method", parse_methods([self.method])[0])


__all__ = ["BackendSettings", "IncrementalSettings", "StudySettings", "TableSettings"]
