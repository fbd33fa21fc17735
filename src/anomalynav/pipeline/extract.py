"""Patch extraction: from a sortie to ANNA-layout positive (and negative) 32x32 patches.

``extract_sortie`` is the ``anomalynav extract`` stage (paper Sec. III-A), in four steps over
plain data: *plan* (``plan_extract``: which views and label pixels to cut, from poses,
footholds and label images, before any frame is read), *cut* (``cut_sortie``: one pass over
the frames, ``cut_frame`` cutting each frame's patches), *select* (``select_samples``: the
balance and ``limit``) and *write* (``write_extract``). Positives come for free from the
footholds (``anomalynav.pipeline.footholds`` decides which frames see which foothold);
negatives, for test sorties, come from the ground-truth label images or from a person's
label file (``anomalynav.pipeline.labelfile``). The output folder::

    pos/                 positive samples (ANNA layout, raw values: rgb, depth, depth_3d_*,
                         normals_*), numbered 00000, 00001, ... in (frame, foothold) order
    neg/                 negative samples, same layout (only with ``negatives``)
    patches.csv          one row per sample: where its centre is and where it came from
    summary.json         counts per class, hazard class and frame; rejected views

is written atomically (it appears complete or not at all).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import itertools
import json
import math
from collections import Counter, deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from anomalynav.atomic import atomic_dir, check_replaceable
from anomalynav.cores import current_threads
from anomalynav.data.anna import EXTRACT_FORMAT, write_anna
from anomalynav.data.depthclean import speckles_filled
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
from anomalynav.errors import InputError, check_regular
from anomalynav.pipeline.depthmatch import (
    band_edges,
    band_index,
    band_quotas,
    depth_stats,
    depth_warnings,
    expected_positive_depths,
    matched_counts,
)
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
from anomalynav.pipeline.labelfile import LabelEntries, centre_bounds, read_label_file

__all__ = ["FORMAT_NAME", "MAX_DEPTH_BANDS", "CutPlan", "Cuts", "DepthBands", "ExtractPlan",
           "ExtractSettings", "FrameCuts", "PatchSample", "Selection", "cut_frame",
           "cut_patches", "cut_sortie", "extract_sortie", "extract_summary", "plan_extract",
           "read_sample_hazards", "select_samples", "write_extract"]

FORMAT_NAME = EXTRACT_FORMAT
FORMAT_VERSION = 1
#: Class key of negatives whose frame has a label image but no hazard image.
UNKNOWN_HAZARD = -1
#: Independent random streams (combined with the seed).
_STREAM_NEG_PIXELS, _STREAM_NEG_ORDER, _STREAM_SELECT_POS, _STREAM_LABELS = 11, 12, 13, 14
#: Most depth bands ``depth_bands`` may ask for.
MAX_DEPTH_BANDS = 64
#: Threads reading frames and computing their geometry ahead of the patch cutting.
_WORKERS = 2
#: Planned cuts per frame position: (u, v, hazard class, rank or selection key).
CutPlan = dict[int, list[tuple[int, int, int, float]]]
_CSV_COLUMNS = ["sample", "class", "source", "frame", "u", "v", "foothold", "hazard",
                "gt_label", "z_proj", "z_measured"]


@dataclass(frozen=True)
class ExtractSettings:
    """What ``extract_sortie`` extracts; validated once here (InputError one-liners).

    Attributes:
        negatives: None (positives only, for training sorties); ``"gt"``: pixels labelled
            untraversable (2) in the sortie's ground-truth label images, patch centred on
            the hazard and inside the image, spread evenly over hazard classes (per-pixel
            hazard images) and over frames; or the path of a JSON label file of ``(frame,
            u, v, label)`` entries made by a person (``read_label_file``): label 2 entries
            become negatives, label 1 entries join the foothold positives. Only entries that
            balance and ``limit`` can keep are cut, so memory follows what is written.
        limit: at most this many positives and at most this many negatives (None: no cap).
        horizon_m: metres of travel before a touchdown within which a frame may view the
            foothold (default 3 m).
        window: FALS normal window in pixels (odd; 15 suits 848x480).
        seed: seeds every random choice; the same seed gives byte-identical output.
        max_views: visible views kept per foothold (before-touchdown views first, then at
            random); None keeps all.
        depth_bands: with ``"gt"`` negatives, match the negatives' centre depths to the
            positives': this many bands at quantiles of the positives' expected depths,
            negatives only within their range, and as many of each class written per band
            (``anomalynav.pipeline.depthmatch``); 0 draws negatives at any depth.
    """

    negatives: str | None = None
    limit: int | None = None
    horizon_m: float = 3.0
    window: int = 15
    seed: int = 0
    max_views: int | None = 3
    depth_bands: int = 8

    def __post_init__(self) -> None:
        limit, window, horizon_m = self.limit, self.window, self.horizon_m
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int)
                                  or limit < 1):
            raise InputError(f"limit must be a positive integer, got {limit!r}")
        if not isinstance(window, int) or not 3 <= window <= MAX_WINDOW or window % 2 == 0:
            raise InputError(f"window must be an odd integer from 3 to {MAX_WINDOW}, got "
                             f"{window!r}")
        if not (isinstance(horizon_m, int | float) and math.isfinite(horizon_m)
                and horizon_m >= 0):
            raise InputError(f"horizon must be a non-negative number of metres, got "
                             f"{horizon_m!r}")
        if self.max_views is not None and (not isinstance(self.max_views, int)
                                           or not 1 <= self.max_views <= 1_000_000):
            raise InputError(f"max_views must be an integer from 1 to 1000000, got "
                             f"{self.max_views!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {self.seed!r}")
        if (isinstance(self.depth_bands, bool) or not isinstance(self.depth_bands, int)
                or not 0 <= self.depth_bands <= MAX_DEPTH_BANDS):
            raise InputError(f"depth bands must be an integer from 0 to {MAX_DEPTH_BANDS}, "
                             f"got {self.depth_bands!r}")

    @property
    def depth_matched(self) -> bool:
        """Whether ``"gt"`` negatives are matched to the positives' depths."""
        return self.negatives == "gt" and self.depth_bands > 0

    @property
    def rules(self) -> ViewRules:
        """The foothold view rules these settings give (patch side ``PATCH_SIZE``)."""
        return ViewRules(horizon_m=float(self.horizon_m), max_views=self.max_views,
                         patch=PATCH_SIZE)

    @property
    def label_file(self) -> Path | None:
        """The label file named by ``negatives``; None for no negatives or ``"gt"``."""
        return None if self.negatives in (None, "gt") else Path(self.negatives)


@dataclass(frozen=True, eq=False)
class PatchSample:
    """One cut patch and where it came from (frame = position in the sortie).

    ``rgb``: (p, p, 3) uint8; ``depth``: (p, p) float32 m; ``points``, ``normals``:
    (p, p, 3) float32 (gravity-aligned, see ``frame_geometry``). ``rank`` orders the view
    cap (positives) or the plan (negatives), lower first; ``pick`` is a positive's random
    key for the balance / limit selection, lower first.
    """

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
    rank: float = 0.0
    pick: float = 0.0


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


@dataclass(frozen=True, eq=False)
class DepthBands:
    """Depth strata of the ``"gt"`` negatives (``anomalynav.pipeline.depthmatch``):
    ``edges`` (k + 1,) m, the positives' ``expected`` depths (m) they were placed on and
    the negatives planned per band, ``quotas`` (k,; None until planned)."""

    edges: np.ndarray
    expected: np.ndarray
    quotas: np.ndarray | None = None


_Draw = tuple[int, int, np.ndarray]  # (frame, hazard class, (n, 2) int16 u, v)


def _draw_candidates(sortie: Sortie, budget: int, seed: int, patch: int,
                     bands: DepthBands | None, progress: bool
                     ) -> tuple[list[list[_Draw]], int, np.ndarray]:
    """Per depth band, random draws of candidate centres per (frame, hazard class).

    Candidates are pixels labelled 2 whose patch fits in the image (and, with ``bands``,
    whose depth lies within the bands); per (frame, band, class) up to ``budget`` are
    drawn. Reads every frame's label, hazard (and depth, its speckles filled as the patches
    are cut) image once.
    Returns the draws of each band, the candidate pixels in all frames (any depth) and the
    candidates per band.
    """
    u_min, u_max, v_min, v_max = centre_bounds(sortie.width, sortie.height, patch)
    k = 1 if bands is None else len(bands.edges) - 1
    draws: list[list[_Draw]] = [[] for _ in range(k)]
    per_band = np.zeros(k, dtype=np.int64)
    n_candidates = 0
    for i in tqdm(range(len(sortie)), desc="plan negatives", unit="frame",
                  disable=None if progress else True):
        label = sortie.truth(i, "label")
        if label is None:
            raise InputError("negatives='gt' needs ground-truth label images; missing",
                             sortie.frame_path(i, "label"))
        vv, uu = np.nonzero(label[v_min:v_max + 1, u_min:u_max + 1] == LABEL_UNTRAVERSABLE)
        n_candidates += len(vv)
        if not len(vv) or budget <= 0:
            continue
        vv, uu = vv + v_min, uu + u_min
        band = (np.zeros(len(vv), dtype=np.int64) if bands is None
                else band_index(speckles_filled(sortie.depth(i))[vv, uu], bands.edges))
        per_band += np.bincount(band[band >= 0], minlength=k)
        hazard = sortie.truth(i, "hazard")
        cls = (hazard[vv, uu] if hazard is not None
               else np.full(len(vv), UNKNOWN_HAZARD, dtype=np.int64))
        rng = np.random.default_rng([seed, _STREAM_NEG_PIXELS, i])
        for b in np.unique(band[band >= 0]).tolist():
            for c in np.unique(cls[band == b]).tolist():
                idx = np.flatnonzero((band == b) & (cls == c))
                pick = idx[rng.choice(len(idx), size=min(len(idx), budget), replace=False)]
                draws[b].append((i, int(c), np.stack([uu[pick], vv[pick]], 1)
                                 .astype(np.int16)))
    return draws, n_candidates, per_band


def _rank_draws(draws: list[_Draw], budget: int, n_frames: int, rng: np.random.Generator
                ) -> list[tuple[int, int, int, int]]:
    """The first ``budget`` centres of ``draws``, spread over hazard classes and frames.

    Order: each class's draws round-robin over its frames (frames in a random order), the
    classes interleaved round-robin (in a random order); a class or frame that runs out
    leaves its share to the others, so any prefix is as evenly spread as the candidates
    allow. Returns (frame, u, v, class) in that order.
    """
    if not draws or budget <= 0:
        return []
    frame_rank = rng.permutation(n_frames)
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

    # Within a class by (draw number, frame rank), then position-in-class, class rank.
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
    out = []
    for k in order.tolist():
        m, r = int(m_arr[k]), int(r_arr[k])
        i, c, uv = draws[m]
        out.append((i, int(uv[r, 0]), int(uv[r, 1]), c))
    return out


def _plan_gt_negatives(sortie: Sortie, budget: int, seed: int, patch: int,
                       bands: DepthBands | None, progress: bool
                       ) -> tuple[CutPlan, int, np.ndarray, DepthBands | None]:
    """Choose negative centres from the label images, spread over hazard classes, frames
    and (with ``bands``) depth bands: up to ``budget`` in all without bands; with them
    each band's ``band_quotas`` share (``PLAN_SLACK`` more than the positives expected
    there, so up to ~1.25 x ``budget``), the matched selection keeping equal counts per band.

    Each band is ranked by ``_rank_draws``; the bands are interleaved by rank / quota.
    Only counts are needed to find the plan, so memory stays ~4 bytes per draw.

    Returns:
        {frame position: [(u, v, hazard class, rank), ...]}, the number of candidate pixels
        in all frames, the candidates per band and ``bands`` with its quotas.
    """
    draws, n_candidates, per_band = _draw_candidates(sortie, budget, seed, patch, bands,
                                                     progress)
    if bands is None:
        quotas = np.full(1, budget)
    else:
        quotas = band_quotas(bands.expected, bands.edges, budget, per_band)
        bands = dataclasses.replace(bands, quotas=quotas)
    keyed: list[tuple[float, int, int, int, int]] = []
    for b, band_draws in enumerate(draws):
        stream = [seed, _STREAM_NEG_ORDER] if bands is None else [seed, _STREAM_NEG_ORDER, b]
        ranked = _rank_draws(band_draws, int(quotas[b]), len(sortie),
                             np.random.default_rng(stream))
        keyed += [((k + 0.5) / int(quotas[b]), b, *t) for k, t in enumerate(ranked)]
    keyed.sort(key=lambda t: (t[0], t[1]))
    plan: CutPlan = {}
    for rank, (_, _, i, u, v, c) in enumerate(keyed):
        plan.setdefault(i, []).append((u, v, c, float(rank)))
    return plan, n_candidates, per_band, bands


def _label_plans(labels: LabelEntries, pos_bound: int, limit: int | None, seed: int,
                 path: Path) -> tuple[CutPlan, CutPlan]:
    """Label-file entries to cut, per frame: negatives (by rank) and positives (by key).

    Only entries that balance and limit can keep are planned, so memory is bounded by what
    is written however long the file: the first ``pos_bound`` negatives of a seeded random
    order (the selection takes a prefix of it), and the ``min(limit, negatives)`` positives
    with the lowest seeded random keys (the selection takes the lowest keys).
    """
    neg = labels.rows[labels.rows[:, 3] == LABEL_UNTRAVERSABLE]
    if not len(neg):
        raise InputError("the label file has no untraversable (label 2) entries", path)
    neg_plan: CutPlan = {}
    order = np.random.default_rng([seed, _STREAM_LABELS]).permutation(len(neg))
    for rank, k in enumerate(order[:pos_bound].tolist()):
        f, u, v, _ = neg[k].tolist()
        neg_plan.setdefault(f, []).append((u, v, UNKNOWN_HAZARD, float(rank)))
    pos = labels.rows[labels.rows[:, 3] == LABEL_TRAVERSABLE]
    key = np.random.default_rng([seed, _STREAM_SELECT_POS, 1]).random(len(pos))
    n_pos = len(neg) if limit is None else min(limit, len(neg))
    pos_plan: CutPlan = {}
    for k in np.argsort(key, kind="stable")[:n_pos].tolist():
        f, u, v, _ = pos[k].tolist()
        pos_plan.setdefault(f, []).append((u, v, UNKNOWN_HAZARD, float(key[k])))
    return neg_plan, pos_plan


# --------------------------------------------------------------------------------------------
# Plan: what to cut, before any frame is read
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ExtractPlan:
    """What ``cut_sortie`` cuts, decided from poses, footholds and label images.

    Attributes:
        views: every (foothold, frame) view within the horizon (``candidate_views``), P long.
        priority: (P,) float64 view cap keys (``view_priority``), lower kept first.
        select_key: (P,) float64 random keys of the balance / limit selection, lower first.
        by_frame: (N + 1,) view index bounds: frame i's views are
            ``by_frame[i]:by_frame[i + 1]``.
        labels: the label file's entries, or None.
        negatives: negative centres per frame position (``CutPlan``, rank in the plan).
        label_positives: label-file positive centres per frame position (selection key).
        negative_candidates: pixels or entries negatives were drawn from.
        frames: (sorted) frame positions that give a patch, the only frames read.
        bands: the depth bands negatives were matched in (None: not matched).
        band_candidates: (k,) candidate pixels per depth band (None: not matched).
    """

    views: Views
    priority: np.ndarray
    select_key: np.ndarray
    by_frame: np.ndarray
    labels: LabelEntries | None
    negatives: CutPlan
    label_positives: CutPlan
    negative_candidates: int
    frames: list[int]
    bands: DepthBands | None = None
    band_candidates: np.ndarray | None = None


def plan_extract(sortie: Sortie, settings: ExtractSettings, progress: bool = False
                 ) -> ExtractPlan:
    """Plan the cuts of ``sortie``; InputError for a bad label file or nothing to extract.

    Negatives are budgeted by an upper bound on the positives (views in the image, capped
    per foothold, plus label-file positives, capped by ``limit``), so the negatives cut are
    at most as many as the balance can keep.
    """
    seed, n_frames = settings.seed, len(sortie)
    label_file = settings.label_file
    labels = None if label_file is None else read_label_file(label_file, sortie, PATCH_SIZE)
    n_label_pos = 0 if labels is None else int((labels.rows[:, 3] == LABEL_TRAVERSABLE).sum())
    views = candidate_views(sortie.poses, sortie.stamps, sortie.K, sortie.width, sortie.height,
                            sortie.footholds.xyz, sortie.footholds.stamp, settings.rules)
    priority = view_priority(views, seed)
    select_key = np.random.default_rng([seed, _STREAM_SELECT_POS]).random(len(views))
    by_frame = np.searchsorted(views.frame, np.arange(n_frames + 1))
    if not views.in_view.any() and n_label_pos == 0:  # fail before reading any frame
        status = np.full(len(views), -1, dtype=np.int8)
        raise InputError(_why_no_positives(sortie, views, status, settings.horizon_m),
                         sortie.root)
    in_view_per_foothold = np.bincount(views.foothold[views.in_view],
                                       minlength=len(sortie.footholds))
    cap = (in_view_per_foothold if settings.max_views is None
           else np.minimum(in_view_per_foothold, settings.max_views))
    pos_bound = int(cap.sum()) + n_label_pos
    if settings.limit is not None:
        pos_bound = min(pos_bound, settings.limit)
    neg_plan: CutPlan = {}
    pos_labelled: CutPlan = {}
    neg_candidates = 0
    bands = band_candidates = None
    if settings.depth_matched and views.in_view.any():
        expected = expected_positive_depths(views, priority, settings.max_views)
        bands = DepthBands(band_edges(expected, settings.depth_bands), expected)
    if settings.negatives == "gt":
        neg_plan, neg_candidates, band_candidates, bands = _plan_gt_negatives(
            sortie, pos_bound, seed, PATCH_SIZE, bands, progress)
        if bands is None:
            band_candidates = None
        if neg_candidates == 0:
            raise InputError("negatives='gt' but no frame has a pixel labelled untraversable "
                             "(2) with its patch inside the image", sortie.root)
    elif labels is not None and label_file is not None:
        neg_candidates = len(labels.rows) - n_label_pos
        neg_plan, pos_labelled = _label_plans(labels, pos_bound, settings.limit, seed,
                                              label_file)
    frames = [i for i in range(n_frames)
              if views.in_view[by_frame[i]:by_frame[i + 1]].any() or i in neg_plan
              or i in pos_labelled]
    return ExtractPlan(views=views, priority=priority, select_key=select_key,
                       by_frame=by_frame, labels=labels, negatives=neg_plan,
                       label_positives=pos_labelled, negative_candidates=neg_candidates,
                       frames=frames, bands=bands, band_candidates=band_candidates)


# --------------------------------------------------------------------------------------------
# Cut: one pass over the frames
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class FrameCuts:
    """What one frame gives: its in-view views' occlusion codes and its patches.

    Attributes:
        views: (k,) indices into the plan's views (those of the frame that are in view).
        status: (k,) int8 ``visibility`` codes of those views.
        footholds: a sample per visible view, in view order (copies: a view the cap drops
            must not keep its frame's batch alive).
        label_positives, negatives: the planned label-file positives and negatives.
    """

    views: np.ndarray
    status: np.ndarray
    footholds: list[PatchSample]
    label_positives: list[PatchSample]
    negatives: list[PatchSample]


def _truth_at(frame: Frame, u: np.ndarray, v: np.ndarray
              ) -> tuple[list[int | None], list[int | None]]:
    """Ground-truth label and hazard class at pixels (u, v), None without the image."""
    lab = [None] * len(u) if frame.label is None else frame.label[v, u].tolist()
    haz = [None] * len(u) if frame.hazard is None else frame.hazard[v, u].tolist()
    return lab, haz


def _foothold_samples(i: int, frame: Frame, raw: tuple[np.ndarray, ...], plan: ExtractPlan,
                      rules: ViewRules) -> tuple[np.ndarray, np.ndarray, list[PatchSample]]:
    """Occlusion test of frame i's in-view views, and a patch per visible one."""
    views = plan.views
    lo, hi = int(plan.by_frame[i]), int(plan.by_frame[i + 1])
    sel = lo + np.flatnonzero(views.in_view[lo:hi])
    if not len(sel):
        return sel, np.zeros(0, dtype=np.int8), []
    u, v = views.u[sel], views.v[sel]
    measured = frame.depth[v, u]
    status = visibility(views.z[sel], measured, rules)
    ok = np.flatnonzero(status == VISIBLE)
    if not len(ok):
        return sel, status, []
    parts = cut_patches(*raw, u[ok], v[ok])
    labs, hazs = _truth_at(frame, u[ok], v[ok])
    samples = []
    for j, k in enumerate(ok.tolist()):
        p = int(sel[k])
        samples.append(PatchSample(
            frame=i, u=int(u[k]), v=int(v[k]), source="foothold", rgb=parts[0][j].copy(),
            depth=parts[1][j].copy(), points=parts[2][j].copy(), normals=parts[3][j].copy(),
            foothold=int(views.foothold[p]), hazard=hazs[j], gt_label=labs[j],
            z_proj=float(views.z[p]), z_measured=float(measured[k]),
            rank=float(plan.priority[p]), pick=float(plan.select_key[p])))
    return sel, status, samples


def _planned_samples(i: int, frame: Frame, raw: tuple[np.ndarray, ...],
                     todo: list[tuple[int, int, int, float]], source: str, negative: bool
                     ) -> list[PatchSample]:
    """Patches at frame i's planned centres: negatives ranked by the plan (a ``"gt"``
    negative keeps its planned hazard class), label-file positives keyed for selection."""
    if not todo:
        return []
    u = np.array([t[0] for t in todo], dtype=np.intp)
    v = np.array([t[1] for t in todo], dtype=np.intp)
    parts = cut_patches(*raw, u, v)
    labs, hazs = _truth_at(frame, u, v)
    return [PatchSample(
        frame=i, u=int(u[j]), v=int(v[j]), source=source, rgb=parts[0][j],
        depth=parts[1][j], points=parts[2][j], normals=parts[3][j],
        hazard=t[2] if negative and source == "gt" else hazs[j], gt_label=labs[j],
        z_measured=float(frame.depth[v[j], u[j]]),
        rank=t[3] if negative else 0.0, pick=0.0 if negative else t[3])
        for j, t in enumerate(todo)]


def cut_frame(i: int, frame: Frame, geo: FrameGeometry, plan: ExtractPlan,
              settings: ExtractSettings) -> FrameCuts:
    """Every patch frame i (position in the sortie) gives: foothold views that pass the
    occlusion test, and the plan's label-file positives and negatives."""
    raw = (frame.rgb, frame.depth, geo.points, geo.normals)
    sel, status, footholds = _foothold_samples(i, frame, raw, plan, settings.rules)
    neg_source = "gt" if settings.negatives == "gt" else "labels"
    return FrameCuts(
        views=sel, status=status, footholds=footholds,
        label_positives=_planned_samples(i, frame, raw, plan.label_positives.get(i, []),
                                         "labels", negative=False),
        negatives=_planned_samples(i, frame, raw, plan.negatives.get(i, []), neg_source,
                                   negative=True))


@dataclass(frozen=True, eq=False)
class Cuts:
    """What ``cut_sortie`` cut from the whole sortie.

    Attributes:
        status: (P,) int8 per planned view: a ``visibility`` code, or -1 (out of view).
        positives: foothold samples the view cap kept (by foothold, then rank), then the
            label-file positives (in frame order).
        negatives: negative samples in frame order.
        dropped_by_cap: visible views the view cap dropped.
    """

    status: np.ndarray
    positives: list[PatchSample]
    negatives: list[PatchSample]
    dropped_by_cap: int


def _load_frame(sortie: Sortie, window: int, i: int) -> tuple[int, Frame, FrameGeometry]:
    """Frame i, its depth's speckles filled (``speckles_filled``: a rain drop is no
    surface, and the model's ``Preprocessing`` fills them alike), and its
    ``frame_geometry`` (gravity-aligned points and FALS normals)."""
    frame = sortie.frame(i)
    frame = replace(frame, depth=speckles_filled(frame.depth))
    return i, frame, frame_geometry(frame.depth, sortie.K, frame.T_world_camera[:3, :3],
                                    window)


def _frames_with_geometry(sortie: Sortie, frames: list[int], window: int
                          ) -> Iterator[tuple[int, Frame, FrameGeometry]]:
    """Yield (i, frame, frame_geometry) for the given frame positions, in order.

    Frames are read and their geometry computed on worker threads a few frames ahead (PNG
    decoding, OpenCV and the numba FALS kernels release the GIL); results come back in
    order, so the output does not depend on the thread timing.
    """
    load = functools.partial(_load_frame, sortie, window)
    workers = max(1, min(_WORKERS, current_threads()))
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


def cut_sortie(sortie: Sortie, plan: ExtractPlan, settings: ExtractSettings,
               progress: bool = False) -> Cuts:
    """Read each planned frame once (one ``frame_geometry``) and cut every patch it gives;
    at most ``max_views`` foothold views are kept per foothold as the frames go by."""
    view_cap = ViewCap(settings.max_views)
    status = np.full(len(plan.views), -1, dtype=np.int8)  # -1: out of view
    label_pos: list[PatchSample] = []
    negatives: list[PatchSample] = []
    n_dropped = 0
    frames = _frames_with_geometry(sortie, plan.frames, settings.window)
    for i, frame, geo in tqdm(frames, total=len(plan.frames), desc="extract", unit="frame",
                              disable=None if progress else True):
        cuts = cut_frame(i, frame, geo, plan, settings)
        status[cuts.views] = cuts.status
        for s in cuts.footholds:
            _kept, dropped = view_cap.offer(s.foothold, s.rank, s)
            n_dropped += dropped is not None
        label_pos += cuts.label_positives
        negatives += cuts.negatives
    positives = [s for s in view_cap.kept() if isinstance(s, PatchSample)] + label_pos
    return Cuts(status=status, positives=positives, negatives=negatives,
                dropped_by_cap=n_dropped)


# --------------------------------------------------------------------------------------------
# Select and write
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Selection:
    """The samples written: positives in (frame, source, foothold, v, u) order, negatives
    in (frame, v, u) order."""

    positives: list[PatchSample]
    negatives: list[PatchSample]


def _band_matched(cuts: Cuts, edges: np.ndarray, limit: int | None) -> Selection:
    """As many positives as negatives in every depth band (``matched_counts``); positives
    by their random selection keys, negatives by plan order."""
    k = len(edges) - 1
    pos_band = band_index(np.array([s.z_measured for s in cuts.positives], dtype=np.float64),
                          edges, clip=True)
    neg_band = band_index(np.array([s.z_measured for s in cuts.negatives], dtype=np.float64),
                          edges, clip=True)
    keep = matched_counts(np.bincount(pos_band[pos_band >= 0], minlength=k),
                          np.bincount(neg_band[neg_band >= 0], minlength=k), limit)
    positives: list[PatchSample] = []
    negatives: list[PatchSample] = []
    for b in range(k):
        positives += sorted((s for s, sb in zip(cuts.positives, pos_band, strict=True)
                             if sb == b), key=lambda s: s.pick)[: keep[b]]
        negatives += sorted((s for s, sb in zip(cuts.negatives, neg_band, strict=True)
                             if sb == b), key=lambda s: s.rank)[: keep[b]]
    positives.sort(key=lambda s: (s.frame, s.source, s.foothold, s.v, s.u))
    negatives.sort(key=lambda s: (s.frame, s.v, s.u))
    return Selection(positives=positives, negatives=negatives)


def select_samples(cuts: Cuts, settings: ExtractSettings, bands: DepthBands | None = None
                   ) -> Selection:
    """Balance and cap: as many positives as negatives (when there are negatives), each at
    most ``limit``; positives by their random selection keys, negatives by plan order.
    With depth ``bands`` (``ExtractPlan.bands``) the balance holds in every band."""
    if bands is not None:
        return _band_matched(cuts, bands.edges, settings.limit)
    positives = cuts.positives
    with_negatives = settings.negatives is not None
    n_keep = min(len(positives), len(cuts.negatives)) if with_negatives else len(positives)
    if settings.limit is not None:
        n_keep = min(n_keep, settings.limit)
    positives = sorted(positives, key=lambda s: s.pick)[:n_keep]
    positives.sort(key=lambda s: (s.frame, s.source, s.foothold, s.v, s.u))
    negs = sorted(cuts.negatives, key=lambda s: s.rank)[:n_keep] if with_negatives else []
    negs.sort(key=lambda s: (s.frame, s.v, s.u))
    return Selection(positives=positives, negatives=negs)


def _patchset(samples: list[PatchSample]) -> PatchSet:
    return PatchSet(rgb=np.stack([s.rgb for s in samples]),
                    depth=np.stack([s.depth for s in samples]),
                    points=np.stack([s.points for s in samples]),
                    normals=np.stack([s.normals for s in samples]),
                    names=tuple(f"{s.frame}_{s.u}_{s.v}" for s in samples))


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.6g}"


def write_extract(out: Path, sortie: Sortie, selection: Selection, summary: dict[str, Any]
                  ) -> None:
    """Write the selection atomically: pos/, neg/ (ANNA layout), patches.csv, summary.json."""
    with atomic_dir(out) as tmp:
        rows = []
        for cls, samples in (("pos", selection.positives), ("neg", selection.negatives)):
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


def read_sample_hazards(out: str | Path, cls: str = "neg") -> np.ndarray:
    """Hazard class of each ``cls`` ("pos" or "neg") sample of an extract output, in the
    order ``load_anna(out, [cls])`` loads them (by name), from its ``patches.csv``.

    Returns (N,) int64 ``Hazard`` values, ``UNKNOWN_HAZARD`` (-1) where the sortie had no
    hazard image. Raises InputError naming the file when it is missing or not an extract's.
    """
    path = Path(out) / "patches.csv"
    check_regular(path, "patches.csv")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames != _CSV_COLUMNS:
                raise InputError(f"not an extract's patches.csv (columns {reader.fieldnames})",
                                 path)
            rows = sorted((r["sample"], int(r["hazard"]) if r["hazard"] else UNKNOWN_HAZARD)
                          for r in reader if r["class"] == cls)
    except (OSError, UnicodeDecodeError, ValueError, TypeError, csv.Error) as e:
        raise InputError(f"cannot read the samples' hazard classes: {e}", path) from None
    return np.array([h for _, h in rows], dtype=np.int64)


# --------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------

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


def _hazard_name(c: int | None) -> str:
    if c is None:
        return "unknown (no hazard image)"
    if c == UNKNOWN_HAZARD:
        return "untraversable"
    return HAZARD_NAMES.get(c, f"class {c}")


def _views_summary(views: Views, cuts: Cuts, selection: Selection) -> dict[str, int]:
    """How many views were out of view, without depth, occluded, visible, dropped, written."""
    status = cuts.status
    kept_views = sum(1 for s in selection.positives if s.source == "foothold")
    visible = int((status == VISIBLE).sum())
    return {
        "in_horizon": len(views),
        "out_of_view": int((~views.in_view).sum()),
        "no_depth": int((status == NO_DEPTH).sum()),
        "occluded": int((status == OCCLUDED).sum()),
        "visible": visible,
        "dropped_by_cap": int(cuts.dropped_by_cap),
        "dropped_by_balance_or_limit": visible - int(cuts.dropped_by_cap) - kept_views,
        "written": kept_views,
    }


def _per_frame(sortie: Sortie, views: Views, status: np.ndarray, selection: Selection
               ) -> list[dict[str, int]]:
    """Per frame: samples written and its views' occlusion codes."""
    fr_status: list[Counter[int]] = [Counter() for _ in range(len(sortie))]
    for k, st in zip(views.frame.tolist(), status.tolist(), strict=True):
        fr_status[k][st] += 1
    pos_count = Counter(s.frame for s in selection.positives)
    neg_count = Counter(s.frame for s in selection.negatives)
    per_frame = []
    for i in range(len(sortie)):
        c = fr_status[i]
        per_frame.append({"frame": int(sortie.indices[i]), "pos": pos_count[i],
                          "neg": neg_count[i], "visible": c[VISIBLE], "occluded": c[OCCLUDED],
                          "no_depth": c[NO_DEPTH], "out_of_view": c[-1]})
    return per_frame


def _ground_truth(selection: Selection) -> dict[str, Any]:
    """Share of positive centres on traversable and negative ones on untraversable pixels."""
    gt: dict[str, Any] = {}
    pos_lab = [s.gt_label for s in selection.positives if s.gt_label is not None]
    neg_lab = [s.gt_label for s in selection.negatives if s.gt_label is not None]
    if pos_lab:
        gt["pos_checked"] = len(pos_lab)
        gt["pos_on_traversable"] = sum(x == LABEL_TRAVERSABLE for x in pos_lab) / len(pos_lab)
    if neg_lab:
        gt["neg_checked"] = len(neg_lab)
        gt["neg_on_untraversable"] = (sum(x == LABEL_UNTRAVERSABLE for x in neg_lab)
                                      / len(neg_lab))
    return gt


def _depth_summary(plan: ExtractPlan, cuts: Cuts, selection: Selection, limit: int | None
                   ) -> tuple[dict[str, Any], list[str]]:
    """Centre depths of what was written (both classes) and, when matched, per band; and
    the warnings they call for (``depth_warnings``: matching is judged against the
    positives ``limit`` would have kept anyway)."""
    pos = depth_stats([s.z_measured for s in selection.positives])
    neg = depth_stats([s.z_measured for s in selection.negatives])
    out: dict[str, Any] = {"pos": pos, "neg": neg, "matched": plan.bands is not None}
    matchable = 0
    if plan.bands is not None and plan.band_candidates is not None:
        edges = plan.bands.edges
        k = len(edges) - 1

        def per_band(samples: list[PatchSample]) -> list[int]:
            z = np.array([s.z_measured for s in samples], dtype=np.float64)
            b = band_index(z, edges, clip=True)
            return np.bincount(b[b >= 0], minlength=k).tolist()

        matchable = len(cuts.positives) if limit is None else min(limit, len(cuts.positives))
        out["bands"] = {"edges_m": [float(e) for e in edges],
                        "positives_cut": per_band(cuts.positives),
                        "negative_candidates": plan.band_candidates.tolist(),
                        "negatives_planned": np.asarray(plan.bands.quotas).tolist(),
                        "negatives_cut": per_band(cuts.negatives),
                        "written_per_class": per_band(selection.positives)}
    warnings = (depth_warnings(pos, neg, plan.bands is not None, len(selection.positives),
                               matchable) if selection.negatives else [])
    return out, warnings


def extract_summary(sortie: Sortie, plan: ExtractPlan, cuts: Cuts, selection: Selection,
                    settings: ExtractSettings) -> dict[str, Any]:
    """The summary.json of an extract (see ``extract_sortie``)."""
    views, status = plan.views, cuts.status
    positives, negs = selection.positives, selection.negatives
    seen = np.zeros(len(sortie.footholds), dtype=bool)
    seen[views.foothold[status == VISIBLE]] = True
    written = {s.foothold for s in positives if s.source == "foothold"}
    counts = {
        "pos": len(positives),
        "neg": len(negs),
        "pos_by_source": dict(sorted(Counter(s.source for s in positives).items())),
        "neg_by_hazard": dict(sorted(Counter(_hazard_name(s.hazard) for s in negs).items())),
    }
    labels = plan.labels
    depth, warnings = _depth_summary(plan, cuts, selection, settings.limit)
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "sortie": str(sortie.root),
        "frames": len(sortie),
        "size": [sortie.width, sortie.height],
        "options": {"negatives": settings.negatives, "limit": settings.limit,
                    "window": settings.window, "fill_speckles": True, "seed": settings.seed,
                    "depth_bands": settings.depth_bands, "rules": settings.rules.as_dict()},
        "counts": counts,
        "footholds": {"total": len(sortie.footholds), "seen": int(seen.sum()),
                      "written": len(written)},
        "views": _views_summary(views, cuts, selection),
        "negative_candidates": int(plan.negative_candidates),
        "label_file": None if labels is None else {
            "entries": len(labels.rows), "duplicates_dropped": labels.duplicates},
        "ground_truth": _ground_truth(selection),
        "centre_depth_m": depth,
        "warnings": warnings,
        "per_frame": _per_frame(sortie, views, status, selection),
        "files": {"pos": "pos" if positives else None, "neg": "neg" if negs else None,
                  "patches": "patches.csv"},
    }


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------

def _check_out(out: Path, sortie_path: Path) -> None:
    """Refuse to replace anything but an earlier extract output (atomic_dir replaces whole)."""
    check_replaceable(out, "summary.json", FORMAT_NAME, "an extract output", source=sortie_path)


def extract_sortie(sortie_path: str | Path, out: str | Path,
                   settings: ExtractSettings = ExtractSettings(), *, progress: bool = True
                   ) -> dict[str, Any]:
    """Extract 32x32 positive (and negative) patches of a sortie into an ANNA-layout folder.

    Steps: (1) per frame, one ``frame_geometry`` (gravity-aligned points and FALS normals,
    with the sortie's K and ``R_oc = T_world_camera[:3, :3]``); (2) every foothold projected
    into the frames taken up to ``settings.horizon_m`` of travel before its touchdown, kept
    if in front of the camera (z > 0.3 m), with the patch inside the image and visible by
    the occlusion test (``anomalynav.pipeline.footholds``), at most ``max_views`` views per
    foothold; (3) those patches (raw rgb, depth, points, normals; centre at the rounded
    projected pixel) written to ``out/pos/``; (4) negatives to ``out/neg/``. Positives and
    negatives are then balanced (the larger side subsampled to the smaller, seeded) and each
    capped at ``limit``; ``"gt"`` negatives are depth-matched by default (the balance
    holds per depth band, ``ExtractSettings.depth_bands``).

    Args:
        sortie_path: a sortie folder (``read_sortie``).
        out: the output folder, written atomically; an existing one is replaced only if it
            is an earlier extract output (has its summary.json).
        settings: what to extract (``ExtractSettings``).
        progress: show tqdm progress bars (on a terminal).
    Returns:
        The summary also written to ``out/summary.json``: ``counts`` (pos, neg, positives by
        source, negatives by hazard class), ``views`` (foothold views in the horizon and how
        many were out of view / without depth / occluded / visible / dropped by the cap /
        written), ``footholds``, ``ground_truth`` (share of positive centres on pixels
        labelled traversable, of negative centres on untraversable ones; when the sortie has
        label images), ``label_file`` (distinct entries, duplicates dropped; None without
        one), ``centre_depth_m`` (quantiles of both classes' centre depths and, when
        matched, counts per depth band), ``warnings`` (e.g. negatives far from the
        positives' depths), ``per_frame`` and the options used. ``out/patches.csv`` lists every
        sample's centre (frame number, u, v), source, foothold index, ground-truth label and
        hazard class at the centre, projected and measured depth.
    Raises:
        InputError: a bad sortie, label file or output folder; or nothing to extract (no
            foothold gives a positive: the message says why, from the view counts).
    """
    sortie_path, out = Path(sortie_path), Path(out)
    sortie = read_sortie(sortie_path)
    _check_out(out, sortie_path)
    plan = plan_extract(sortie, settings, progress)
    cuts = cut_sortie(sortie, plan, settings, progress)
    if not cuts.positives:
        raise InputError(_why_no_positives(sortie, plan.views, cuts.status,
                                           settings.horizon_m), sortie.root)
    selection = select_samples(cuts, settings, plan.bands)
    if plan.bands is not None and not selection.positives:
        edges = plan.bands.edges
        raise InputError(f"no pixel labelled untraversable lies at the footholds' depths "
                         f"({edges[0]:.2f}-{edges[-1]:.2f} m), so no negative can be depth-"
                         "matched; --depth-bands 0 extracts negatives at any depth",
                         sortie.root)
    summary = extract_summary(sortie, plan, cuts, selection, settings)
    write_extract(out, sortie, selection, summary)
    return summary
