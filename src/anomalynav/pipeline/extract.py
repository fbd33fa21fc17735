"""Patch extraction: from a sortie to ANNA-layout positive (and negative) 32x32 patches.

``extract_sortie`` is the ``anomalynav extract`` stage (paper Sec. III-A). Positives come for
free from the footholds (``anomalynav.pipeline.footholds`` decides which frames see which foothold);
negatives, for test sorties, come from the ground-truth label images or from a person's
label file. The output folder::

    pos/                 positive samples (ANNA layout, raw values: rgb, depth, depth_3d_*,
                         normals_*), numbered 00000, 00001, ... in (frame, foothold) order
    neg/                 negative samples, same layout (only with ``negatives``)
    patches.csv          one row per sample: where its centre is and where it came from
    summary.json         counts per class, hazard class and frame; rejected views

is written atomically (it appears complete or not at all).
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import math
import os
from collections import Counter, deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from anomalynav.atomic import atomic_dir, check_replaceable
from anomalynav.data.anna import write_anna
from anomalynav.data.modalities import MAX_WINDOW, FrameGeometry, frame_geometry
from anomalynav.data.patchset import PATCH_SIZE, PatchSet
from anomalynav.data.sortie import (
    HAZARD_NAMES,
    LABEL_TRAVERSABLE,
    LABEL_UNTRAVERSABLE,
    Frame,
    Sortie,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json
from anomalynav.pipeline.footholds import (
    NO_DEPTH,
    OCCLUDED,
    VISIBLE,
    ViewCap,
    ViewRules,
    Views,
    candidate_views,
    view_priority,
    visibility,
)

__all__ = ["FORMAT_NAME", "MAX_LABEL_ENTRIES", "LabelEntries", "cut_patches", "extract_sortie",
           "read_label_file"]

FORMAT_NAME = "anomalynav.extract"
FORMAT_VERSION = 1
#: Most entries a label file may hold (each may become a 32 KB patch in memory).
MAX_LABEL_ENTRIES = 1_000_000
#: Class key of negatives whose frame has a label image but no hazard image.
UNKNOWN_HAZARD = -1
#: Independent random streams (combined with the seed).
_STREAM_NEG_PIXELS, _STREAM_NEG_ORDER, _STREAM_SELECT_POS, _STREAM_LABELS = 11, 12, 13, 14
#: Threads reading frames and computing their geometry ahead of the patch cutting.
_WORKERS = 2
#: Planned cuts per frame position: (u, v, hazard class, rank or selection key).
_Plan = dict[int, list[tuple[int, int, int, float]]]
_CSV_COLUMNS = ["sample", "class", "source", "frame", "u", "v", "foothold", "hazard",
                "gt_label", "z_proj", "z_measured"]


@dataclass
class _Sample:
    """One cut patch and where it came from (frame = position in the sortie)."""

    frame: int
    u: int
    v: int
    source: str  # "foothold" | "labels" | "gt"
    rgb: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    foothold: int = -1
    hazard: int | None = None
    gt_label: int | None = None
    z_proj: float | None = None
    z_measured: float | None = None
    rank: float = 0.0  # view cap (positives) or plan (negatives) order, lower first
    pick: float = 0.0  # positives: random key of the balance / limit selection, lower first


def cut_patches(rgb: np.ndarray, depth: np.ndarray, points: np.ndarray, normals: np.ndarray,
                u: np.ndarray, v: np.ndarray, patch: int = PATCH_SIZE
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut n patch x patch windows centred on pixels (u, v) out of one frame's raw arrays.

    The window of centre (u, v) spans rows ``v - patch//2 .. v - patch//2 + patch - 1`` (and
    columns alike), so the centre pixel sits at index ``patch//2`` of the patch. The caller
    guarantees the windows lie inside the image.

    Args:
        rgb: (H, W, 3) uint8; depth: (H, W) float32 m; points, normals: (H, W, 3) float32
            (gravity-aligned, see ``frame_geometry``).
        u, v: (n,) integer pixel columns and rows.
    Returns:
        (n, p, p, 3) uint8 rgb, (n, p, p) float32 depth, (n, p, p, 3) float32 points and
        normals (copies).
    """
    off = np.arange(patch) - patch // 2
    rows = (np.asarray(v, dtype=np.intp)[:, None] + off)[:, :, None]
    cols = (np.asarray(u, dtype=np.intp)[:, None] + off)[:, None, :]
    return rgb[rows, cols], depth[rows, cols], points[rows, cols], normals[rows, cols]


# --------------------------------------------------------------------------------------------
# Label files (a person's labels for real data)
# --------------------------------------------------------------------------------------------

def _patch_bounds(sortie: Sortie, patch: int) -> tuple[int, int, int, int]:
    """Inclusive (u_min, u_max, v_min, v_max) of centres whose patch fits in the image."""
    half = patch // 2
    return half, sortie.width - patch + half, half, sortie.height - patch + half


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
    u_min, u_max, v_min, v_max = _patch_bounds(sortie, patch)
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


# --------------------------------------------------------------------------------------------
# Negatives from ground truth: a stratified plan made from the label images
# --------------------------------------------------------------------------------------------

def _round_robin_quota(counts: np.ndarray, total: int, rank: np.ndarray) -> np.ndarray:
    """How many items each pile gives when ``total`` are taken round-robin, one per pile per
    round, piles visited in ``rank`` order (piles that run out are skipped).

    ``counts``, ``rank``: (P,) integers. Returns (P,) int64 quotas summing to
    ``min(total, counts.sum())``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if total >= counts.sum():
        return counts.copy()
    lo, hi = 0, int(counts.max())  # largest number of full rounds J: sum min(c, J) <= total
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if np.minimum(counts, mid).sum() <= total:
            lo = mid
        else:
            hi = mid - 1
    quota = np.minimum(counts, lo)
    more = np.flatnonzero(counts > lo)  # the partial round: first piles in rank order
    more = more[np.argsort(np.asarray(rank)[more], kind="stable")][: total - int(quota.sum())]
    quota[more] += 1
    return quota


def _plan_gt_negatives(sortie: Sortie, budget: int, seed: int, patch: int, progress: bool
                       ) -> tuple[dict[int, list[tuple[int, int, int, float]]], int]:
    """Choose up to ``budget`` negative centres, spread over hazard classes and frames.

    Reads every frame's label (and hazard) image once. Candidates are pixels labelled 2 whose
    patch fits in the image. Per (frame, class) up to ``budget`` pixels are drawn at random.
    Order: each class's draws round-robin over its frames (frames in a random order), the
    classes interleaved round-robin (in a random order); a class or frame that runs out
    leaves its share to the others. The plan is the first ``budget`` centres of that order,
    ranked by it, so any prefix (the final, balanced selection takes one) is as evenly
    spread over classes and frames as the candidates allow. Only counts are needed to find
    the plan, so memory stays ~4 bytes per draw.

    Returns:
        {frame position: [(u, v, hazard class, rank), ...]} and the number of candidate
        pixels in all frames.
    """
    u_min, u_max, v_min, v_max = _patch_bounds(sortie, patch)
    draws: list[tuple[int, int, np.ndarray]] = []  # (frame, class, (n, 2) int16 u, v)
    n_candidates = 0
    for i in tqdm(range(len(sortie)), desc="plan negatives", unit="frame",
                  disable=None if progress else True):
        label = sortie.truth(i, "label")
        if label is None:
            raise InputError("negatives='gt' needs ground-truth label images; missing",
                             sortie.frame_path(i, "label"))
        hazard = sortie.truth(i, "hazard")
        vv, uu = np.nonzero(label[v_min:v_max + 1, u_min:u_max + 1] == LABEL_UNTRAVERSABLE)
        n_candidates += len(vv)
        if not len(vv) or budget <= 0:
            continue
        vv, uu = vv + v_min, uu + u_min
        cls = (hazard[vv, uu] if hazard is not None
               else np.full(len(vv), UNKNOWN_HAZARD, dtype=np.int64))
        rng = np.random.default_rng([seed, _STREAM_NEG_PIXELS, i])
        for c in np.unique(cls).tolist():
            idx = np.flatnonzero(cls == c)
            pick = idx[rng.choice(len(idx), size=min(len(idx), budget), replace=False)]
            draws.append((i, int(c), np.stack([uu[pick], vv[pick]], 1).astype(np.int16)))
    if not draws:
        return {}, n_candidates

    rng = np.random.default_rng([seed, _STREAM_NEG_ORDER])
    frame_rank = rng.permutation(len(sortie))
    classes = sorted({c for _, c, _ in draws})
    class_rank = rng.permutation(len(classes))
    ci = np.array([classes.index(c) for _, c, _ in draws])
    n = np.array([len(d) for _, _, d in draws], dtype=np.int64)
    per_class = np.bincount(ci, weights=n, minlength=len(classes)).astype(np.int64)
    class_quota = _round_robin_quota(per_class, budget, class_rank)
    take = np.zeros(len(draws), dtype=np.int64)
    for k in range(len(classes)):
        members = np.flatnonzero(ci == k)
        frames = np.array([draws[m][0] for m in members])
        take[members] = _round_robin_quota(n[members], int(class_quota[k]), frame_rank[frames])

    # Rank the planned centres in the global order: within a class by (draw number, frame
    # rank), then position-in-class, class rank.
    sel = [(m, r) for m in range(len(draws)) for r in range(int(take[m]))]
    m_arr = np.array([m for m, _ in sel], dtype=np.int64)
    r_arr = np.array([r for _, r in sel], dtype=np.int64)
    f_arr = np.array([draws[m][0] for m in m_arr.tolist()], dtype=np.int64)
    c_arr = class_rank[ci[m_arr]]
    in_class = np.lexsort((frame_rank[f_arr], r_arr, c_arr))
    starts = np.searchsorted(c_arr[in_class], np.arange(len(classes)))
    pos_in_class = np.empty(len(sel), dtype=np.int64)
    pos_in_class[in_class] = np.arange(len(sel)) - starts[c_arr[in_class]]
    order = np.lexsort((c_arr, pos_in_class))
    plan: dict[int, list[tuple[int, int, int, float]]] = {}
    for rank, k in enumerate(order.tolist()):
        m, r = int(m_arr[k]), int(r_arr[k])
        i, c, uv = draws[m]
        plan.setdefault(i, []).append((int(uv[r, 0]), int(uv[r, 1]), c, float(rank)))
    return plan, n_candidates


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------

def _frames_with_geometry(sortie: Sortie, frames: list[int], window: int
                          ) -> Iterator[tuple[int, Frame, FrameGeometry]]:
    """Yield (i, frame, frame_geometry) for the given frame positions, in order.

    Frames are read and their geometry computed on worker threads a few frames ahead (PNG
    decoding, OpenCV and the numba FALS kernels release the GIL); results come back in
    order, so the output does not depend on the thread timing.
    """
    def load(i: int) -> tuple[int, Frame, FrameGeometry]:
        frame = sortie.frame(i)
        return i, frame, frame_geometry(frame.depth, sortie.K, frame.T_world_camera[:3, :3],
                                        window)

    workers = max(1, min(_WORKERS, os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque[Future[tuple[int, Frame, FrameGeometry]]] = deque()
        it = iter(frames)
        try:
            for i in itertools.islice(it, workers + 1):
                pending.append(pool.submit(load, i))
            while pending:
                result = pending.popleft().result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(pool.submit(load, nxt))
                yield result
        finally:
            for fut in pending:
                fut.cancel()


def _label_plans(labels: LabelEntries, pos_bound: int, limit: int | None, seed: int,
                 path: Path) -> tuple[_Plan, _Plan]:
    """Label-file entries to cut, per frame: negatives (by rank) and positives (by key).

    Only entries that balance and limit can keep are planned, so memory is bounded by what
    is written however long the file: the first ``pos_bound`` negatives of a seeded random
    order (the selection takes a prefix of it), and the ``min(limit, negatives)`` positives
    with the lowest seeded random keys (the selection takes the lowest keys).
    """
    neg = labels.rows[labels.rows[:, 3] == LABEL_UNTRAVERSABLE]
    if not len(neg):
        raise InputError("the label file has no untraversable (label 2) entries", path)
    neg_plan: _Plan = {}
    order = np.random.default_rng([seed, _STREAM_LABELS]).permutation(len(neg))
    for rank, k in enumerate(order[:pos_bound].tolist()):
        f, u, v, _ = neg[k].tolist()
        neg_plan.setdefault(f, []).append((u, v, UNKNOWN_HAZARD, float(rank)))
    pos = labels.rows[labels.rows[:, 3] == LABEL_TRAVERSABLE]
    key = np.random.default_rng([seed, _STREAM_SELECT_POS, 1]).random(len(pos))
    n_pos = len(neg) if limit is None else min(limit, len(neg))
    pos_plan: _Plan = {}
    for k in np.argsort(key, kind="stable")[:n_pos].tolist():
        f, u, v, _ = pos[k].tolist()
        pos_plan.setdefault(f, []).append((u, v, UNKNOWN_HAZARD, float(key[k])))
    return neg_plan, pos_plan


def _why_no_positives(sortie: Sortie, views: Views, status: np.ndarray, horizon_m: float
                      ) -> str:
    """Why no foothold gives a positive patch, from the view counts (the error message)."""
    n = len(sortie.footholds)
    if n == 0:
        return "nothing to extract: footholds.csv lists no footholds"
    if len(views) == 0:
        return (f"nothing to extract: no frame was taken within {horizon_m:g} m of travel "
                f"before any of the {n} touchdowns (are the footholds' stamps within the "
                "frames' time range?)")
    in_view = int(views.in_view.sum())
    if in_view == 0:
        return (f"nothing to extract: no foothold is in view of any frame ({len(views)} views "
                "within the horizon, all behind the camera or too near the image border)")
    return (f"nothing to extract: no foothold is visible in any frame; of the {in_view} "
            f"views in the image, {int((status == NO_DEPTH).sum())} have no valid depth at "
            f"the foothold and {int((status == OCCLUDED).sum())} are occluded")


def _check_out(out: Path, sortie_path: Path) -> None:
    """Refuse to replace anything but an earlier extract output (atomic_dir replaces whole)."""
    check_replaceable(out, "summary.json", FORMAT_NAME, "an extract output", source=sortie_path)


def _hazard_name(c: int | None) -> str:
    if c is None:
        return "unknown (no hazard image)"
    if c == UNKNOWN_HAZARD:
        return "untraversable"
    return HAZARD_NAMES.get(c, f"class {c}")


def _patchset(samples: list[_Sample]) -> PatchSet:
    return PatchSet(rgb=np.stack([s.rgb for s in samples]),
                    depth=np.stack([s.depth for s in samples]),
                    points=np.stack([s.points for s in samples]),
                    normals=np.stack([s.normals for s in samples]),
                    names=tuple(f"{s.frame}_{s.u}_{s.v}" for s in samples))


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.6g}"


def extract_sortie(sortie_path: str | Path, out: str | Path, *, negatives: str | None = None,
                   limit: int | None = None, horizon_m: float = 3.0, window: int = 15,
                   seed: int = 0, progress: bool = True, max_views: int | None = 3
                   ) -> dict[str, Any]:
    """Extract 32x32 positive (and negative) patches of a sortie into an ANNA-layout folder.

    Steps: (1) per frame, one ``frame_geometry`` (gravity-aligned points and FALS normals,
    with the sortie's K and ``R_oc = T_world_camera[:3, :3]``); (2) every foothold projected
    into the frames taken up to ``horizon_m`` of travel before its touchdown, kept if in
    front of the camera (z > 0.3 m), with the patch inside the image and visible by the
    occlusion test (``anomalynav.pipeline.footholds``), at most ``max_views`` views per
    foothold; (3)
    those patches (raw rgb, depth, points, normals; centre at the rounded projected pixel)
    written to ``out/pos/``; (4) negatives to ``out/neg/``. Positives and negatives are then
    balanced (the larger side subsampled to the smaller, seeded) and each capped at ``limit``.

    Args:
        sortie_path: a sortie folder (``read_sortie``).
        out: the output folder, written atomically; an existing one is replaced only if it
            is an earlier extract output (has its summary.json).
        negatives: None (positives only, for training sorties); ``"gt"``: pixels labelled
            untraversable (2) in the sortie's ground-truth label images, patch centred on the
            hazard and inside the image, spread evenly over hazard classes (per-pixel hazard
            images) and over frames; or the path of a JSON label file of ``(frame, u, v,
            label)`` entries made by a person (see ``read_label_file``): label 2 entries
            become negatives, label 1 entries join the foothold positives. Only entries that
            balance and ``limit`` can keep are cut, so memory follows what is written.
        limit: at most this many positives and at most this many negatives (None: no cap).
        horizon_m: metres of travel before a touchdown within which a frame may view the
            foothold (default 3 m).
        window: FALS normal window in pixels (odd; 15 suits 848x480).
        seed: seeds every random choice; the same seed gives byte-identical output.
        progress: show tqdm progress bars (on a terminal).
        max_views: visible views kept per foothold (before-touchdown views first, then at
            random); None keeps all.
    Returns:
        The summary also written to ``out/summary.json``: ``counts`` (pos, neg, positives by
        source, negatives by hazard class), ``views`` (foothold views in the horizon and how
        many were out of view / without depth / occluded / visible / dropped by the cap /
        written), ``footholds``, ``ground_truth`` (share of positive centres on pixels
        labelled traversable, of negative centres on untraversable ones; when the sortie has
        label images), ``label_file`` (distinct entries, duplicates dropped; None without
        one), ``per_frame`` and the options used. ``out/patches.csv`` lists every
        sample's centre (frame number, u, v), source, foothold index, ground-truth label and
        hazard class at the centre, projected and measured depth.
    Raises:
        InputError: a bad sortie, option, label file or output folder; or nothing to extract
            (no foothold gives a positive: the message says why, from the view counts).
    """
    sortie_path, out = Path(sortie_path), Path(out)
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int)
                              or limit < 1):
        raise InputError(f"limit must be a positive integer, got {limit!r}")
    if not isinstance(window, int) or not 3 <= window <= MAX_WINDOW or window % 2 == 0:
        raise InputError(f"window must be an odd integer from 3 to {MAX_WINDOW}, got "
                         f"{window!r}")
    if not (isinstance(horizon_m, int | float) and math.isfinite(horizon_m) and horizon_m >= 0):
        raise InputError(f"horizon must be a non-negative number of metres, got {horizon_m!r}")
    if max_views is not None and (not isinstance(max_views, int)
                                  or not 1 <= max_views <= 1_000_000):
        raise InputError(f"max_views must be an integer from 1 to 1000000, got {max_views!r}")
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    sortie = read_sortie(sortie_path)
    _check_out(out, sortie_path)
    rules = ViewRules(horizon_m=float(horizon_m), max_views=max_views, patch=PATCH_SIZE)
    n_frames = len(sortie)

    labels = None
    if negatives is not None and negatives != "gt":
        labels = read_label_file(negatives, sortie, PATCH_SIZE)
    n_label_pos = 0 if labels is None else int((labels.rows[:, 3] == LABEL_TRAVERSABLE).sum())

    views = candidate_views(sortie.poses, sortie.stamps, sortie.K, sortie.width, sortie.height,
                            sortie.footholds.xyz, sortie.footholds.stamp, rules)
    priority = view_priority(views, seed)
    select_key = np.random.default_rng([seed, _STREAM_SELECT_POS]).random(len(views))
    by_frame = np.searchsorted(views.frame, np.arange(n_frames + 1))
    status = np.full(len(views), -1, dtype=np.int8)  # -1: out of view
    if not views.in_view.any() and n_label_pos == 0:  # fail before reading any frame
        raise InputError(_why_no_positives(sortie, views, status, horizon_m), sortie.root)

    # Upper bound on positives (before the occlusion test): plans the negatives' budget.
    in_view_per_foothold = np.bincount(views.foothold[views.in_view],
                                       minlength=len(sortie.footholds))
    cap = in_view_per_foothold if max_views is None else np.minimum(in_view_per_foothold,
                                                                     max_views)
    pos_bound = int(cap.sum()) + n_label_pos
    if limit is not None:
        pos_bound = min(pos_bound, limit)

    neg_plan: _Plan = {}
    pos_labelled: _Plan = {}
    neg_candidates = 0
    if negatives == "gt":
        neg_plan, neg_candidates = _plan_gt_negatives(sortie, pos_bound, seed, PATCH_SIZE,
                                                      progress)
        if neg_candidates == 0:
            raise InputError("negatives='gt' but no frame has a pixel labelled untraversable "
                             "(2) with its patch inside the image", sortie.root)
    elif labels is not None:
        neg_candidates = len(labels.rows) - n_label_pos
        neg_plan, pos_labelled = _label_plans(labels, pos_bound, limit, seed, Path(negatives))

    # One pass over the frames: read once, one frame_geometry, cut every patch it gives.
    view_cap = ViewCap(max_views)
    label_pos: list[_Sample] = []
    neg_samples: list[_Sample] = []
    n_dropped = 0
    needed = [i for i in range(n_frames)
              if views.in_view[by_frame[i]:by_frame[i + 1]].any() or i in neg_plan
              or i in pos_labelled]
    frames = _frames_with_geometry(sortie, needed, window)
    for i, frame, geo in tqdm(frames, total=len(needed), desc="extract", unit="frame",
                              disable=None if progress else True):
        lo, hi = int(by_frame[i]), int(by_frame[i + 1])
        sel = lo + np.flatnonzero(views.in_view[lo:hi])
        todo_neg = neg_plan.get(i, [])
        todo_lab = pos_labelled.get(i, [])
        raw = (frame.rgb, frame.depth, geo.points, geo.normals)

        def gt_at(u: np.ndarray, v: np.ndarray, fr: Frame = frame
                  ) -> tuple[list[int | None], list[int | None]]:
            lab = [None] * len(u) if fr.label is None else fr.label[v, u].tolist()
            haz = [None] * len(u) if fr.hazard is None else fr.hazard[v, u].tolist()
            return lab, haz

        if len(sel):
            u, v = views.u[sel], views.v[sel]
            measured = frame.depth[v, u]
            st = visibility(views.z[sel], measured, rules)
            status[sel] = st
            ok = np.flatnonzero(st == VISIBLE)
            if len(ok):
                parts = cut_patches(*raw, u[ok], v[ok])
                labs, hazs = gt_at(u[ok], v[ok])
                for j, k in enumerate(ok.tolist()):
                    p = int(sel[k])
                    # copies: a view dropped by the cap must not keep its batch alive
                    s = _Sample(frame=i, u=int(u[k]), v=int(v[k]), source="foothold",
                                rgb=parts[0][j].copy(), depth=parts[1][j].copy(),
                                points=parts[2][j].copy(), normals=parts[3][j].copy(),
                                foothold=int(views.foothold[p]),
                                hazard=hazs[j], gt_label=labs[j], z_proj=float(views.z[p]),
                                z_measured=float(measured[k]), rank=float(priority[p]),
                                pick=float(select_key[p]))
                    _kept, dropped = view_cap.offer(s.foothold, s.rank, s)
                    n_dropped += dropped is not None
        neg_source = "gt" if negatives == "gt" else "labels"
        for todo, source, dest in ((todo_lab, "labels", label_pos),
                                   (todo_neg, neg_source, neg_samples)):
            if not todo:
                continue
            u = np.array([t[0] for t in todo], dtype=np.intp)
            v = np.array([t[1] for t in todo], dtype=np.intp)
            parts = cut_patches(*raw, u, v)
            labs, hazs = gt_at(u, v)
            for j, t in enumerate(todo):
                is_gt_neg = dest is neg_samples and negatives == "gt"
                dest.append(_Sample(
                    frame=i, u=int(u[j]), v=int(v[j]), source=source, rgb=parts[0][j],
                    depth=parts[1][j], points=parts[2][j], normals=parts[3][j],
                    hazard=t[2] if is_gt_neg else hazs[j], gt_label=labs[j],
                    z_measured=float(frame.depth[v[j], u[j]]),
                    rank=t[3] if dest is neg_samples else 0.0,
                    pick=t[3] if dest is label_pos else 0.0))

    # Balance and cap: positives by their random selection keys, negatives by plan order.
    positives: list[_Sample] = [s for s in view_cap.kept() if isinstance(s, _Sample)]
    positives += label_pos
    if not positives:
        raise InputError(_why_no_positives(sortie, views, status, horizon_m), sortie.root)
    n_keep = len(positives) if negatives is None else min(len(positives), len(neg_samples))
    if limit is not None:
        n_keep = min(n_keep, limit)
    positives = sorted(positives, key=lambda s: s.pick)[:n_keep]
    positives.sort(key=lambda s: (s.frame, s.source, s.foothold, s.v, s.u))
    negs = sorted(neg_samples, key=lambda s: s.rank)[:n_keep] if negatives is not None else []
    negs.sort(key=lambda s: (s.frame, s.v, s.u))

    summary = _summary(sortie, views, status, positives, negs, n_dropped, neg_candidates,
                       rules, labels, negatives=negatives, limit=limit, window=window,
                       seed=seed)
    with atomic_dir(out) as tmp:
        rows = []
        for cls, samples in (("pos", positives), ("neg", negs)):
            if not samples:
                continue
            names = write_anna(tmp / cls, _patchset(samples))
            for name, s in zip(names, samples, strict=True):
                rows.append([f"{cls}/{Path(name).name}", cls, s.source,
                             int(sortie.indices[s.frame]), s.u, s.v, s.foothold,
                             "" if s.hazard is None else s.hazard,
                             "" if s.gt_label is None else s.gt_label,
                             _num(s.z_proj), _num(s.z_measured)])
        with (tmp / "patches.csv").open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(_CSV_COLUMNS)
            writer.writerows(rows)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n",
                                          encoding="utf-8")
    return summary


def _summary(sortie: Sortie, views: Views, status: np.ndarray, positives: list[_Sample],
             negs: list[_Sample], n_dropped: int, neg_candidates: int, rules: ViewRules,
             labels: LabelEntries | None, *,
             negatives: str | None, limit: int | None, window: int, seed: int
             ) -> dict[str, Any]:
    n_frames = len(sortie)
    in_view = views.in_view
    kept_views = sum(1 for s in positives if s.source == "foothold")
    visible = int((status == VISIBLE).sum())
    views_summary = {
        "in_horizon": len(views),
        "out_of_view": int((~in_view).sum()),
        "no_depth": int((status == NO_DEPTH).sum()),
        "occluded": int((status == OCCLUDED).sum()),
        "visible": visible,
        "dropped_by_cap": int(n_dropped),
        "dropped_by_balance_or_limit": visible - int(n_dropped) - kept_views,
        "written": kept_views,
    }
    seen = np.zeros(len(sortie.footholds), dtype=bool)
    seen[views.foothold[status == VISIBLE]] = True
    written = {s.foothold for s in positives if s.source == "foothold"}
    per_frame = []
    fr_status = [Counter() for _ in range(n_frames)]
    for k, st in zip(views.frame.tolist(), status.tolist(), strict=True):
        fr_status[k][st] += 1
    pos_count = Counter(s.frame for s in positives)
    neg_count = Counter(s.frame for s in negs)
    for i in range(n_frames):
        c = fr_status[i]
        per_frame.append({"frame": int(sortie.indices[i]), "pos": pos_count[i],
                          "neg": neg_count[i], "visible": c[VISIBLE], "occluded": c[OCCLUDED],
                          "no_depth": c[NO_DEPTH], "out_of_view": c[-1]})
    counts = {
        "pos": len(positives),
        "neg": len(negs),
        "pos_by_source": dict(sorted(Counter(s.source for s in positives).items())),
        "neg_by_hazard": dict(sorted(Counter(_hazard_name(s.hazard) for s in negs).items())),
    }
    gt: dict[str, Any] = {}
    pos_lab = [s.gt_label for s in positives if s.gt_label is not None]
    neg_lab = [s.gt_label for s in negs if s.gt_label is not None]
    if pos_lab:
        gt["pos_checked"] = len(pos_lab)
        gt["pos_on_traversable"] = sum(x == LABEL_TRAVERSABLE for x in pos_lab) / len(pos_lab)
    if neg_lab:
        gt["neg_checked"] = len(neg_lab)
        gt["neg_on_untraversable"] = (sum(x == LABEL_UNTRAVERSABLE for x in neg_lab)
                                      / len(neg_lab))
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "sortie": str(sortie.root),
        "frames": n_frames,
        "size": [sortie.width, sortie.height],
        "options": {"negatives": negatives, "limit": limit, "window": window, "seed": seed,
                    "rules": rules.as_dict()},
        "counts": counts,
        "footholds": {"total": len(sortie.footholds), "seen": int(seen.sum()),
                      "written": len(written)},
        "views": views_summary,
        "negative_candidates": int(neg_candidates),
        "label_file": None if labels is None else {
            "entries": len(labels.rows), "duplicates_dropped": labels.duplicates},
        "ground_truth": gt,
        "per_frame": per_frame,
        "files": {"pos": "pos" if positives else None, "neg": "neg" if negs else None,
                  "patches": "patches.csv"},
    }
