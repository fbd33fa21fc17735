"""Reading JSON written by people or other tools: every failure is one InputError naming the file.

``json.loads`` alone lets a hostile file through in several ways: ``NaN`` / ``Infinity``
constants (not JSON, but accepted), integers past Python's digit limit (``ValueError``),
deep nesting (``RecursionError``) and very large files (memory). This module is the one
place that guards against them; every reader of a JSON input goes through it.
"""

from __future__ import annotations

import gc
import math
from pathlib import Path
from typing import Any

from anomalynav.errors import InputError, check_regular

__all__ = ["MAX_JSON_BYTES", "finite_number", "read_json", "read_json_object"]

#: Largest JSON input read (bytes); larger files are refused before reading them.
MAX_JSON_BYTES = 64 * 1024 * 1024


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def read_json(path: str | Path, *, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES
              ) -> Any:
    """Parse the JSON file ``path``; InputError naming it if missing, too big or not valid.

    ``what`` names the file's role in the messages ("label file", "model description").
    NaN and Infinity are refused: they are not JSON, and no input of ours may hold them.
    """
    import json

    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputError(f"{what} not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", path) from None
    check_regular(path, what)
    if size > max_bytes:
        raise InputError(f"{what} is {size / 2**20:.0f} MiB, more than the "
                         f"{max_bytes / 2**20:.0f} MiB this reader accepts", path)
    collecting = gc.isenabled()
    gc.disable()  # millions of small containers would trigger many futile collections
    try:
        text = path.read_text(encoding="utf-8")
        return json.loads(text, parse_constant=_no_constant)
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", path) from None
    except UnicodeDecodeError:
        raise InputError(f"{what} is not UTF-8 text", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc})", path) from None
    except ValueError as exc:  # NaN/Infinity, or an integer past the digit limit
        raise InputError(f"not valid JSON ({exc})", path) from None
    except RecursionError:
        raise InputError("not valid JSON (nested too deeply)", path) from None
    finally:
        if collecting:
            gc.enable()


def read_json_object(path: str | Path, *, what: str = "JSON file",
                     max_bytes: int = MAX_JSON_BYTES) -> dict[str, Any]:
    """``read_json`` for files that must hold one JSON object."""
    data = read_json(path, what=what, max_bytes=max_bytes)
    if not isinstance(data, dict):
        raise InputError(f"{what} must hold a JSON object, found {type(data).__name__}", path)
    return data


def finite_number(value: Any, what: str, path: str | Path | None = None) -> float:
    """A JSON number (not a bool) as a finite float; InputError saying ``what`` otherwise.

    A 400-digit integer is valid JSON but no float: it is refused here, not overflowed.
    """
    if not isinstance(value, bool) and isinstance(value, int | float):
        try:
            x = float(value)
        except OverflowError:
            x = math.inf
        if math.isfinite(x):
            return x
    raise InputError(f"{what} must be a finite number, got {str(value)[:40]!r}", path)
