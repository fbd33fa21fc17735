"""How many CPU cores this process may use, and how many threads its compute should run.

A robot's computer and a CI machine always run other processes. Torch's default of one
thread per core collapses there: OpenMP's barriers wait on threads the scheduler does not
run (an ``ae`` fit took 2,065 s with 2 threads and 173 s with 1 beside other work). So
every compute command resolves ``--threads N|auto`` (or ``ANOMALYNAV_THREADS``) once at
start-up (``resolve_threads``; ``auto`` = the usable cores minus those busy right then, at
least 1) and applies it to torch (intra- and inter-op), OpenMP and BLAS (threadpoolctl),
numba, OpenCV and ONNX Runtime (``thread_limit``). The thread count moves results (sums
are reduced in another order), so the same seed gives the same numbers with the same
thread count; give ``--threads N`` where numbers must repeat.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator

from anomalynav.errors import InputError

__all__ = ["ENV_THREADS", "MAX_THREADS", "auto_threads", "busy_cores", "current_threads",
           "resolve_threads", "thread_limit", "usable_cores"]

#: Environment variable read when no ``--threads`` is given.
ENV_THREADS = "ANOMALYNAV_THREADS"
#: Most threads ``--threads`` accepts.
MAX_THREADS = 1024
#: Seconds over which ``busy_cores`` samples the CPUs' counters at start-up.
BUSY_SAMPLE_S = 0.2
#: Environment variables that size the thread pools of libraries not loaded yet (not
#: NUMBA_NUM_THREADS: it caps what a child process may ever set).
_POOL_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

_applied: int | None = None


def usable_cores() -> int:
    """Cores this process may run on: ``sched_getaffinity`` where the OS has it (a container
    or ``taskset`` limits it), else ``os.cpu_count()``; at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _cpu_times() -> dict[int, tuple[int, int]]:
    """Per CPU (busy, total) jiffies from /proc/stat; empty where there is none."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            lines = [ln.split() for ln in f if ln.startswith("cpu") and ln[3:4].isdigit()]
    except OSError:
        return {}
    out = {}
    for parts in lines:
        ticks = [int(v) for v in parts[1:9]]  # user nice system idle iowait irq softirq steal
        idle = ticks[3] + ticks[4]
        out[int(parts[0][3:])] = (sum(ticks) - idle, sum(ticks))
    return out


def busy_cores(interval_s: float = BUSY_SAMPLE_S) -> float:
    """How many of this process's usable cores other work keeps busy, from two samples of
    /proc/stat ``interval_s`` apart (0.0 where the OS has no /proc/stat)."""
    allowed = (os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity")
               else set(range(os.cpu_count() or 1)))
    before = _cpu_times()
    if not before:
        return 0.0
    time.sleep(interval_s)
    after = _cpu_times()
    busy = 0.0
    for cpu in allowed:
        if cpu in before and cpu in after:
            total = after[cpu][1] - before[cpu][1]
            if total > 0:
                busy += (after[cpu][0] - before[cpu][0]) / total
    return busy


def auto_threads() -> int:
    """The ``auto`` thread count: usable cores minus the busy ones (rounded), at least 1."""
    return max(1, usable_cores() - round(busy_cores()))


def resolve_threads(value: str | int | None) -> int:
    """Thread count of ``--threads``: an integer from 1 to ``MAX_THREADS`` or ``"auto"``
    (``auto_threads``); None reads ``ANOMALYNAV_THREADS``, else ``auto``. InputError for
    anything else."""
    if value is None:
        value = os.environ.get(ENV_THREADS, "auto")
    text = str(value).strip().lower()
    if text == "auto":
        return auto_threads()
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_THREADS:
        raise InputError(f"threads must be 'auto' or an integer from 1 to {MAX_THREADS}, "
                         f"got {value!r}")
    return n


def current_threads() -> int:
    """The thread count ``thread_limit`` applied (innermost), else ``usable_cores()``: what
    ONNX Runtime sessions and worker pools should use."""
    return usable_cores() if _applied is None else _applied


@contextlib.contextmanager
def _torch_threads(n: int, load: bool) -> Iterator[None]:
    """Torch's intra-op threads (and its inter-op ones, which torch lets a process set only
    once, before any inter-op work), restored on exit. Without ``load`` torch is only set
    if already imported; one imported inside the block reads ``OMP_NUM_THREADS`` and is
    reset to one thread per usable core on exit. Never without torch."""
    if "torch" not in sys.modules and not load:
        try:
            yield
        finally:
            torch = sys.modules.get("torch")
            if torch is not None:
                torch.set_num_threads(usable_cores())
        return
    try:
        import torch
    except ImportError:  # the torch-free runtime
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def _numba_threads(n: int) -> Iterator[None]:
    """numba's threads (at most its launch-time pool), restored on exit."""
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


@contextlib.contextmanager
def thread_limit(n: int, load_torch: bool = False) -> Iterator[int]:
    """Run the block with ``n`` threads everywhere: torch (``load_torch``: import it now, so
    its inter-op pool is sized too), OpenMP / BLAS (threadpoolctl), numba, OpenCV, and
    (through ``current_threads``) ONNX Runtime; libraries loaded later read the
    ``OMP_NUM_THREADS``-style variables set here. Restored on exit."""
    global _applied
    import cv2
    from threadpoolctl import threadpool_limits

    previous = (_applied, {k: os.environ.get(k) for k in _POOL_ENV}, cv2.getNumThreads())
    os.environ.update(dict.fromkeys(_POOL_ENV, str(n)))
    _applied = n
    cv2.setNumThreads(n)
    try:
        with (threadpool_limits(limits=n), _numba_threads(n),
              _torch_threads(n, load_torch)):
            yield n
    finally:
        _applied, env, cv_threads = previous
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        cv2.setNumThreads(cv_threads)
