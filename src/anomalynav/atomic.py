"""Atomic outputs: write under a temporary name beside the target, rename when complete.

A crash or a bad input therefore never leaves a half-written file or folder behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    tmp_path.chmod(0o666 & ~_umask())  # mkstemp makes 0600; give the usual file mode
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700; give the usual folder mode
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def check_replaceable(out: str | Path, marker: str, format_name: str, what: str,
                      source: str | Path | None = None, source_what: str = "sortie") -> None:
    """Refuse an output folder that ``atomic_dir`` must not replace.

    ``out`` may be absent, empty, or an earlier output of the same stage: a folder whose
    JSON file ``marker`` has ``"format": format_name``. ``source`` (the stage's input
    folder) must be neither ``out`` nor inside it nor hold it.
    """
    from anomalynav.errors import InputError

    out = Path(out)
    if source is not None:
        o, src = out.resolve(), Path(source).resolve()
        if o == src or src in o.parents or o in src.parents:
            raise InputError(f"the output folder must not be the {source_what}, inside it or "
                             "hold it", out)
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError("exists and is not a folder", out)
    if any(out.iterdir()):
        try:
            fmt = json.loads((out / marker).read_text(encoding="utf-8")).get("format")
        except (OSError, ValueError, AttributeError):
            fmt = None
        if fmt != format_name:
            raise InputError(f"exists and is not {what}; refusing to replace it", out)
