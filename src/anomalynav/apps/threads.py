"""The ``--threads N|auto`` option every compute command shares, applied until it ends."""

from __future__ import annotations

import contextlib
from typing import Annotated

import click
import typer

from anomalynav.cores import ENV_THREADS, resolve_threads, thread_limit

__all__ = ["Threads", "release_threads", "use_threads"]

Threads = Annotated[str | None, typer.Option(
    help="Threads for torch, OpenMP/BLAS, numba, OpenCV and ONNX Runtime: N, or auto (the "
         "cores this process may use minus those busy when it starts, at least 1). Default: "
         f"${ENV_THREADS}, else auto. The same seed repeats its numbers with the same "
         "thread count.", show_default=False)]

_limits = contextlib.ExitStack()


def use_threads(value: str | None, load_torch: bool = False) -> int:
    """Resolve ``--threads`` (``cores.resolve_threads``) and apply it everywhere
    (``cores.thread_limit``; ``load_torch`` for commands that always train) until
    ``release_threads``; returns the count."""
    n = resolve_threads(value)
    _limits.enter_context(thread_limit(n, load_torch))
    ctx = click.get_current_context(silent=True)
    if ctx is not None:  # also when the command runs outside main(): undone as it ends
        ctx.call_on_close(release_threads)
    return n


def release_threads() -> None:
    """Restore the thread settings ``use_threads`` changed (the CLI's ``main`` calls it)."""
    _limits.close()
