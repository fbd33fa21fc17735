"""The driver loop shared by all studies: claim, submit, collect, record; resumable.

The driver (``run_grid``) goes through the grid in order; for each run not yet in the
database it claims the run, submits it to the backend, and writes the row when it comes
back. At most ``backend.slots`` runs are in flight, so a second driver on the same study
folder (or a rerun after a crash) finds everything else unclaimed. Ctrl-C stops the runs in
flight and releases their claims; SIGKILL leaves claims whose owner is dead, which the next
start on this host takes over at once (elsewhere: when the lease expires).
"""

from __future__ import annotations

import logging
import sqlite3
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from anomalynav.experiments.backends import Backend, RunFailed
from anomalynav.experiments.db import LEASE_S, ResultsDB
from anomalynav.experiments.grid import RunKey
from anomalynav.experiments.runner import RunTask, TrainConfig
from anomalynav.experiments.settings import StudySettings

log = logging.getLogger(__name__)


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


def print_summary(summary: GridSummary, out: Path) -> None:
    """Tell stderr what a study did: runs finished now and before, runs elsewhere, failures."""
    done = summary.done_before + summary.done_now
    print(f"{done}/{summary.total} runs finished ({summary.done_now} now, "
          f"{summary.done_before} before) in {_fmt_eta(summary.wall_s)}; results in "
          f"{out}", file=sys.stderr, flush=True)
    if summary.elsewhere:
        print(f"{len(summary.elsewhere)} runs are in progress in another process "
              f"(e.g. {summary.elsewhere[0]}); rerun later to collect them", file=sys.stderr)
    for f in summary.failed:
        print(f"failed: {f}", file=sys.stderr)


def run_study_grid(db: ResultsDB, settings: StudySettings,
                   tasks: Callable[[TrainConfig], list[RunTask]], desc: str) -> GridSummary:
    """Start the backend of ``settings`` and run the grid that ``tasks`` builds.

    ``tasks`` gets the training settings with the backend's torch threads per run filled in.
    """
    backend = settings.backend.make()
    config = replace(settings.training, threads=backend.threads)
    return run_grid(db, tasks(config), backend, progress=settings.progress, desc=desc)


__all__ = ["GridSummary", "print_summary", "run_grid", "run_study_grid"]
