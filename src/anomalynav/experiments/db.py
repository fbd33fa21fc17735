"""The results database of a study: one SQLite file (standard library), WAL journal.

Tables (``SCHEMA`` below is the authority):

- ``studies``: one row per study in the file (``table1``, ``incremental``) with the settings
  that every run of it must share (data folders, epochs, train limit, seed, ...).
- ``runs``: one row per *finished* run, unique on (study, variant, method, modalities, run):
  seed, AUROC and TPR@5%FPR on the study's (first) test set, training-set size, train and
  test wall time, CPU time of the run's process, package version, host, worker, settings
  (JSON), start and finish times.
- ``results``: per run and test set (Table I: one, ``test``; incremental study: one per
  condition) AUROC, TPR@5%FPR, counts and the raw anomaly scores (float64 bytes), written in
  the same transaction as the run's row, so a run is either complete or absent.
- ``claims``: a lease per run in progress (owner = host, pid and a random tag).
- ``failures``: runs that raised, with the error (a failed run is retried on the next start).

How duplicates and lost work are prevented:

- A run is *claimed* before it starts: ``BEGIN IMMEDIATE`` (one writer at a time), drop stale
  claims, then insert the claim only if the run is neither finished nor claimed. Two drivers
  on the same file therefore never start the same run.
- A claim is stale when its lease expired (owners renew while they wait) or, at once, when
  its owner ran on this host (same hostname and boot id) and that process no longer exists:
  a study killed with SIGKILL is resumed immediately, not after the lease.
- A finished run is one ``INSERT OR IGNORE`` of its row plus its results and the removal of
  its claim, in one transaction; the unique key makes a second insert of the same run a no-op
  even if a lease was lost. Nothing is written before a run finishes, so a crash loses at
  most the runs in progress and never leaves a partial row.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.atomic import pid_alive
from anomalynav.errors import InputError
from anomalynav.experiments.grid import RunKey

DB_NAME = "results.sqlite"
SCHEMA_VERSION = 1
#: Seconds a claim lives without renewal; owners renew every LEASE_S / 4.
LEASE_S = 600.0

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS studies (
  study TEXT PRIMARY KEY, settings TEXT NOT NULL, created_at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  study TEXT NOT NULL, variant TEXT NOT NULL DEFAULT '', method TEXT NOT NULL,
  modalities TEXT NOT NULL, run INTEGER NOT NULL, seed INTEGER NOT NULL,
  auroc REAL, tpr_at_5fpr REAL, n_train INTEGER, train_s REAL, test_s REAL, cpu_s REAL,
  version TEXT, host TEXT, worker TEXT, settings TEXT,
  started_at REAL, finished_at REAL NOT NULL,
  UNIQUE (study, variant, method, modalities, run));
CREATE TABLE IF NOT EXISTS results (
  run_id INTEGER NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
  test TEXT NOT NULL, auroc REAL NOT NULL, tpr_at_5fpr REAL NOT NULL,
  n_pos INTEGER NOT NULL, n_neg INTEGER NOT NULL, n_nonfinite INTEGER NOT NULL DEFAULT 0,
  scores_pos BLOB, scores_neg BLOB,
  PRIMARY KEY (run_id, test));
CREATE TABLE IF NOT EXISTS claims (
  study TEXT NOT NULL, variant TEXT NOT NULL, method TEXT NOT NULL, modalities TEXT NOT NULL,
  run INTEGER NOT NULL, owner TEXT NOT NULL, host TEXT NOT NULL, pid INTEGER NOT NULL,
  claimed_at REAL NOT NULL, expires_at REAL NOT NULL,
  PRIMARY KEY (study, variant, method, modalities, run));
CREATE TABLE IF NOT EXISTS failures (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  study TEXT NOT NULL, variant TEXT NOT NULL, method TEXT NOT NULL, modalities TEXT NOT NULL,
  run INTEGER NOT NULL, seed INTEGER, error TEXT NOT NULL, host TEXT, at REAL NOT NULL);
"""

_KEY_COLS = ("study", "variant", "method", "modalities", "run")
_KEY_WHERE = " AND ".join(f"{c} = ?" for c in _KEY_COLS)


def _key_tuple(key: RunKey) -> tuple[str, str, str, str, int]:
    return key.study, key.variant, key.method, key.modalities, int(key.run)


def host_id() -> str:
    """This machine: ``hostname/boot-id`` (the boot id tells apart hosts of the same name)."""
    boot = ""
    with suppress(OSError):
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()[:8]
    return f"{socket.gethostname()}/{boot}" if boot else socket.gethostname()


@dataclass(frozen=True)
class EvalResult:
    """Metrics and scores of one finished run on one test set."""

    test: str
    auroc: float
    tpr_at_5fpr: float
    n_pos: int
    n_neg: int
    scores_pos: np.ndarray
    scores_neg: np.ndarray
    n_nonfinite: int = 0


def _blob(scores: np.ndarray) -> bytes:
    return np.ascontiguousarray(scores, dtype="<f8").tobytes()


def _unblob(data: bytes | None) -> np.ndarray:
    return np.frombuffer(data or b"", dtype="<f8").copy()


def _check_existing(path: Path) -> bool:
    """Whether the database file exists; refuse one that is not an SQLite database before
    SQLite opens it: SQLite would take an empty file as a new database and write over it."""
    try:
        with path.open("rb") as f:
            header = f.read(16)
    except FileNotFoundError:
        return False
    except OSError as exc:
        raise InputError(f"cannot read the results database ({exc.strerror})", path) from None
    if header != b"SQLite format 3\x00":
        raise InputError("not an SQLite results database (empty, truncated or another "
                         "file); move it away to start a new study here", path)
    return True


class ResultsDB:
    """A study's ``results.sqlite``; one connection, used from one thread.

    Args:
        path: the database file (created with its folder if missing).
        owner: this process's claim owner name (default: host, pid and a random tag).
    """

    def __init__(self, path: str | Path, owner: str | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.host = host_id()
        self.pid = os.getpid()
        self.owner = owner or f"{self.host}:{self.pid}:{uuid.uuid4().hex[:8]}"
        existed = _check_existing(self.path)
        self._con = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
        try:
            self._con.row_factory = sqlite3.Row
            self._con.execute("PRAGMA busy_timeout = 60000")
            if existed and self._con.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                raise InputError("damaged results database (SQLite's quick_check fails); move "
                                 "it away to start a new study here", self.path)
            mode = self._con.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise InputError(f"cannot use SQLite's WAL journal here (got {mode!r}; a "
                                 "network file system?)", self.path)
            self._con.execute("PRAGMA synchronous = FULL")
            self._con.execute("PRAGMA foreign_keys = ON")
            self._con.executescript(SCHEMA)
            with self.transaction() as con:
                row = con.execute("SELECT value FROM meta WHERE key = 'schema_version'"
                                  ).fetchone()
                if row is None:
                    con.execute("INSERT INTO meta VALUES ('schema_version', ?)",
                                (str(SCHEMA_VERSION),))
                elif not str(row[0]).isdigit() or int(row[0]) > SCHEMA_VERSION:
                    raise InputError(f"results database has schema version {row[0]!r}; this "
                                     f"anomalynav reads up to {SCHEMA_VERSION}", self.path)
        except (sqlite3.DatabaseError, UnicodeDecodeError, InputError) as exc:
            self._con.close()  # removes the -wal and -shm files it made
            if isinstance(exc, InputError):
                raise
            raise InputError(f"not a usable results database ({exc})", self.path) from None

    def stored_json(self, text: str | None, default: Any = None) -> Any:
        """A JSON value stored in the database; InputError naming it if it is damaged."""
        if text is None:
            return default
        try:
            return json.loads(text)
        except (ValueError, RecursionError):
            raise InputError("damaged results database: a stored value is not JSON",
                             self.path) from None

    def close(self) -> None:
        """Close the connection (the WAL is checkpointed by SQLite)."""
        self._con.close()

    def __enter__(self) -> ResultsDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rollback on error): one writer at a time."""
        self._con.execute("BEGIN IMMEDIATE")
        try:
            yield self._con
        except BaseException:
            self._con.execute("ROLLBACK")
            raise
        self._con.execute("COMMIT")

    # ------------------------------------------------------------------ studies
    def ensure_study(self, study: str, settings: dict[str, Any],
                     compare: Sequence[str]) -> dict[str, Any]:
        """Record ``settings`` for a new study, or check them against the recorded ones.

        Only the keys in ``compare`` must match (they change what a run computes); the
        others (e.g. the data root's absolute path) are informative. Returns the recorded
        settings. Raises InputError naming the differing settings.
        """
        with self.transaction() as con:
            row = con.execute("SELECT settings FROM studies WHERE study = ?", (study,)
                              ).fetchone()
            if row is None:
                con.execute("INSERT INTO studies VALUES (?, ?, ?)",
                            (study, json.dumps(settings, sort_keys=True), time.time()))
                return settings
        recorded = self.stored_json(row[0], {})
        if not isinstance(recorded, dict):
            raise InputError("damaged results database: study settings are not an object",
                             self.path)
        diff = [k for k in compare if _jsonable(recorded.get(k)) != _jsonable(settings.get(k))]
        if diff:
            shown = "; ".join(f"{k}: recorded {recorded.get(k)!r}, now {settings.get(k)!r}"
                              for k in diff)
            raise InputError(f"this study folder holds runs made with other settings ({shown})"
                             "; use the same settings to resume, or another --out", self.path)
        return recorded

    def study_settings(self, study: str) -> dict[str, Any] | None:
        """The settings recorded for ``study`` (None if it has none)."""
        row = self._con.execute("SELECT settings FROM studies WHERE study = ?", (study,)
                                ).fetchone()
        return None if row is None else self.stored_json(row[0])

    def studies(self) -> list[str]:
        """Names of the studies in this file."""
        return [r[0] for r in self._con.execute("SELECT study FROM studies ORDER BY created_at")]

    def get_meta(self, key: str) -> str | None:
        """A value of the ``meta`` table (None if absent)."""
        row = self._con.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def set_meta(self, key: str, value: str) -> None:
        """Set a value of the ``meta`` table."""
        with self.transaction() as con:
            con.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    # ------------------------------------------------------------------ claims
    def _drop_stale(self, con: sqlite3.Connection, now: float) -> None:
        con.execute("DELETE FROM claims WHERE expires_at < ?", (now,))
        for row in con.execute("SELECT owner, pid FROM claims WHERE host = ? AND owner != ?",
                               (self.host, self.owner)).fetchall():
            if not pid_alive(int(row["pid"])):
                con.execute("DELETE FROM claims WHERE owner = ?", (row["owner"],))

    def claim(self, key: RunKey, lease_s: float = LEASE_S) -> bool:
        """Claim ``key`` for this owner; False if it is finished or claimed by a live owner."""
        now = time.time()
        with self.transaction() as con:
            self._drop_stale(con, now)
            cur = con.execute(
                f"INSERT OR IGNORE INTO claims SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ? "
                f"WHERE NOT EXISTS (SELECT 1 FROM runs WHERE {_KEY_WHERE})",
                (*_key_tuple(key), self.owner, self.host, self.pid, now, now + lease_s,
                 *_key_tuple(key)))
            return cur.rowcount == 1

    def renew(self, keys: Iterable[RunKey], lease_s: float = LEASE_S) -> None:
        """Extend this owner's leases on ``keys``."""
        until = time.time() + lease_s
        with self.transaction() as con:
            con.executemany(f"UPDATE claims SET expires_at = ? WHERE owner = ? AND {_KEY_WHERE}",
                            [(until, self.owner, *_key_tuple(k)) for k in keys])

    def release(self, keys: Iterable[RunKey]) -> None:
        """Drop this owner's claims on ``keys`` (a run that failed or was not started)."""
        with self.transaction() as con:
            con.executemany(f"DELETE FROM claims WHERE owner = ? AND {_KEY_WHERE}",
                            [(self.owner, *_key_tuple(k)) for k in keys])

    def claimed_by_others(self, study: str) -> list[dict[str, Any]]:
        """Live claims of other owners in ``study`` (runs in progress elsewhere)."""
        now = time.time()
        with self.transaction() as con:
            self._drop_stale(con, now)
            rows = con.execute("SELECT * FROM claims WHERE study = ? AND owner != ?",
                               (study, self.owner)).fetchall()
        return [dict(r) for r in rows]

    # ------------------------------------------------------------------ runs
    def finished(self, study: str) -> set[RunKey]:
        """Keys of the finished runs of ``study``."""
        rows = self._con.execute(
            "SELECT study, variant, method, modalities, run FROM runs WHERE study = ?", (study,))
        return {RunKey(*tuple(r)) for r in rows}

    def insert_run(self, key: RunKey, row: dict[str, Any], results: Sequence[EvalResult]
                   ) -> int | None:
        """Write a finished run and its results atomically; release its claim.

        Returns the new row id, or None if the run was already in the database (the row and
        results already there are kept unchanged).
        """
        if not results:
            raise ValueError("a finished run needs at least one test result")
        first = results[0]
        with self.transaction() as con:
            cur = con.execute(
                "INSERT OR IGNORE INTO runs (study, variant, method, modalities, run, seed, "
                "auroc, tpr_at_5fpr, n_train, train_s, test_s, cpu_s, version, host, worker, "
                "settings, started_at, finished_at) VALUES "
                "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (*_key_tuple(key), int(row["seed"]), first.auroc, first.tpr_at_5fpr,
                 row.get("n_train"), row.get("train_s"), row.get("test_s"), row.get("cpu_s"),
                 row.get("version"),
                 row.get("host"), row.get("worker"),
                 json.dumps(row.get("settings", {}), sort_keys=True),
                 row.get("started_at"), time.time()))
            run_id = cur.lastrowid if cur.rowcount == 1 else None
            if run_id is not None:
                con.executemany(
                    "INSERT INTO results VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [(run_id, r.test, r.auroc, r.tpr_at_5fpr, r.n_pos, r.n_neg, r.n_nonfinite,
                      _blob(r.scores_pos), _blob(r.scores_neg)) for r in results])
            con.execute(f"DELETE FROM claims WHERE {_KEY_WHERE}", _key_tuple(key))
        return run_id

    def record_failure(self, key: RunKey, seed: int | None, error: str) -> None:
        """Log a run that raised and release its claim (it is retried on the next start)."""
        with self.transaction() as con:
            con.execute("INSERT INTO failures (study, variant, method, modalities, run, seed, "
                        "error, host, at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (*_key_tuple(key), seed, error, self.host, time.time()))
            con.execute(f"DELETE FROM claims WHERE owner = ? AND {_KEY_WHERE}",
                        (self.owner, *_key_tuple(key)))

    def runs(self, study: str) -> list[dict[str, Any]]:
        """Every finished run of ``study`` as a dict (``settings`` parsed), by row id."""
        rows = self._con.execute("SELECT * FROM runs WHERE study = ? ORDER BY id", (study,))
        out = []
        for r in rows:
            d = dict(r)
            d["settings"] = self.stored_json(d["settings"] or "{}")
            out.append(d)
        return out

    def results(self, study: str, scores: bool = False) -> list[dict[str, Any]]:
        """Per-run, per-test results of ``study`` joined with their run's key.

        With ``scores`` the raw anomaly scores come as float64 arrays ``scores_pos`` /
        ``scores_neg``.
        """
        cols = ("r.id AS run_id, r.variant, r.method, r.modalities, r.run, r.seed, x.test, "
                "x.auroc, x.tpr_at_5fpr, x.n_pos, x.n_neg, x.n_nonfinite")
        if scores:
            cols += ", x.scores_pos, x.scores_neg"
        rows = self._con.execute(f"SELECT {cols} FROM runs r JOIN results x ON x.run_id = r.id "
                                 "WHERE r.study = ? ORDER BY r.id, x.rowid", (study,))
        out = []
        for r in rows:
            d = dict(r)
            if scores:
                d["scores_pos"] = _unblob(d["scores_pos"])
                d["scores_neg"] = _unblob(d["scores_neg"])
            out.append(d)
        return out

    def failures(self, study: str) -> list[dict[str, Any]]:
        """Failed attempts of runs of ``study`` that have not finished since."""
        rows = self._con.execute(
            "SELECT f.* FROM failures f WHERE f.study = ? AND NOT EXISTS (SELECT 1 FROM runs r "
            "WHERE r.study = f.study AND r.variant = f.variant AND r.method = f.method AND "
            "r.modalities = f.modalities AND r.run = f.run) ORDER BY f.id", (study,))
        return [dict(r) for r in rows]


def _jsonable(value: Any) -> Any:
    """Normalise a settings value for comparison (tuples and lists compare equal)."""
    return json.loads(json.dumps(value, sort_keys=True))


def check_study_out(study_dir: str | Path) -> Path:
    """A study folder to write: absent, empty, or one holding a study's ``results.sqlite``.

    A study writes its database and reports into the folder (it is resumable, so not
    atomically as a whole); a file, or a folder of other files, is refused.
    """
    out = Path(study_dir)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is a file, not a study folder", out)
    if out.is_dir() and any(out.iterdir()) and not (out / DB_NAME).is_file():
        raise InputError(f"exists and is not a study folder (no {DB_NAME}); refusing to write "
                         "into it", out)
    return out


def open_study_db(study_dir: str | Path, must_exist: bool = False) -> ResultsDB:
    """The results database of a study folder; InputError if ``must_exist`` and it is absent."""
    path = Path(study_dir) / DB_NAME
    if must_exist and not path.is_file():
        raise InputError(f"no {DB_NAME} here: not a study folder (written by 'study table' or "
                         "'study incremental')", study_dir)
    return ResultsDB(path)


__all__ = ["DB_NAME", "LEASE_S", "SCHEMA", "EvalResult", "ResultsDB", "check_study_out",
           "host_id", "open_study_db"]
