"""Atomic outputs: write under a temporary name beside the target, rename when complete.

A crash or a bad input therefore never leaves a half-written file or folder behind.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json_object


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _prefix(path: Path) -> str:
    """Temporary names of ``path`` start with this; the pid tells whose they are."""
    return f".{path.name}.{os.getpid()}."


#: What follows ``.<name>`` in a temporary's name: ``_prefix``'s pid (captured), the 8
#: characters of [a-z0-9_] mkstemp/mkdtemp add, ``.tmp`` and ``atomic_file``'s suffix.
_TEMPORARY_TAIL = r"\.(\d+)\.[a-z0-9_]{8}\.tmp(?:\.[^/.]*)?"
#: A path component that is one of ``atomic_file``'s or ``atomic_dir``'s temporaries.
_TEMPORARY = re.compile(rf"\.([^/]+?){_TEMPORARY_TAIL}(?=/|$)")


def public_path(path: str) -> str:
    """``path`` as the user named it: each temporary component (``_TEMPORARY``) replaced
    by the name it becomes, so an error while writing names ``--out``, not a hidden file."""
    return _TEMPORARY.sub(lambda m: m.group(1), path)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def remove_stale(path: str | Path) -> list[Path]:
    """Clear what earlier, killed runs left beside ``path``; return the temporaries removed.

    A temporary is stale when the process that made it (its pid is in the name) is gone:
    SIGKILL, a power cut or an out-of-memory kill skip every cleanup. A run killed between
    the two renames of ``atomic_dir`` left the earlier output as ``.<name>.old-<pid>`` and
    no ``path``: that output is renamed back, not removed.
    """
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}(?:{_TEMPORARY_TAIL}|\.old-(\d+))")
    removed = []
    try:
        entries = sorted(os.scandir(path.parent), key=lambda e: e.name)
    except OSError:
        return removed
    for entry in entries:
        match = pattern.fullmatch(entry.name)
        if match is None:
            continue
        pid = int(match.group(1) or match.group(2))
        if pid == os.getpid() or pid_alive(pid):
            continue
        if match.group(2) and not os.path.lexists(path):
            with contextlib.suppress(OSError):  # if it cannot go back, it stays as it is
                os.replace(entry.path, path)
            continue
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
        removed.append(Path(entry.path))
    return removed


def _target(path: str | Path) -> Path:
    """Absolute, normalised ``path`` (``.`` and ``..`` have no name to put a temporary by);
    a symbolic link stands for what it points to, which is replaced, so the link keeps
    leading to the newest output."""
    path = Path(os.path.abspath(path))
    if path.is_symlink():
        path = resolved(path)
    if path.parent == path:
        raise InputError("cannot write the file system's root", path)
    above = next((p for p in path.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise InputError(f"is not a folder, so {path.name!r} cannot be written inside it",
                         above)
    return path


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it to ``path``."""
    path = _target(path)
    if path.is_dir():
        raise InputError("is a folder; give the name of the file to write", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    fd, tmp = tempfile.mkstemp(prefix=_prefix(path), suffix=".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes 0600, and a writer may have made the file anew (safetensors does):
        # give the usual file mode last
        tmp_path.chmod(0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole."""
    path = _target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = Path(tempfile.mkdtemp(prefix=_prefix(path), suffix=".tmp", dir=path.parent))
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


def resolved(path: str | Path) -> Path:
    """``path`` with its links followed (links lead to the same data); InputError naming
    it for a loop of links, which Python 3.11's ``resolve`` reports as a RuntimeError."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError) as exc:
        raise InputError("is a loop of symbolic links" if isinstance(exc, RuntimeError)
                         else f"cannot be resolved ({exc.strerror or exc})", path) from None


def check_apart(out: str | Path, source: str | Path, source_what: str, *,
                inside_ok: bool = False) -> None:
    """Refuse an output folder that is ``source``, holds it or (unless ``inside_ok``) lies in it.

    Replacing such a folder whole would delete the input.
    """
    o, src = resolved(out), resolved(source)
    if o == src or o in src.parents or (not inside_ok and src in o.parents):
        where = "be the {0} or hold it" if inside_ok else "be the {0}, inside it or hold it"
        raise InputError(f"the output folder must not {where.format(source_what)}", out)


def check_file_apart(out: str | Path, source: str | Path, source_what: str) -> None:
    """Refuse an output file that would replace an input: ``source`` itself, or a file
    already inside the folder ``source`` (a new file beside the input is fine)."""
    o, src = resolved(out), resolved(source)
    if o == src or (src.is_dir() and src in o.parents and o.exists()):
        raise InputError(f"would replace a file of the {source_what} ({source}); write it "
                         "elsewhere", out)


def check_replaceable(out: str | Path, marker: str, format_name: str, what: str,
                      source: str | Path | None = None, source_what: str = "sortie") -> None:
    """Refuse an output folder that ``atomic_dir`` must not replace.

    ``out`` may be absent, empty, or an earlier output of the same stage: a folder whose
    JSON file ``marker`` has ``"format": format_name``. ``source`` (the stage's input
    folder) must be neither ``out`` nor inside it nor hold it.
    """
    out = Path(out)
    if source is not None:
        check_apart(out, source, source_what)
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"exists and is a file, not {what}; refusing to replace it", out)
    if any(out.iterdir()):
        try:
            fmt = read_json_object(out / marker, what=marker, max_bytes=16 * 2**20
                                   ).get("format")
        except InputError:
            fmt = None
        if fmt != format_name:
            raise InputError(f"exists and is not {what}; refusing to replace it", out)
