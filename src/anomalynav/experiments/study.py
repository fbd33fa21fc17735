"""Table I as a resumable grid (``run_table``) and the driver loop shared by all studies.

The driver (``run_grid``) goes through the grid in order; for each run not yet in the
database it claims the run, submits it to the backend, and writes the row when it comes
back. At most ``backend.slots`` runs are in flight, so a second driver on the same study
folder (or a rerun after a crash) finds everything else unclaimed. Ctrl-C stops the runs in
flight and releases their claims; SIGKILL leaves claims whose owner is dead, which the next
start on this host takes over at once (elsewhere: when the lease expires).
"""

from __future__ import annotations

import json
import logging
import sqlite3
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tqdm import tqdm

from anomalynav import __version__
from anomalynav.errors import InputError
from anomalynav.experiments.backends import Backend, RunFailed, check_backend_options, make_backend
from anomalynav.experiments.db import LEASE_S, ResultsDB, check_study_out, open_study_db
from anomalynav.experiments.grid import (
    RunKey,
    derive_seed,
    parse_methods,
    parse_modality_sets,
    table_grid,
)
from anomalynav.experiments.runner import (
    DataSpec,
    RunTask,
    TestSpec,
    TrainConfig,
    check_folders,
    load_data,
    training_folder,
)

log = logging.getLogger(__name__)

TABLE1_STUDY = "table1"
#: Settings of a Table I study that every run must share (a resume must match them).
TABLE1_COMPARE = ("kind", "train", "pos", "neg", "preset", "epochs", "ae_epochs",
                  "train_limit", "seed")


@dataclass
class GridSummary:
    """What one ``run_grid`` call did."""

    total: int = 0
    done_before: int = 0
    done_now: int = 0
    failed: list[str] = field(default_factory=list)
    elsewhere: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def _fmt_eta(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class _Progress:
    """A tqdm bar over the grid on a terminal; one line per run with an ETA otherwise."""

    def __init__(self, total: int, initial: int, desc: str, enabled: bool) -> None:
        self.total, self.n, self.initial = total, initial, initial
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.bar = tqdm(total=total, initial=initial, unit="run", desc=desc,
                        disable=not self.tty, dynamic_ncols=True, smoothing=0.05)
        if enabled and not self.tty:
            print(f"{desc}: {initial}/{total} runs already done", file=sys.stderr, flush=True)

    def update(self, text: str) -> None:
        self.n += 1
        if self.tty:
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(1)
        elif self.enabled:
            elapsed = time.perf_counter() - self.t0
            done_here = self.n - self.initial
            eta = elapsed / done_here * (self.total - self.n) if done_here else 0.0
            print(f"[{self.n}/{self.total}] {text}  elapsed {_fmt_eta(elapsed)}, "
                  f"left ~{_fmt_eta(eta)}", file=sys.stderr, flush=True)

    def close(self) -> None:
        self.bar.close()


class _Heartbeat:
    """Renews this driver's claims every ``lease_s / 4`` from a thread (own connection).

    Independent of the main loop, so a run that trains for hours in this process (the
    in-process backend) keeps its lease, and only a dead or hung driver loses its claims.
    """

    def __init__(self, db: ResultsDB, lease_s: float) -> None:
        self._path, self._owner, self._lease = db.path, db.owner, lease_s
        self._keys: set[RunKey] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="lease heartbeat")
        self._thread.start()

    def track(self, keys: Iterable[RunKey]) -> None:
        """The claims to renew from now on."""
        with self._lock:
            self._keys = set(keys)

    def _loop(self) -> None:
        db = ResultsDB(self._path, owner=self._owner)
        try:
            while not self._stop.wait(self._lease / 4):
                with self._lock:
                    keys = list(self._keys)
                if keys:
                    try:
                        db.renew(keys, self._lease)
                    except sqlite3.Error as exc:  # busy for a minute: try again next time
                        log.warning("could not renew leases: %s", exc)
        finally:
            db.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def run_grid(db: ResultsDB, tasks: Sequence[RunTask], backend: Backend, *,
             progress: bool = True, desc: str = "study", lease_s: float = LEASE_S
             ) -> GridSummary:
    """Run every task whose key is not in ``db`` yet; write each result as it arrives.

    Tasks claimed by another live process are left to it (listed in ``elsewhere``). A run
    that raises is logged in ``failures`` and the grid goes on; it is retried next time.
    The backend is closed at the end.
    """
    t_start = time.perf_counter()
    studies = {t.key.study for t in tasks}
    finished = set().union(*(db.finished(s) for s in studies)) if studies else set()
    todo = [t for t in tasks if t.key not in finished]
    summary = GridSummary(total=len(tasks), done_before=len(tasks) - len(todo))
    bar = _Progress(len(tasks), summary.done_before, desc, progress)
    inflight: dict[Any, RunTask] = {}
    heartbeat = _Heartbeat(db, lease_s)
    try:
        while todo or inflight:
            while todo and len(inflight) < backend.slots:
                task = todo.pop(0)
                if not db.claim(task.key, lease_s):
                    if task.key not in db.finished(task.key.study):
                        summary.elsewhere.append(task.key.label())
                    continue
                try:
                    inflight[backend.submit(task)] = task
                except BaseException:
                    db.release([task.key])
                    raise
                heartbeat.track(t.key for t in inflight.values())
            if not inflight:
                break
            for handle in backend.wait(list(inflight), timeout=5.0):
                task = inflight.pop(handle)
                try:
                    outcome = backend.result(handle)
                except RunFailed as exc:
                    db.record_failure(task.key, task.seed, str(exc))
                    summary.failed.append(f"{task.key.label()}: {exc}")
                    log.warning("run %s failed: %s", task.key.label(), exc)
                    bar.update(f"{task.key.label()} FAILED: {exc}")
                    continue
                db.insert_run(task.key, outcome.row, outcome.results)
                summary.done_now += 1
                r = outcome.results[0]
                bar.update(f"{task.key.label()} AUROC {100 * r.auroc:.1f} "
                           f"({outcome.row['train_s']:.0f} s)")
            heartbeat.track(t.key for t in inflight.values())
    except BaseException:
        heartbeat.stop()
        backend.cancel(list(inflight))
        db.release([t.key for t in inflight.values()])
        raise
    finally:
        heartbeat.stop()
        bar.close()
        backend.close()
    summary.wall_s = time.perf_counter() - t_start
    return summary


def _request(db: ResultsDB, study: str, **grid: Any) -> None:
    """Remember the latest requested grid of ``study`` (the report shows progress against it)."""
    db.set_meta(f"request:{study}", json.dumps(grid, sort_keys=True))


def _report_summary(summary: GridSummary, out: Path) -> None:
    done = summary.done_before + summary.done_now
    print(f"{done}/{summary.total} runs finished ({summary.done_now} now, "
          f"{summary.done_before} before) in {_fmt_eta(summary.wall_s)}; results in "
          f"{out}", file=sys.stderr, flush=True)
    if summary.elsewhere:
        print(f"{len(summary.elsewhere)} runs are in progress in another process "
              f"(e.g. {summary.elsewhere[0]}); rerun later to collect them", file=sys.stderr)
    for f in summary.failed:
        print(f"failed: {f}", file=sys.stderr)


def run_table(data_root: str | Path, *, train: Sequence[str], pos: str, neg: str,
              methods: Sequence[str] | str = "all", modalities: Sequence[str] | str = "table1",
              runs: int = 10, out: str | Path, backend: Literal["local", "ray"] = "local",
              jobs: int = 1, address: str | None = None, epochs: int | None = None,
              ae_epochs: int | None = None, train_limit: int | None = None, seed: int = 0,
              progress: bool = True, preset: str = "fast", device: str = "auto",
              threads: int | None = None, cpus_per_task: int = 1,
              ray_num_cpus: int | None = None, ray_temp_dir: str | None = None) -> Path:
    """Train and evaluate every (method, modality set, run) of Table I; resumable.

    Args:
        data_root: root of an ANNA-layout patch dataset (``data/full``, or the ``patches``
            folder of this package's extracted sorties).
        train: training folders under ``data_root`` (searched recursively). An extracted
            sortie (a folder with ``pos/`` and ``neg/``) stands for its ``pos/``.
        pos, neg: test folders of traversable / untraversable patches.
        methods: ``"all"`` (the 8 columns) or a list / comma-separated string of names.
        modalities: ``"table1"`` (the paper's 13 rows in its order) or a list of sets.
        runs: runs per cell (the paper: 10). Run r of every cell is done before run r + 1.
        out: the study folder; its ``results.sqlite`` holds one row per finished run.
            Rerunning with the same settings skips finished runs; more methods, modality
            sets or runs extend the study. Other data folders or training settings are
            refused (they would mix incomparable runs).
        backend: ``local`` (``jobs`` worker processes, torch threads split between them;
            1 = in this process) or ``ray`` (Ray core tasks, one per run).
        jobs: local worker processes.
        address: Ray cluster address (None: start a local Ray instance).
        epochs, ae_epochs: override the preset's main-stage / autoencoder epochs
            (``anomalynav.models.train``); ``epochs`` is also the flow's epochs for nvp-fixed.
        train_limit: train on a seeded subsample of this many patches (the same for every
            run of the study; None: all).
        seed: study seed; each run's seed derives from (seed, method, modalities, run).
        progress: progress bar (a line per run when stderr is not a terminal).
        preset: ``fast`` (default) or ``paper``.
        device: ``auto``, ``cpu``, ``cuda`` (recorded per run; not part of the settings
            check).
        threads: torch threads per run on the local backend (default: CPUs // jobs; on a
            busy machine 1 avoids OpenMP oversubscription, which can be 5x slower).
        cpus_per_task: Ray only: CPUs (and torch threads) per task.
        ray_num_cpus, ray_temp_dir: Ray only, for a local instance: CPUs and session folder.
    Returns:
        The study folder.
    """
    root = Path(data_root).resolve()
    check_folders(root, [*train, pos, neg])
    if not train:
        raise InputError("no training folder given (--train)")
    train_folders = tuple(training_folder(root, f) for f in train)
    method_list = parse_methods(methods)
    modality_list = parse_modality_sets(modalities)
    if train_limit is not None and train_limit < 2:
        raise InputError(f"--train-limit must be at least 2, got {train_limit}")
    for name, value in (("epochs", epochs), ("ae-epochs", ae_epochs)):
        if value is not None and value < 1:
            raise InputError(f"--{name} must be at least 1, got {value}")
    grid = table_grid(method_list, modality_list, runs, TABLE1_STUDY)
    check_backend_options(backend, jobs=jobs, address=address, threads=threads)
    out = check_study_out(out)
    settings = {"kind": "table1", "data_root": str(root), "train": list(train_folders),
                "pos": pos, "neg": neg, "preset": preset, "epochs": epochs,
                "ae_epochs": ae_epochs, "train_limit": train_limit, "seed": int(seed),
                "version": __version__}
    data = DataSpec(root=str(root), train=train_folders,
                    tests=(TestSpec("test", pos, neg),), train_limit=train_limit,
                    limit_seed=int(seed))
    load_data(data)  # bad files fail here, once, before the study folder or a worker starts
    db = open_study_db(out)
    try:
        db.ensure_study(TABLE1_STUDY, settings, TABLE1_COMPARE)
        _request(db, TABLE1_STUDY, methods=list(method_list), modalities=list(modality_list),
                 runs=int(runs))
        be = make_backend(backend, jobs=jobs, address=address, threads=threads,
                          **({"cpus_per_task": cpus_per_task, "num_cpus": ray_num_cpus,
                              "temp_dir": ray_temp_dir} if backend == "ray" else {}))
        config = TrainConfig(preset=preset, epochs=epochs, ae_epochs=ae_epochs, device=device,
                             threads=be.threads)
        tasks = [RunTask(key=k, seed=derive_seed(seed, k.method, k.modalities, k.run),
                         data=data, config=config)
                 for k in grid]
        summary = run_grid(db, tasks, be, progress=progress, desc="Table I")
    finally:
        db.close()
    if progress:
        _report_summary(summary, out)
    return out


__all__ = ["TABLE1_STUDY", "GridSummary", "run_grid", "run_table"]
