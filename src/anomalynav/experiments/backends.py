"""Where runs execute: in this process, in a local process pool, or as Ray core tasks.

Every backend only *computes*; the driver (``run_grid``) claims each run in the results
database before submitting it and writes the row when the run comes back, so the database
has one writer per study process and rows never come from two places.

- ``InlineBackend`` (``--backend local --jobs 1``): one run at a time in this process.
- ``ProcessBackend`` (``--backend local --jobs N``): N spawned worker processes, the
  threads split between them (``threads = cores.current_threads() // N``: the study's
  ``--threads``-style count, by default the usable cores minus the busy ones). Workers die
  with the driver (Linux ``PR_SET_PDEATHSIG`` plus a parent watchdog), so a killed study
  leaves nothing running.
- ``RayBackend`` (``--backend ray [--address ADDR]``): one Ray task per run
  (``num_cpus=cpus_per_task``, torch threads = cpus_per_task). The driver loads the data
  once and puts it into the object store, so worker nodes need anomalynav installed but not
  the data. Without an address (and no running Ray in this process) a local instance is
  started and shut down at the end.

With the same number of torch threads per run (local ``--jobs 2`` on 2 cores and Ray with
1 CPU per task both use 1), the backends give bit-identical results.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any, Protocol

from anomalynav.cores import current_threads
from anomalynav.errors import InputError
from anomalynav.experiments.runner import DataSpec, LoadedData, RunOutcome, RunTask, execute

Handle = Any


class Backend(Protocol):
    """What ``run_grid`` needs from a backend."""

    #: How many runs may be in flight at once.
    slots: int
    #: torch threads each run uses (recorded with the run; part of its task).
    threads: int | None

    def submit(self, task: RunTask) -> Handle:
        """Start a run; returns a handle for ``wait`` / ``result``."""

    def wait(self, handles: Sequence[Handle], timeout: float) -> list[Handle]:
        """Handles (of ``handles``) that finished, waiting at most ``timeout`` seconds."""

    def result(self, handle: Handle) -> RunOutcome:
        """The outcome of a finished run (raises the run's error)."""

    def cancel(self, handles: Sequence[Handle]) -> None:
        """Stop runs in flight, as far as possible."""

    def close(self) -> None:
        """Release workers (and a Ray instance this backend started)."""


class RunFailed(Exception):
    """A run raised; the message has the error (and, for remote runs, its origin)."""


# ---------------------------------------------------------------------- in-process
class _Pending:
    """A run of the in-process backend: executed when the driver waits for it."""

    def __init__(self, task: RunTask) -> None:
        self.task = task
        self.outcome: RunOutcome | None = None
        self.error: Exception | None = None


class InlineBackend:
    """Runs in this process, one at a time, in the main thread (Ctrl-C stops it cleanly).

    ``run_grid`` renews the claims from a heartbeat thread, so a long run keeps its lease.
    """

    slots = 1

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads or current_threads()

    def submit(self, task: RunTask) -> _Pending:
        return _Pending(task)

    def wait(self, handles: Sequence[_Pending], timeout: float) -> list[_Pending]:
        handle = handles[0]
        if handle.outcome is None and handle.error is None:
            try:
                handle.outcome = execute(handle.task)
            except Exception as exc:
                handle.error = exc
        return [handle]

    def result(self, handle: _Pending) -> RunOutcome:
        if handle.error is not None:
            raise RunFailed(f"{type(handle.error).__name__}: {handle.error}") from handle.error
        assert handle.outcome is not None
        return handle.outcome

    def cancel(self, handles: Sequence[_Pending]) -> None:
        """Nothing runs in the background."""

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------- local processes
def _die_with_parent(parent: int) -> None:
    """Make this worker end when the driver ends, even by SIGKILL."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(1.0)

    threading.Thread(target=watch, daemon=True, name="parent watchdog").start()


def _init_worker(threads: int, parent: int) -> None:
    """Worker start: torch threads, die with the driver, ignore Ctrl-C (the driver handles it)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                "NUMBA_NUM_THREADS"):
        os.environ[var] = str(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent)
    import torch

    torch.set_num_threads(threads)


class ProcessBackend:
    """``jobs`` spawned worker processes; each loads the data once (per-process cache)."""

    def __init__(self, jobs: int, threads: int | None = None) -> None:
        if jobs < 1:
            raise InputError(f"--jobs must be at least 1, got {jobs}")
        self.slots = jobs
        self.threads = threads or max(1, current_threads() // jobs)
        self._pool = cf.ProcessPoolExecutor(
            max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker, initargs=(self.threads, os.getpid()))

    def submit(self, task: RunTask) -> cf.Future[RunOutcome]:
        return self._pool.submit(execute, task)

    def wait(self, handles: Sequence[cf.Future[RunOutcome]], timeout: float
             ) -> list[cf.Future[RunOutcome]]:
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return [h for h in handles if h in done]

    def result(self, handle: cf.Future[RunOutcome]) -> RunOutcome:
        try:
            return handle.result()
        except cf.process.BrokenProcessPool as exc:
            raise RuntimeError("a worker process died (out of memory?); the runs in "
                               "progress are lost, rerun the same command to resume") from exc
        except Exception as exc:
            raise RunFailed(f"{type(exc).__name__}: {exc}") from exc

    def cancel(self, handles: Sequence[cf.Future[RunOutcome]]) -> None:
        for h in handles:
            h.cancel()
        # Runs already executing cannot be cancelled: end the workers.
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            proc.kill()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------- Ray
def _ray_execute(task: RunTask, data: LoadedData) -> RunOutcome:
    return execute(task, data)


class RayBackend:
    """Ray core tasks, one per run; the driver writes results as tasks finish.

    Args:
        address: a running cluster (``auto``, ``ray://host:10001``, ``host:6379``); None
            starts a local instance (unless Ray is already initialised in this process).
        cpus_per_task: CPUs each task asks for; also its torch threads.
        num_cpus: CPUs of a local instance this backend starts (default: all).
        temp_dir: Ray's session folder for a local instance (default: Ray's).
    """

    def __init__(self, address: str | None = None, cpus_per_task: int = 1,
                 num_cpus: int | None = None, temp_dir: str | None = None) -> None:
        try:
            import ray
        except ImportError as exc:
            raise InputError("the Ray backend needs Ray: pip install 'anomalynav[ray]'") from exc
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "configure_logging": False}
            if address is None:
                kwargs["num_cpus"] = num_cpus
                if temp_dir is not None:
                    kwargs["_temp_dir"] = temp_dir
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise InputError(f"cannot start or reach Ray ({exc})") from exc
            self._started = True
        self.threads = int(cpus_per_task)
        total = float(ray.cluster_resources().get("CPU", 1.0))
        self.slots = max(1, int(total // cpus_per_task))
        self._remote = ray.remote(num_cpus=cpus_per_task)(_ray_execute)
        self._data: dict[DataSpec, Any] = {}

    def _data_ref(self, spec: DataSpec) -> Any:
        if spec not in self._data:
            from anomalynav.experiments.runner import load_data

            self._data[spec] = self._ray.put(load_data(spec))
        return self._data[spec]

    def submit(self, task: RunTask) -> Any:
        return self._remote.remote(task, self._data_ref(task.data))

    def wait(self, handles: Sequence[Any], timeout: float) -> list[Any]:
        ready, _ = self._ray.wait(list(handles), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = self._ray.wait(list(handles), num_returns=len(handles), timeout=0)
        return ready

    def result(self, handle: Any) -> RunOutcome:
        try:
            return self._ray.get(handle)
        except self._ray.exceptions.RayError as exc:  # the task raised, or its worker died
            cause = getattr(exc, "cause", None) or exc
            raise RunFailed(f"{type(cause).__name__}: {cause}") from exc

    def cancel(self, handles: Sequence[Any]) -> None:
        for h in handles:
            with contextlib.suppress(Exception):  # already finished or gone
                self._ray.cancel(h, force=True)

    def close(self) -> None:
        self._data.clear()
        if self._started:
            self._ray.shutdown()


def make_backend(backend: str, jobs: int = 1, address: str | None = None,
                 threads: int | None = None, **ray_options: Any) -> Backend:
    """``local`` (jobs 1: in-process; more: a process pool) or ``ray``.

    ``threads``: torch threads per local run (default: ``cores.current_threads()`` //
    jobs); Ray runs use
    ``cpus_per_task`` threads.
    """
    check_backend_options(backend, jobs=jobs, address=address, threads=threads)
    if backend == "local":
        return InlineBackend(threads) if jobs == 1 else ProcessBackend(jobs, threads)
    return RayBackend(address=address, **ray_options)


def check_backend_options(backend: str, *, jobs: int = 1, address: str | None = None,
                          threads: int | None = None) -> None:
    """Refuse bad backend options before a study writes anything (``make_backend`` checks)."""
    if threads is not None and threads < 1:
        raise InputError(f"--threads must be at least 1, got {threads}")
    if backend == "local":
        if address is not None:
            raise InputError("--address is for --backend ray")
        if jobs < 1:
            raise InputError(f"--jobs must be at least 1, got {jobs}")
    elif backend != "ray":
        raise InputError(f"unknown backend {backend!r}; choose local or ray")


__all__ = ["Backend", "InlineBackend", "ProcessBackend", "RayBackend", "RunFailed",
           "check_backend_options", "make_backend"]
