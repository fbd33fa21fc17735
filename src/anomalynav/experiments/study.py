"""Table I as a resumable grid: ``run_table(TableSettings(...))``.

Each cell (method x modality set) is trained ``runs`` times on the training folders and
tested on one pos / neg pair; the driver in ``anomalynav.experiments.driver`` runs the grid
and ``anomalynav.experiments.table`` renders it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from anomalynav import __version__
from anomalynav.experiments.db import ResultsDB, check_study_out, open_study_db
from anomalynav.experiments.driver import print_summary, run_study_grid
from anomalynav.experiments.grid import derive_seed, table_grid
from anomalynav.experiments.runner import (
    DataSpec,
    RunTask,
    TestSpec,
    TrainConfig,
    check_folders,
    load_data,
    training_folder,
)
from anomalynav.experiments.settings import TableSettings

TABLE1_STUDY = "table1"
#: Settings of a Table I study that every run must share (a resume must match them).
TABLE1_COMPARE = ("kind", "train", "pos", "neg", "preset", "epochs", "ae_epochs",
                  "train_limit", "seed")


def _request(db: ResultsDB, study: str, **grid: Any) -> None:
    """Remember the latest requested grid of ``study`` (the report shows progress against it)."""
    db.set_meta(f"request:{study}", json.dumps(grid, sort_keys=True))


def run_table(settings: TableSettings) -> Path:
    """Train and evaluate every (method, modality set, run) of Table I; resumable.

    Every check runs before the study folder is made; the patches are loaded once here, so
    a bad file fails before a worker starts. Returns the study folder.
    """
    s = settings
    root = s.data_root
    check_folders(root, [*s.train, s.pos, s.neg])
    train_folders = tuple(training_folder(root, f) for f in s.train)
    grid = table_grid(s.methods, s.modalities, s.runs, TABLE1_STUDY)
    out = check_study_out(s.out)
    record = {"kind": "table1", "data_root": str(root), "train": list(train_folders),
              "pos": s.pos, "neg": s.neg, **s.recorded(), "version": __version__}
    data = DataSpec(root=str(root), train=train_folders,
                    tests=(TestSpec("test", s.pos, s.neg),), train_limit=s.train_limit,
                    limit_seed=s.seed)
    load_data(data)  # bad files fail here, once, before the study folder or a worker starts
    db = open_study_db(out)
    try:
        db.ensure_study(TABLE1_STUDY, record, TABLE1_COMPARE)
        _request(db, TABLE1_STUDY, methods=list(s.methods), modalities=list(s.modalities),
                 runs=int(s.runs))

        def tasks(config: TrainConfig) -> list[RunTask]:
            return [RunTask(key=k, seed=derive_seed(s.seed, k.method, k.modalities, k.run),
                            data=data, config=config) for k in grid]

        summary = run_study_grid(db, s, tasks, desc="Table I")
    finally:
        db.close()
    if s.progress:
        print_summary(summary, out)
    return out


__all__ = ["TABLE1_STUDY", "run_table"]
