"""User-facing errors: one line that names the file and the problem (the CLI exits with 2)."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path


class InputError(Exception):
    """Bad input from the user (a file, a folder, an option).

    The message is shown as it is, on one line, without a traceback.
    """

    def __init__(self, problem: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


def check_regular(path: str | Path, what: str) -> None:
    """InputError unless ``path`` is missing or a regular file: reading a FIFO or a device
    named like an input would block the command, a folder fails with a bare OS error.
    (A missing file is left to the reader's own message.)"""
    p = Path(path)
    if p.exists() and not p.is_file():
        raise InputError(f"{what} is not a regular file", p)


def os_error_line(exc: OSError, shown: Callable[[str], str] = str) -> str:
    """One line for an operating-system error (a full disk, a read-only folder, a path
    through a file): the file or files it names (each through ``shown``), then the
    system's reason."""
    names = [shown(str(f)) for f in (exc.filename, exc.filename2) if f is not None]
    reason = exc.strerror or f"could not read or write a file: {exc}"
    return f"{' -> '.join(names)}: {reason}" if names else reason


class Terminated(BaseException):
    """SIGTERM arrived (``anomalynav.apps.cli.main`` raises it). A BaseException, like
    KeyboardInterrupt, so that no ``except Exception`` swallows it while it unwinds every
    stage and removes their temporary outputs."""


@contextlib.contextmanager
def naming(path: str | Path | None, flags: Mapping[str, str] | None = None
           ) -> Iterator[None]:
    """Give an InputError raised without a path (an option's value, say) the input it is
    about, so the one-line message always names a file or folder; ``flags`` (settings
    field -> command-line option) makes a settings record's message speak of the option
    the user typed (``frame_interval_s`` -> ``--frame-interval``)."""
    try:
        yield
    except InputError as exc:
        if exc.path is not None:
            raise
        problem = exc.problem
        if flags:  # one pass: a flag put in is never matched again
            names = "|".join(re.escape(name) for name in flags)
            problem = re.sub(rf"\b({names})\b", lambda m: flags[m.group(1)], problem)
        raise InputError(problem, path) from None
