"""Label files: a person's (frame, u, v, label) entries for a sortie, read and validated.

``anomalynav extract --negatives FILE`` takes such a file (``read_label_file``): label 2
entries become negatives, label 1 entries join the foothold positives. Entries are checked
with numpy, so a file of a million entries reads in about a second.
"""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anomalynav.data.patchset import PATCH_SIZE
from anomalynav.data.sortie import LABEL_TRAVERSABLE, LABEL_UNTRAVERSABLE, Sortie
from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json

__all__ = ["MAX_LABEL_ENTRIES", "LabelEntries", "centre_bounds", "read_label_file"]

#: Most entries a label file may hold (each may become a 32 KB patch in memory).
MAX_LABEL_ENTRIES = 1_000_000


def centre_bounds(width: int, height: int, patch: int) -> tuple[int, int, int, int]:
    """Inclusive (u_min, u_max, v_min, v_max) pixel centres whose patch fits in the image.

    A patch centred on (u, v) spans columns ``u - patch//2 .. u - patch//2 + patch - 1``
    (rows alike), as ``anomalynav.pipeline.extract.cut_patches`` cuts it.
    """
    half = patch // 2
    return half, width - patch + half, half, height - patch + half


@dataclass(frozen=True, eq=False)
class LabelEntries:
    """A label file's distinct entries and how many exact repeats of an entry were dropped.

    ``rows``: (n, 4) int64 (frame position in the sortie, u, v, label), in file order of
    first appearance.
    """

    rows: np.ndarray
    duplicates: int


_ENTRY_KEYS = ("frame", "u", "v", "label")
_INT64_MAX = int(np.iinfo(np.int64).max)


def read_label_file(path: str | Path, sortie: Sortie, patch: int = PATCH_SIZE
                    ) -> LabelEntries:
    """Read and validate a label file of ``(frame, u, v, label)`` entries.

    Format: a JSON list (or an object with a ``"labels"`` list) whose entries are either
    ``[frame, u, v, label]`` or ``{"frame": ..., "u": ..., "v": ..., "label": ...}``: frame is
    the sortie's frame number (as in ``frames/<frame>_rgb.png``), (u, v) the pixel column and
    row of the patch centre, label 1 (traversable -> positive) or 2 (untraversable ->
    negative). The patch around (u, v) must lie inside the image. At most
    ``MAX_LABEL_ENTRIES`` (1,000,000) entries: a person labels thousands, and every entry
    may become a 32x32 patch. Entries are checked with numpy, so a large file is quick.
    An entry repeated exactly counts once (``duplicates`` says how many were dropped).

    Raises:
        InputError naming the file: unreadable or invalid JSON, too many entries, a malformed
        entry, an unknown frame, a pixel outside the image or too near its border, a label
        other than 1 or 2, one pixel labelled both 1 and 2.
    """
    path = Path(path)
    data = read_json(path, what="label file")
    if isinstance(data, dict):
        data = data.get("labels")
    if not isinstance(data, list):
        raise InputError("expected a JSON list of (frame, u, v, label) entries "
                         "(or an object with a 'labels' list)", path)
    if len(data) > MAX_LABEL_ENTRIES:
        raise InputError(f"the label file has {len(data):,} entries, more than the "
                         f"{MAX_LABEL_ENTRIES:,} accepted", path)
    table = _entry_table(data, path)
    position = _check_entries(table, sortie, patch, path)
    keep = _first_of_each_pixel(table, position, path)
    rows = np.column_stack([position, table[:, 1:]])[keep]
    return LabelEntries(rows=rows, duplicates=int(len(table) - keep.sum()))


def _entry_values(n: int, entry: object, path: Path) -> list[int]:
    """[frame, u, v, label] of entry n; InputError if it is malformed."""
    if isinstance(entry, dict):
        missing = [k for k in _ENTRY_KEYS if k not in entry]
        if missing:
            raise InputError(f"entry {n}: missing {', '.join(missing)}", path)
        values = [entry[k] for k in _ENTRY_KEYS]
    elif isinstance(entry, list) and len(entry) == 4:
        values = entry
    else:
        raise InputError(f"entry {n}: expected [frame, u, v, label] or an object with "
                         "frame, u, v, label", path)
    if not all(type(x) is int and abs(x) <= _INT64_MAX for x in values):
        raise InputError(f"entry {n}: frame, u, v and label must be integers, got "
                         f"{values!r:.80}", path)
    return values


def _entry_table(data: list[object], path: Path) -> np.ndarray:
    """(n, 4) int64 [frame, u, v, label] of the entries; InputError naming a malformed one.

    Fast path for well-formed files (one pass of type checks, one array conversion); the
    per-entry path finds and names the first malformed entry.
    """
    rows = [[e.get(k) for k in _ENTRY_KEYS] if type(e) is dict else e for e in data]
    if (set(map(type, rows)) <= {list} and set(map(len, rows)) <= {4}
            and set(map(type, itertools.chain.from_iterable(rows))) <= {int}):
        with contextlib.suppress(OverflowError):  # beyond int64: the per-entry path says so
            flat = np.fromiter(itertools.chain.from_iterable(rows), np.int64, 4 * len(rows))
            return flat.reshape(-1, 4)
    values = [_entry_values(n, e, path) for n, e in enumerate(data)]
    return np.array(values, dtype=np.int64).reshape(-1, 4)


def _check_entries(table: np.ndarray, sortie: Sortie, patch: int, path: Path) -> np.ndarray:
    """(n,) frame positions of the entries; InputError naming the first invalid entry."""
    frame, u, v, label = table.T
    order = np.argsort(sortie.indices)
    k = np.minimum(np.searchsorted(sortie.indices[order], frame), len(order) - 1)
    position = order[k]
    u_min, u_max, v_min, v_max = centre_bounds(sortie.width, sortie.height, patch)
    checks = [
        (sortie.indices[position] != frame,
         lambda n: f"frame {frame[n]} is not in the sortie (frames "
                   f"{int(sortie.indices.min())}..{int(sortie.indices.max())})"),
        ((u < 0) | (u >= sortie.width) | (v < 0) | (v >= sortie.height),
         lambda n: f"pixel (u={u[n]}, v={v[n]}) outside the {sortie.width}x{sortie.height} "
                   "image"),
        ((u < u_min) | (u > u_max) | (v < v_min) | (v > v_max),
         lambda n: f"the {patch}x{patch} patch around (u={u[n]}, v={v[n]}) leaves the image; "
                   f"centres must have {u_min} <= u <= {u_max} and {v_min} <= v <= {v_max}"),
        ((label != LABEL_TRAVERSABLE) & (label != LABEL_UNTRAVERSABLE),
         lambda n: f"label must be 1 (traversable) or 2 (untraversable), got {label[n]}"),
    ]
    bad = np.logical_or.reduce([mask for mask, _ in checks])
    if bad.any():
        n = int(np.argmax(bad))
        message = next(describe for mask, describe in checks if mask[n])
        raise InputError(f"entry {n}: {message(n)}", path)
    return position


def _first_of_each_pixel(table: np.ndarray, position: np.ndarray, path: Path) -> np.ndarray:
    """(n,) bool: the first entry of each (frame, u, v); InputError if one has two labels."""
    # u, v < 2**15 (image side); positions < 2**31
    pixel = (position.astype(np.int64) << 32) | (table[:, 1] << 16) | table[:, 2]
    order = np.argsort(pixel, kind="stable")  # stable: a pixel's entries stay in file order
    same = pixel[order][1:] == pixel[order][:-1]
    clash = same & (table[order, 3][1:] != table[order, 3][:-1])
    if clash.any():
        j = int(np.argmax(clash))
        a, b = sorted((int(order[j]), int(order[j + 1])))
        f, u, v, lab = table[b].tolist()
        raise InputError(f"entry {b}: frame {f} pixel (u={u}, v={v}) is labelled {lab} here "
                         f"but {table[a, 3]} in entry {a}", path)
    keep = np.ones(len(table), dtype=bool)
    keep[order[1:][same]] = False
    return keep
