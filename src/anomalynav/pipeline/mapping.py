"""From dense score maps to a 2D traversability grid: projection, fusion, map files.

Pipeline (``build_map``): every frame is scored densely (``anomalynav.pipeline.infer``); each pixel
with a finite score and a depth in ``[min_range_m, max_range_m]`` is back-projected with
the sortie's K and the frame's ``T_world_camera`` into the world frame (z up); its (x, y)
falls into a square cell of side ``resolution``; the score becomes a probability of being
traversable (``ScoreRamp``); the pixels of one frame in one cell are averaged in log-odds,
and the cell's log-odds are updated once per frame with a weight < 1 and clamped
(``FusionParams``). Cells no frame saw stay unknown (NaN probability, count 0).

Grid convention (``TraversabilityMap``): ``prob[j, i]`` covers world
``x in [origin[0] + i res, origin[0] + (i + 1) res)``, ``y in [origin[1] + j res, ...)``:
row 0 is the smallest y (as nav_msgs/OccupancyGrid and ``WorldTruth``); ``origin`` is the
lower-left corner of cell (0, 0). Images for people and for nav2 are flipped (top row =
largest y).

Files (``save_map`` / ``load_map``)::

    map.png        for people: P(traversable) colour map (red = anomalous, green =
                   traversable), unknown grey, axes in metres
    prob.npy       (H, W) float32 P(traversable), NaN = unknown      (lossless)
    count.npy      (H, W) int32 frames that observed each cell      (lossless)
    map.json       resolution, origin, shape, frame id, conventions, how it was made
    nav2.yaml      ROS map_server / nav2 map, mode trinary: free (254) = P >= free_p,
    nav2.pgm         occupied (0) = P < occupied_p, unknown (205) otherwise / unseen;
                     free_thresh 0.196 so that 205 reloads as unknown (FACTS.md §6)
    nav2_cost.yaml ROS map_server / nav2 map, mode raw: cell value round(100 (1 - P))
    nav2_cost.pgm    (0 = surely traversable .. 100 = surely anomalous), 255 = unknown
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anomalynav.atomic import atomic_dir, check_replaceable
from anomalynav.camera import ray_axes
from anomalynav.data.sortie import Sortie, read_sortie
from anomalynav.errors import InputError, naming
from anomalynav.jsonfile import finite_number, read_json_object
from anomalynav.ros.nav2 import OccupancyGrid, write_nav2_map

if TYPE_CHECKING:
    from anomalynav.data.sortie import WorldTruth
    from anomalynav.models.detector import Detector
    from anomalynav.pipeline.planning import PlannedPath

__all__ = ["FORMAT_NAME", "MAX_CELLS", "FusionParams", "ScoreRamp", "TraversabilityMap",
           "build_map", "check_map_out", "fuse_observations", "load_array", "load_map",
           "map_figure", "save_map"]

FORMAT_NAME = "anomalynav.map"
FORMAT_VERSION = 1
#: Most cells a map may have (e.g. 500 x 500 m at 0.1 m): 16 bytes each while fusing, 32 in
#: its figure; a finer resolution over a larger area is refused rather than run out of memory.
MAX_CELLS = 25_000_000
#: ln(19): the logit of 0.95.
_LOGIT_95 = math.log(19.0)


# --------------------------------------------------------------------------------------------
# Scores -> probabilities
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScoreRamp:
    """Logistic ramp from anomaly score s to P(traversable) = 1 / (1 + exp((s - t) / scale)).

    Centred at the model's threshold t (a high quantile of held-out *positive* scores, so
    P = 0.5 exactly where the detector's decision flips) with ``scale`` set from the
    held-out positives' spread: ``scale = (q95 - q50) / ln 19``, so that the median held-out
    traversable patch gets P = 0.95 when t is their 95 % quantile, and a score as far above
    t as the median is below it gets P = 0.05. Scores have no natural unit (MSE, squared
    distance, negative log-density), so only a spread measured on the model's own positives
    makes the ramp comparable across methods. It is "calibrated-ish": right for positives by
    construction, while the anomalous side has no labelled data to fit.
    """

    threshold: float
    scale: float
    source: str = "given"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold) and math.isfinite(self.scale) and self.scale > 0):
            raise InputError(f"bad score ramp: threshold {self.threshold}, scale {self.scale} "
                             "(need finite values and scale > 0)")

    @classmethod
    def from_detector(cls, det: Detector, *, threshold: float | None = None,
                      scale: float | None = None, fallback_scores: np.ndarray | None = None
                      ) -> ScoreRamp:
        """Ramp of a fitted detector; ``threshold`` / ``scale`` override the model's values.

        Uses the held-out score quantiles of ``det.threshold_info_["score_quantiles"]``
        (recorded by ``Detector.fit``). For models saved without them, the spread is
        estimated from ``fallback_scores`` (e.g. a first frame's pixel scores: threshold
        minus the median of the scores below it); without those, ``scale`` is required.
        """
        t = float(det.threshold_ if threshold is None else threshold)
        if scale is not None:
            return cls(t, float(scale), "given")
        q = det.threshold_info_.get("score_quantiles") or {}
        if "q95" in q and "q50" in q:
            spread, source = float(q["q95"]) - float(q["q50"]), \
                "held-out positives: (q95 - q50) / ln 19"
        elif fallback_scores is not None:
            s = np.asarray(fallback_scores, dtype=np.float64)
            below = s[np.isfinite(s) & (s <= t)]
            if below.size == 0:
                raise InputError("cannot set the probability ramp: no score below the "
                                 "threshold; give the ramp scale explicitly")
            spread, source = t - float(np.median(below)), \
                "model without held-out quantiles: (threshold - median score below it) / ln 19"
        else:
            raise InputError("the model does not record held-out score quantiles (saved by an "
                             "older anomalynav): give the ramp scale explicitly")
        if not spread > 0:
            spread = max(abs(t) * 1e-3, 1e-6)
        return cls(t, spread / _LOGIT_95, source)

    def prob(self, scores: np.ndarray) -> np.ndarray:
        """P(traversable) per score, float32, NaN stays NaN."""
        z = (np.asarray(scores, dtype=np.float64) - self.threshold) / self.scale
        with np.errstate(over="ignore", invalid="ignore"):
            return (1.0 / (1.0 + np.exp(np.clip(z, -50, 50)))).astype(np.float32)

    def logit(self, scores: np.ndarray) -> np.ndarray:
        """log(P / (1 - P)) = (t - s) / scale, float32."""
        return ((self.threshold - np.asarray(scores, dtype=np.float64)) / self.scale
                ).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Fusion
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FusionParams:
    """Log-odds fusion of per-frame observations into cells (FACTS.md §6).

    Per frame and cell: ``l_obs`` = mean log-odds of the frame's pixels in the cell (only
    if there are at least ``min_pixels``), clipped to +-``max_obs_logit``; then
    ``L = clamp(L + weight * l_obs, clamp_min, clamp_max)`` from a prior L = 0 (P = 0.5).

    - ``weight`` < 1: consecutive frames see the same terrain with correlated errors (the
      same patch, the same lighting), so they are not independent evidence.
    - Clamping keeps cells able to change (a puddle noticed late, a moved object) and
      bounds over-confidence; it is asymmetric for safety, mirroring OctoMap's
      occupancy clamp [-2, 3.5] (anomalous plays "occupied"): traversable saturates at
      P = 0.88, anomalous at P = 0.03, so one confident anomalous frame (weight x
      max_obs_logit = 2) can pull a saturated traversable cell down to P = 0.5.
    - ``max_range_m``: pixels farther away are dropped. A detector trained on foothold
      patches has only seen terrain at the distances its footholds were viewed from
      (``build_map`` uses the 99th percentile of its training patches' centre depth,
      recorded in the model, ~3 m for the simulated base sorties); farther patches cover
      more ground per pixel than any training patch and score as anomalies (measured on
      the sun site sortie, pixel AUROC 0.99 at 1.5-2.5 m, 0.97 at 2.5-3.5 m, 0.89 at
      3.5-4.5 m, 0.71 at 4.5-6 m). ``min_range_m`` drops the robot's own legs.
    """

    weight: float = 0.5
    clamp_min: float = -3.5
    clamp_max: float = 2.0
    max_obs_logit: float = 4.0
    min_pixels: int = 3
    min_range_m: float = 0.3
    max_range_m: float = 4.0
    pixel_step: int = 1

    def __post_init__(self) -> None:
        if not 0 < self.weight <= 1:
            raise InputError(f"fusion weight must be in (0, 1], got {self.weight}")
        if not self.clamp_min < 0 < self.clamp_max:
            raise InputError("fusion clamp must satisfy clamp_min < 0 < clamp_max")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise InputError("need 0 <= min_range_m < max_range_m")
        if self.min_pixels < 1 or self.pixel_step < 1 or not self.max_obs_logit > 0:
            raise InputError("min_pixels and pixel_step must be >= 1, max_obs_logit > 0")


@dataclass(frozen=True, eq=False)
class TraversabilityMap:
    """A fused 2D traversability grid in the world (odometry) frame.

    Attributes:
        prob: (H, W) float32 P(traversable) per cell, NaN = unknown (never observed).
        count: (H, W) int32 number of frames that observed each cell.
        resolution: cell side, metres.
        origin: (2,) float64 world (x, y) of the lower-left corner of cell (0, 0); row j,
            column i covers ``x in [ox + i res, ox + (i+1) res)``, ``y in [oy + j res, ...)``
            (row 0 = smallest y).
        frame_id: name of the world frame.
        meta: how the map was made (model, ramp, fusion parameters, sortie).
    """

    prob: np.ndarray
    count: np.ndarray
    resolution: float
    origin: np.ndarray
    frame_id: str = "odom"
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns)."""
        return self.prob.shape  # type: ignore[return-value]

    @property
    def known(self) -> np.ndarray:
        """(H, W) bool: observed at least once."""
        return self.count > 0

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) in metres (matplotlib ``imshow`` order with origin lower)."""
        h, w = self.shape
        x0, y0 = float(self.origin[0]), float(self.origin[1])
        return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 2) world points -> rows (N,), columns (N,) and an inside-the-map mask (N,).

        Points outside (also NaN or 1e308 ones) get a row or column just outside: -1 or H / W.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        h, w = self.shape
        with np.errstate(over="ignore", invalid="ignore"):
            f = np.floor((xy - self.origin[:2]) / self.resolution)
        f = np.clip(np.nan_to_num(f, nan=-1.0), -1, [w, h]).astype(np.int64)
        i, j = f[:, 0], f[:, 1]
        inside = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        return j, i, inside

    def centre_of(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World (x, y) of cell centres: (N, 2) float64."""
        rows, cols = np.asarray(rows, dtype=np.float64), np.asarray(cols, dtype=np.float64)
        return np.stack([self.origin[0] + (cols + 0.5) * self.resolution,
                         self.origin[1] + (rows + 0.5) * self.resolution], axis=-1)

    def occupancy(self, free_p: float = 0.5, occupied_p: float = 0.5) -> np.ndarray:
        """(H, W) int8 trinary occupancy: 0 free (P >= free_p), 100 occupied
        (P < occupied_p), -1 unknown (unseen, or between the two thresholds)."""
        if not 0 < occupied_p <= free_p <= 1:
            raise InputError("need 0 < occupied_p <= free_p <= 1")
        p = self.prob
        known = self.known & np.isfinite(p)
        out = np.full(self.shape, -1, dtype=np.int8)
        out[known & (p >= free_p)] = 0
        out[known & (p < occupied_p)] = 100
        return out

    def cost_percent(self) -> np.ndarray:
        """(H, W) int8 round(100 (1 - P)) in 0..100, -1 unknown (nav_msgs/OccupancyGrid)."""
        known = self.known & np.isfinite(self.prob)
        out = np.full(self.shape, -1, dtype=np.int8)
        out[known] = np.clip(np.rint(100.0 * (1.0 - self.prob[known])), 0, 100).astype(np.int8)
        return out


def _project(depth: np.ndarray, logit: np.ndarray, T_world_camera: np.ndarray, K: np.ndarray,
             params: FusionParams) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) (N, 2) float64 and log-odds (N,) of a frame's usable pixels."""
    s = params.pixel_step
    d = np.asarray(depth, dtype=np.float64)[::s, ::s]
    lg = np.asarray(logit)[::s, ::s]
    ok = (np.isfinite(lg) & np.isfinite(d) & (d >= params.min_range_m)
          & (d <= params.max_range_m))
    rows, cols = np.nonzero(ok)
    x_ax, y_ax = ray_axes(K, *np.shape(depth))
    z = d[rows, cols]
    p_cam = np.stack([x_ax[cols * s] * z, y_ax[rows * s] * z, z], axis=1)
    T = np.asarray(T_world_camera, dtype=np.float64)
    xy = p_cam @ T[:2, :3].T + T[:2, 3]
    return xy, lg[rows, cols].astype(np.float64)


def _check_cells(lo: np.ndarray, hi: np.ndarray, res: float, source: Path | None) -> None:
    """Refuse a grid from cell ``lo`` to ``hi`` (float, inclusive) of more than MAX_CELLS."""
    with np.errstate(over="ignore", invalid="ignore"):
        n = float(np.prod(hi - lo + 1))
    if not n <= MAX_CELLS:  # NaN and inf too
        raise InputError(f"at {res:g} m per cell the map would have {n:.3g} cells, more than "
                         f"the {MAX_CELLS:,} allowed: use a coarser resolution or smaller "
                         "bounds", source)


def _floor_cells(xy: np.ndarray, res: float, source: Path | None) -> np.ndarray:
    """(N, 2) float cells (column, row) of one frame's world points; they must be finite."""
    if not np.isfinite(xy).all():
        raise InputError("a frame gives non-finite world points (a pose or camera matrix "
                         "with NaN or infinity?)", source)
    with np.errstate(over="ignore"):  # a subnormal resolution: inf, refused by the caller
        return np.floor(xy / res)


def _int_cells(f: np.ndarray, res: float, source: Path | None) -> np.ndarray:
    """``_floor_cells`` output (non-empty) as int64, once its span and values are sane."""
    _check_cells(f.min(axis=0), f.max(axis=0), res, source)
    if np.abs(f).max() > 2.0**52:
        raise InputError(f"world points lie more than {2.0**52 * res:.3g} m from the origin "
                         "(a bad pose?)", source)
    return f.astype(np.int64)


def _frame_means(cell: np.ndarray, lg: np.ndarray, params: FusionParams
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Cells (M, 2) seen by at least ``min_pixels`` of a frame's pixels, and their clipped
    mean log-odds (M,)."""
    c0 = cell.min(axis=0)
    span = cell.max(axis=0) - c0 + 1
    key = (cell[:, 1] - c0[1]) * span[0] + (cell[:, 0] - c0[0])
    uniq, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    total = np.bincount(inv, weights=np.clip(lg, -params.max_obs_logit, params.max_obs_logit))
    keep = n >= params.min_pixels
    uniq, mean = uniq[keep], total[keep] / n[keep]
    return np.stack([uniq % span[0] + c0[0], uniq // span[0] + c0[1]], axis=1), mean


def _bounds_cells(bounds: Any, res: float, source: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """First and last cell (column, row), int64, of ``bounds`` (xmin, ymin, xmax, ymax)."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (4,) or not np.isfinite(b).all() or b[2] <= b[0] or b[3] <= b[1]:
        raise InputError(f"bounds must be (xmin, ymin, xmax, ymax), got {bounds!r}", source)
    with np.errstate(over="ignore"):
        first_last = np.stack([np.floor(b[:2] / res), np.ceil(b[2:] / res) - 1])
    lo, hi = _int_cells(first_last, res, source)
    return lo, hi


def fuse_observations(observations: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                      K: np.ndarray, *, resolution: float = 0.1,
                      params: FusionParams = FusionParams(),
                      bounds: tuple[float, float, float, float] | None = None,
                      frame_id: str = "odom", meta: dict[str, Any] | None = None,
                      source: str | Path | None = None) -> TraversabilityMap:
    """Fuse per-pixel log-odds of traversability of many frames into a grid.

    Args:
        observations: per frame ``(depth, logit, T_world_camera)``: (H, W) z-depth in
            metres (0 = invalid), (H, W) log-odds of P(traversable) per pixel (NaN =
            unknown, not projected), (4, 4) camera pose in the world frame.
        K: (3, 3) camera matrix.
        resolution: cell side in metres.
        params: fusion parameters (see ``FusionParams``).
        bounds: (xmin, ymin, xmax, ymax) of the map in metres; default: the extent of all
            projected pixels. Cell edges lie on multiples of ``resolution`` either way.
        frame_id, meta: stored in the map.
        source: the input (sortie folder) that errors name.
    Returns:
        The fused map.
    Raises:
        InputError: bad resolution or bounds, no pixel projected, non-finite world points,
            or a grid of more than ``MAX_CELLS`` cells.
    """
    src = None if source is None else Path(source)
    if not (isinstance(resolution, int | float) and math.isfinite(resolution)
            and resolution > 0):
        raise InputError(f"resolution must be a positive number of metres, got {resolution!r}",
                         src)
    res = float(resolution)
    per_frame: list[tuple[np.ndarray, np.ndarray]] = []
    lo = np.array([np.inf, np.inf])
    hi = np.array([-np.inf, -np.inf])
    if bounds is not None:
        cmin, cmax = _bounds_cells(bounds, res, src)
    for depth, logit, T in observations:
        xy, lg = _project(depth, logit, T, K, params)
        f = _floor_cells(xy, res, src)
        if bounds is not None:
            inside = ((f >= cmin) & (f <= cmax)).all(axis=1)
            f, lg = f[inside], lg[inside]
        if len(f) == 0:
            continue
        cells, mean = _frame_means(_int_cells(f, res, src), lg, params)
        per_frame.append((cells, mean))
        if len(cells):
            lo = np.minimum(lo, cells.min(axis=0))
            hi = np.maximum(hi, cells.max(axis=0))
            _check_cells(lo, hi, res, src)
    if bounds is not None:
        lo, hi = cmin.astype(np.float64), cmax.astype(np.float64)
    if not np.isfinite(lo).all():
        raise InputError("no pixel could be projected into the map (no depth in range, or "
                         "no finite scores)", src)
    lo_i, hi_i = lo.astype(np.int64), hi.astype(np.int64)
    w, h = (hi_i - lo_i + 1).tolist()
    L = np.zeros((h, w), dtype=np.float64)
    count = np.zeros((h, w), dtype=np.int32)
    for cells, mean in per_frame:
        c = cells - lo_i
        L[c[:, 1], c[:, 0]] = np.clip(L[c[:, 1], c[:, 0]] + params.weight * mean,
                                      params.clamp_min, params.clamp_max)
        count[c[:, 1], c[:, 0]] += 1
    prob = (1.0 / (1.0 + np.exp(-L))).astype(np.float32)
    prob[count == 0] = np.nan
    info = {"fusion": {"method": "log-odds, one weighted update per frame per cell, clamped",
                       **{k: getattr(params, k) for k in params.__dataclass_fields__}},
            "n_frames_fused": len(per_frame), **(meta or {})}
    return TraversabilityMap(prob=prob, count=count, resolution=res,
                             origin=lo_i.astype(np.float64) * res, frame_id=frame_id, meta=info)


def _about(path: Path | None) -> contextlib.AbstractContextManager[None]:
    """``errors.naming(path)``, or nothing when there is no path (a Detector object)."""
    return contextlib.nullcontext() if path is None else naming(path)


def _model_range(det: Detector) -> tuple[FusionParams, str]:
    """Default fusion parameters, with the range the model was trained at if it records it."""
    depth_q = (getattr(det, "train_summary_", None) or {}).get("centre_depth_m") or {}
    if "q99" not in depth_q:
        return FusionParams(), "default (model records no depths)"
    return (FusionParams(max_range_m=max(round(float(depth_q["q99"]), 2),
                                         FusionParams.min_range_m + 0.1)),
            "99th percentile of the training patches' centre depth")


def build_map(run_dir_or_detector: str | Path | Detector, sortie_path: str | Path | Sortie, *,
              resolution: float = 0.1, every: int = 1, threshold: float | None = None,
              scale: float | None = None, params: FusionParams | None = None,
              bounds: tuple[float, float, float, float] | None = None,
              frame_id: str | None = None, progress: bool = True) -> TraversabilityMap:
    """Score a sortie densely and fuse it into a traversability grid (``anomalynav map``).

    Args:
        run_dir_or_detector: a model folder or a fitted Detector.
        sortie_path: the sortie folder (or an open Sortie).
        resolution: cell side in metres (default 0.1).
        every: use every n-th frame.
        threshold, scale: override the probability ramp (``ScoreRamp.from_detector``).
        params: fusion parameters (``FusionParams``); default ``FusionParams()`` with
            ``max_range_m`` = the 99th percentile of the model's training patches' centre
            depth (recorded by ``Detector.fit``; 4 m for models without it).
        bounds: (xmin, ymin, xmax, ymax) in metres; default: what the frames saw.
        frame_id: the world frame's name (written to map.json and used by nav2 users);
            default the sortie's odometry frame (ingested logs record it), else "odom".
        progress: tqdm bar.
    Returns:
        The fused ``TraversabilityMap``; ``meta`` records the model, ramp and fusion.
    """
    from anomalynav.pipeline.infer import _detector, infer_frames

    run = Path(run_dir_or_detector) if isinstance(run_dir_or_detector, str | Path) else None
    det = _detector(run_dir_or_detector)
    sortie = sortie_path if isinstance(sortie_path, Sortie) else read_sortie(sortie_path)
    frame_id = frame_id or str(sortie.meta.get("odom_frame") or "odom")
    range_source = "given"
    if params is None:
        with _about(run):
            params, range_source = _model_range(det)
    has_quantiles = "q95" in (det.threshold_info_.get("score_quantiles") or {})
    ramps: list[ScoreRamp] = []
    if scale is not None or has_quantiles:
        with _about(run):
            ramps.append(ScoreRamp.from_detector(det, threshold=threshold, scale=scale))

    def observations() -> Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        with naming(sortie.root):
            frames = infer_frames(det, sortie, every=every, progress=progress)
            for _, frame, scores in frames:
                if not ramps:  # older model: spread from the first frame's scores
                    with _about(run):
                        ramps.append(ScoreRamp.from_detector(det, threshold=threshold,
                                                             fallback_scores=scores))
                yield frame.depth, ramps[0].logit(scores), frame.T_world_camera

    meta: dict[str, Any] = {
        "model": {"method": det.method_.name, "modalities": str(det.modalities_),
                  "run": (None if not isinstance(run_dir_or_detector, str | Path)
                          else str(run_dir_or_detector))},
        "sortie": str(sortie.root), "every": every, "max_range_source": range_source}
    tmap = fuse_observations(observations(), sortie.K, resolution=resolution, params=params,
                             bounds=bounds, frame_id=frame_id, meta=meta, source=sortie.root)
    ramp = ramps[0]
    tmap.meta["ramp"] = {"threshold": ramp.threshold, "scale": ramp.scale,
                         "source": ramp.source,
                         "formula": "P = 1 / (1 + exp((score - threshold) / scale))"}
    return tmap


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def check_map_out(out: str | Path, sortie: str | Path | None = None) -> None:
    """Refuse an output folder that is not absent, empty or an earlier map folder, or that
    is, lies in or holds the ``sortie`` the map is made from."""
    check_replaceable(out, "map.json", FORMAT_NAME, "a map folder", source=sortie)


def save_map(tmap: TraversabilityMap, out_dir: str | Path, *, free_p: float = 0.5,
             occupied_p: float = 0.5) -> Path:
    """Write a map folder (see the module docstring for the files); returns ``out_dir``.

    Written atomically: the folder appears complete or not at all; an existing folder is
    replaced only if it is an earlier map folder, and never the sortie of ``tmap.meta``.

    Args:
        tmap: the map.
        out_dir: the folder.
        free_p, occupied_p: P(traversable) thresholds of the trinary nav2 map: free if
            P >= free_p, occupied (lethal) if P < occupied_p, unknown in between.
    """
    out = Path(out_dir)
    sortie = tmap.meta.get("sortie")
    check_map_out(out, sortie if isinstance(sortie, str) else None)
    trinary = tmap.occupancy(free_p, occupied_p)
    with atomic_dir(out) as tmp:
        np.save(tmp / "prob.npy", np.ascontiguousarray(tmap.prob, dtype=np.float32),
                allow_pickle=False)
        np.save(tmp / "count.npy", np.ascontiguousarray(tmap.count, dtype=np.int32),
                allow_pickle=False)
        origin = [float(tmap.origin[0]), float(tmap.origin[1])]
        write_nav2_map(tmp / "nav2.yaml", OccupancyGrid(trinary, tmap.resolution,
                                                        (*origin, 0.0)), mode="trinary")
        write_nav2_map(tmp / "nav2_cost.yaml", OccupancyGrid(tmap.cost_percent(),
                                                             tmap.resolution, (*origin, 0.0)),
                       mode="raw")
        (tmp / "map.png").write_bytes(map_figure(tmap))
        info = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                "resolution": tmap.resolution, "origin": origin,
                "shape": list(tmap.shape), "frame_id": tmap.frame_id,
                "grid": "prob[j, i] covers x in [origin_x + i*res, origin_x + (i+1)*res), "
                        "y in [origin_y + j*res, ...); row 0 = smallest y; origin = lower-left "
                        "corner of cell (0, 0)",
                "prob": "P(traversable), float32, NaN = unknown (never observed)",
                "count": "frames that observed the cell, int32",
                "nav2": {"trinary": {"yaml": "nav2.yaml", "free_p": free_p,
                                     "occupied_p": occupied_p},
                         "raw": {"yaml": "nav2_cost.yaml",
                                 "value": "round(100 * (1 - P)), 255 unknown"}},
                "known_cells": int(tmap.known.sum()), "meta": tmap.meta}
        (tmp / "map.json").write_text(json.dumps(info, indent=1, allow_nan=False,
                                                 default=_json_default) + "\n",
                                      encoding="utf-8")
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _read_map_json(path: Path) -> dict[str, Any]:
    """map.json checked for everything ``load_map`` uses; InputError naming it otherwise."""
    info = read_json_object(path, what="map description")
    if info.get("format") != FORMAT_NAME:
        raise InputError(f"not a map description (format is not {FORMAT_NAME!r})", path)
    if info.get("version") != FORMAT_VERSION:
        raise InputError(f"map format version {info.get('version')!r} is not the "
                         f"{FORMAT_VERSION} this anomalynav reads", path)
    if not finite_number(info.get("resolution"), "resolution", path) > 0:
        raise InputError(f"resolution must be > 0, got {info['resolution']!r}", path)
    origin = info.get("origin")
    if not isinstance(origin, list) or len(origin) != 2:
        raise InputError(f"origin must be [x, y], got {origin!r}", path)
    for v in origin:
        finite_number(v, "origin", path)
    shape = info.get("shape")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(type(v) is int and v >= 1 for v in shape)):
        raise InputError(f"shape must be [rows, columns] of positive integers, got {shape!r}",
                         path)
    if shape[0] * shape[1] > MAX_CELLS:
        raise InputError(f"shape {shape} has more than {MAX_CELLS:,} cells", path)
    frame_id = info.setdefault("frame_id", "odom")
    if not isinstance(frame_id, str) or not frame_id:
        raise InputError(f"frame_id must be a non-empty string, got {frame_id!r}", path)
    if not isinstance(info.setdefault("meta", {}), dict):
        raise InputError("meta must be a JSON object", path)
    return info


def load_array(path: str | Path, dtype: type[np.generic], shape: tuple[int, ...]
               ) -> np.ndarray:
    """A .npy of exactly ``dtype`` and ``shape`` (checked before its data is read, so a
    damaged header cannot ask for any amount of memory); InputError naming it otherwise."""
    path = Path(path)
    try:
        mapped = np.load(path, mmap_mode="r", allow_pickle=False)
        if mapped.shape != shape or mapped.dtype != dtype:
            raise InputError(f"expected {np.dtype(dtype).name} {shape}, found {mapped.dtype} "
                             f"{mapped.shape}", path)
        return np.array(mapped)
    except FileNotFoundError:
        raise InputError("missing", path) from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"unreadable or truncated array ({exc})", path) from None


def _check_values(prob: np.ndarray, count: np.ndarray, out: Path) -> None:
    """P(traversable) in [0, 1] or NaN (unknown), observation counts >= 0."""
    bad = ~(np.isnan(prob) | ((prob >= 0) & (prob <= 1)))
    if bad.any():
        raise InputError(f"P(traversable) must be in [0, 1] or NaN (unknown), found "
                         f"{float(prob[bad][0])!r}", out / "prob.npy")
    if (count < 0).any():
        raise InputError(f"observation counts must be >= 0, found {count.min()}",
                         out / "count.npy")


def load_map(out_dir: str | Path) -> TraversabilityMap:
    """Read a map folder written by ``save_map`` (prob.npy, count.npy, map.json).

    Everything is checked here, once: any damaged, truncated or inconsistent file is an
    InputError naming it, so the planner and the exporters can trust the map.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError("map folder does not exist" if not out.exists()
                         else "not a map folder (not a folder)", out)
    jpath = out / "map.json"
    if not jpath.is_file():
        hint = " (this is an infer output)" if (out / "infer.json").is_file() else ""
        raise InputError(f"not a map folder (no map.json){hint}", out)
    info = _read_map_json(jpath)
    shape = (info["shape"][0], info["shape"][1])
    prob = load_array(out / "prob.npy", np.float32, shape)
    count = load_array(out / "count.npy", np.int32, shape)
    _check_values(prob, count, out)
    return TraversabilityMap(prob=prob, count=count, resolution=float(info["resolution"]),
                             origin=np.asarray(info["origin"], dtype=np.float64),
                             frame_id=info["frame_id"], meta=dict(info["meta"]))


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

#: Colours of the hazard classes in figures (Hazard id -> RGB in [0, 1]).
HAZARD_COLOURS = {0: (0.93, 0.93, 0.90), 1: (0.35, 0.20, 0.15), 2: (0.55, 0.45, 0.35),
                  3: (0.80, 0.55, 0.20), 4: (0.75, 0.70, 0.25), 5: (0.15, 0.45, 0.15),
                  6: (0.35, 0.65, 0.25), 7: (0.20, 0.45, 0.85), 8: (0.45, 0.30, 0.10),
                  9: (0.95, 0.25, 0.05)}


def _prob_rgba(tmap: TraversabilityMap) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["RdYlGn"]
    p = np.nan_to_num(tmap.prob, nan=0.5)
    rgba = cmap(p)
    rgba[~tmap.known] = (0.6, 0.6, 0.6, 1.0)
    return rgba


def map_figure(tmap: TraversabilityMap, *, hazard_truth: WorldTruth | None = None,
               path: PlannedPath | None = None, truth_path: PlannedPath | None = None,
               title: str | None = None) -> bytes:
    """PNG bytes of the fused map (and the planned path), beside the ground-truth hazards.

    With ``hazard_truth``: two panels, the ground-truth hazard map (classes coloured,
    traversable light) and the fused P(traversable) map (unknown grey) with the
    ground-truth hazard outlines; the path (and ``truth_path``, the shortest safe path on
    the ground truth, dashed) on both. Without it: the fused map alone. Axes in metres,
    world frame (x right, y up).
    """
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    from anomalynav.data.sortie import HAZARD_NAMES

    panels = 2 if hazard_truth is not None else 1
    h, w = tmap.shape
    aspect = h / max(w, 1)
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, max(3.0, 4.6 * aspect) + 0.8),
                             dpi=110, squeeze=False)
    axes = axes[0]
    ext = tmap.extent
    if hazard_truth is not None:
        ax = axes[0]
        hz = hazard_truth.hazard
        rgb = np.ones((*hz.shape, 3))
        for cls, col in HAZARD_COLOURS.items():
            rgb[hz == cls] = col
        r = hazard_truth.resolution
        o = hazard_truth.origin
        t_ext = (o[0] - r / 2, o[0] + (hz.shape[1] - 0.5) * r,
                 o[1] - r / 2, o[1] + (hz.shape[0] - 0.5) * r)
        ax.imshow(rgb, origin="lower", extent=t_ext, interpolation="nearest")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_title("ground-truth hazards")
        present = sorted(set(np.unique(hz).tolist()) & set(HAZARD_COLOURS))
        ax.add_artist(ax.legend(handles=[Patch(color=HAZARD_COLOURS[c],
                                               label=HAZARD_NAMES[c]) for c in present],
                                fontsize=6, loc="upper right", framealpha=0.8))
    ax = axes[-1]
    ax.imshow(_prob_rgba(tmap), origin="lower", extent=ext, interpolation="nearest")
    sm = plt.cm.ScalarMappable(norm=Normalize(0, 1), cmap="RdYlGn")
    fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="P(traversable); grey unknown")
    if hazard_truth is not None:
        r, o = hazard_truth.resolution, hazard_truth.origin
        xs = o[0] + np.arange(hazard_truth.hazard.shape[1]) * r
        ys = o[1] + np.arange(hazard_truth.hazard.shape[0]) * r
        ax.contour(xs, ys, (hazard_truth.hazard != 0).astype(float), levels=[0.5],
                   colors="k", linewidths=0.4)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
    ax.set_title(title or f"fused traversability ({tmap.resolution:g} m cells)")
    for a in axes:
        for p, style, label in ((truth_path, "--", "shortest safe (truth)"),
                                (path, "-", "planned")):
            if p is None:
                continue
            a.plot(p.xy[:, 0], p.xy[:, 1], style, color="tab:blue" if style == "-" else "k",
                   linewidth=1.6 if style == "-" else 1.0, label=f"{label}: {p.length:.1f} m")
            a.plot(*p.xy[0], "o", color="tab:blue", markersize=4)
            a.plot(*p.xy[-1], "*", color="tab:blue", markersize=8)
        if path is not None or truth_path is not None:
            a.legend(fontsize=6, loc="lower left", framealpha=0.8)
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
        a.set_aspect("equal")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()

