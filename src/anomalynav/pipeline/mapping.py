"""From dense score maps to a 2D traversability grid: projection, fusion, the decision rule.

Pipeline (``build_map``): the score maps of a sortie's frames (an infer folder, or computed
in memory by ``anomalynav.pipeline.infer.score_maps``) are read; each pixel with a finite
score, more than ``border_px`` inside the frame's finite-score region and with a depth in
``[min_range_m, max_range_m]`` is back-projected with the sortie's K and the frame's
``T_world_camera`` into the world frame (z up); its (x, y) falls into a square cell of side
``resolution``; the score becomes a probability of being traversable (``ScoreRamp``, from
the model's record: no network is run here); the pixels of one frame in one cell are
averaged in log-odds, each weighted by its confidence (lower far away and at grazing
incidence), and the cell's log-odds are updated once per frame with a weight < 1 and
clamped (``FusionParams``). Cells no frame saw stay unknown (NaN probability, count 0).
The decision rule (``decision_rule``, in ``meta["decision"]``) makes each cell
untraversable, uncertain or traversable, its lower level calibrated on the frames' verdict
on the robot's own footholds; ``map_errors`` compares a map with a simulated world's truth.
The grid is a ``anomalynav.data.grid.TraversabilityMap``; its folder is written by
``save_map`` and read by ``anomalynav.data.artifacts.load_map``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from anomalynav.atomic import atomic_dir
from anomalynav.camera import ray_axes
from anomalynav.data.artifacts import (
    MAX_CELLS,
    ModelRecord,
    ScoreMaps,
    check_map_out,
    map_description,
    read_score_maps,
)
from anomalynav.data.depthclean import despeckled
from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.modalities import fals_normals
from anomalynav.data.nav2 import OccupancyGrid, write_nav2_map
from anomalynav.data.sortie import HAZARD_NAMES, Frame, Hazard, Sortie, WorldTruth
from anomalynav.errors import InputError, naming
from anomalynav.pipeline.elevation import HeightGrid, height_sums
from anomalynav.pipeline.experience import Experience, experience_cells, start_xy
from anomalynav.viz.calibration import calibration_figure
from anomalynav.viz.maps import map_figure

__all__ = ["FusionGrid", "FusionParams", "MapSettings", "ScoreRamp", "build_map",
           "decision_rule", "fuse_observations", "map_errors", "map_errors_line", "map_levels",
           "model_range", "pixel_confidence", "save_map", "usable_pixels"]

#: ln(19): the logit of 0.95.
_LOGIT_95 = math.log(19.0)
#: A frame whose cells span at most this many cells of their bounding box is averaged per
#: cell by counting (``np.bincount``; a frame at 0.1 m spans ~10,000); beyond, by sorting.
DENSE_CELLS = 4_000_000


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
    def from_model(cls, model: ModelRecord, *, threshold: float | None = None,
                   scale: float | None = None, fallback_scores: np.ndarray | None = None
                   ) -> ScoreRamp:
        """Ramp of a model (its record); ``threshold`` / ``scale`` override its values.

        Uses the held-out score quantiles ``model.score_quantiles`` (recorded by
        ``Detector.fit``). For models saved without them, the spread is estimated from
        ``fallback_scores`` (e.g. a first frame's pixel scores: threshold minus the median
        of the scores below it); without those, ``scale`` is required.
        """
        t = float(model.threshold if threshold is None else threshold)
        if scale is not None:
            return cls(t, float(scale), "given")
        q = model.score_quantiles
        if "q95" in q and "q50" in q:
            return cls.from_quantiles(t, q)
        if fallback_scores is not None:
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
        return cls._spread(t, spread, source)

    @classmethod
    def from_quantiles(cls, threshold: float, quantiles: Mapping[str, float]) -> ScoreRamp:
        """Ramp at ``threshold`` whose scale is ``(q95 - q50) / ln 19`` of held-out positive
        scores (``quantiles`` holds q50 and q95): a model's record, or an online learner's
        held-out footholds as it adapts."""
        spread = float(quantiles["q95"]) - float(quantiles["q50"])
        return cls._spread(float(threshold), spread, "held-out positives: (q95 - q50) / ln 19")

    @classmethod
    def _spread(cls, threshold: float, spread: float, source: str) -> ScoreRamp:
        """The ramp for a positive spread (q95 - q50 or its stand-in); a degenerate one
        becomes a tiny scale, a step at the threshold."""
        if not spread > 0:
            spread = max(abs(threshold) * 1e-3, 1e-6)
        return cls(threshold, spread / _LOGIT_95, source)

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
    """Log-odds fusion of per-frame observations into cells (FACTS.md §6), with per-pixel
    confidence, and the rule that turns a cell's P(traversable) into a decision.

    Per frame and cell: ``l_obs`` = the mean over the frame's usable pixels in the cell
    (only if there are at least ``min_pixels``) of ``c * clip(l, +-max_obs_logit)``, with
    ``c`` in (0, 1] the pixel's confidence; then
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
    - ``border_px``: pixels within this many pixels (chessboard distance) of the edge of
      the frame's finite-score region (the image's patch margin, depth holes, the edge of
      the scored rows) are dropped: their 32 x 32 patch reaches into invalid depth. On the
      validation sortie (site world 7, within 3 m) traversable pixels 1 px from the edge
      were flagged anomalous 14 % of the time, 3-4 px 7.5 %, 5-7 px 4.1 %, 8-11 px 2.2 %,
      12 px or more 1.5 %. 8 px keeps 83 % of the observed cells; 12 px would drop
      another 19 % for a third fewer false anomalies.
    - ``hole_px``: a hole in the scores (invalid depth) of at most this many pixels, not
      touching the image border, is no edge: the pixels around it count. Rain, wet and
      low-contrast ground leave depth holes all over a frame, and with every hole an
      edge, 8 px around each left 13 % of the pixels within 2 m usable on a rain sortie
      (validation world 10, 5 frames, ae-gauss), against 56 % in sun (test world 0,
      4 frames). With holes of up to 200 px (14 x 14) ignored: 69 % in rain, free pixels
      flagged 7.6 % (against 8.7 % of the fewer pixels kept before); 87 % in sun, 4.0 %
      (3.6 %). 0: every hole is an edge.
    - Confidence ``c = c_range * c_incidence``: ``c_range = min(1, full_confidence_m /
      depth)`` and ``c_incidence = min(1, cos_incidence / full_confidence_cos)``, where
      ``cos_incidence`` is the cosine between the reversed camera ray and the surface
      normal (FALS normals of the depth frame; world up where no normal is valid, the
      ground being roughly level): 1 head on, 0 grazing. Far and grazing pixels cover more
      ground per pixel than the foothold patches the detector was trained on. Measured on
      the validation sortie (pixels more than 8 px inside): the log likelihood ratio of a
      flagged pixel, ln(P(flag | hazard) / P(flag | traversable)), falls to 0.73 / 0.55 /
      0.47 of its value within 1.5 m at 1.75 / 2.25 / 2.75 m, as 1.25 m / depth does
      (0.71 / 0.56 / 0.45); at 2.5-3 m traversable pixels at cos < 0.15 were flagged 28 %
      of the time, 0.2-0.25 4.4 %, above 0.25 3 %. The surface normal, not world up:
      walls, boxes and vegetation are seen head on (median cos 0.81 against their normal,
      0.09 against world up), so against world up their evidence would vanish.
    - ``decisive_range_m``: a pixel farther than this may vouch for ground (its log-odds
      count when positive) but never condemns a cell (a negative one counts as 0): only a
      closer look marks a cell anomalous. The detector's false anomalies are far ones: on
      a twilight validation sortie (site world 11, the default ae-gauss) it flagged 0.0 /
      0.6 / 3.1 / 12 / 45 % of free pixels at 1-1.5 / 1.5-2 / 2-2.5 / 2.5-3 / 3-4 m, and
      the cells they condemned closed the robot's corridors. 2 m: in ``navigate`` on
      validation worlds 10 and 11 (sun and twilight, 4 runs) the share of observed free
      cells marked untraversable fell from 6.0 % to 3.2 %, hazard cells marked traversable
      from 17.7 % to 5.0 %, footholds on mud from 30 to 9 and the mean length ratio from
      2.70 to 1.71 (one run of four hit its time limit, against none). The robot walks
      within 2 m of a cell before it steps on it, so the near look always comes. None:
      every range condemns.

    Decision (``decision_rule``): a cell is untraversable below ``untraversable_below`` =
    the P below which only ``target_rate`` of the observed foothold cells' frames-only P
    falls, clamped to ``untraversable_limits``; traversable from ``traversable_from`` =
    sigmoid(min(``traversable_logit``, ``clamp_max``)); uncertain in between.

    - ``untraversable_limits`` (0.05, 0.35): one frame at the 3 m range limit whose pixels
      all flag a cell gives it P = sigmoid(-0.5 x 4 x 1.25 / 3) = 0.30, so 0.35 marks that
      and anything stronger, while a cell with weaker or mixed evidence stays uncertain.
      On the validation sorties (site worlds 7 and 11) the level 0.35 marks 3.2 % / 4.9 %
      of the observed free cells untraversable and 76 % / 79 % of the hazard cells (0.40:
      4.4 % / 6.3 %, 0.5: 7.3 % / 9.2 %); the other hazard cells are uncertain. The
      footholds' 2 % quantile was 0.69 / 0.52 there, so the limit applied: the
      calibration lowers the level only where the detector scores its own footholds
      worse. The lower limit keeps a saturated anomaly
      (P = 0.03) untraversable whatever the footholds say.
    - ``traversable_logit`` 1.4 (P = 0.80): one full-confidence frame in which the cell
      scores like the median held-out foothold patch reaches weight x ln 19 = 1.47; a cell
      seen only from afar needs several agreeing frames. On both validation sorties no
      observed hazard cell reached 0.8 (mud, the hardest, stays below 0.7); free cells
      saturate at 0.88.

    Geometry (``pipeline.elevation``): each frame gives a cell the median height of its
    in-range depth points there (at least ``min_pixels``); a cell whose mean of those
    stands more than ``max_step_m`` above the lowest cell within 0.2 m is a step the
    robot cannot take and untraversable (P at the anomalous clamp) whatever the detector
    says, unless the robot walked on it. 0.12 m: the simulated robot's curbs and stair
    rises (0.15-0.2 m) are hazards, and over 0.2 m a 25 degree slope, the steepest
    traversable ground, rises 0.09 m. None: off. Set it to your robot's step limit.

    ``despeckle``: drop each frame's depth speckles before projecting scores and heights
    (``data.depthclean.despeckled``: blobs of at most 60 px standing apart by 0.1 m at
    1 m, in inverse depth (2.5 m at 5 m), such as rain drops, which return 0.25-1.2 m and
    would land on the unseen ground just in front
    of the feet, condemning it with their anomalous scores or lifting it into a phantom
    step). Off for sparse depth (projected lidar, synthetic test pixels), where every
    valid pixel stands alone.
    """

    weight: float = 0.5
    clamp_min: float = -3.5
    clamp_max: float = 2.0
    max_obs_logit: float = 4.0
    min_pixels: int = 3
    min_range_m: float = 0.3
    max_range_m: float = 4.0
    pixel_step: int = 1
    border_px: int = 8
    hole_px: int = 200
    full_confidence_m: float = 1.25
    full_confidence_cos: float = 0.25
    target_rate: float = 0.02
    untraversable_limits: tuple[float, float] = (0.05, 0.35)
    traversable_logit: float = 1.4
    max_step_m: float | None = 0.12
    decisive_range_m: float | None = 2.0
    despeckle: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.despeckle, bool):
            raise InputError(f"despeckle must be true or false, got {self.despeckle!r}")
        if not 0 < self.weight <= 1:
            raise InputError(f"fusion weight must be in (0, 1], got {self.weight}")
        if not self.clamp_min < 0 < self.clamp_max:
            raise InputError("fusion clamp must satisfy clamp_min < 0 < clamp_max")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise InputError("need 0 <= min_range_m < max_range_m")
        if self.min_pixels < 1 or self.pixel_step < 1 or not self.max_obs_logit > 0:
            raise InputError("min_pixels and pixel_step must be >= 1, max_obs_logit > 0")
        self._check_confidence()
        self._check_decision()

    def _check_confidence(self) -> None:
        if not (isinstance(self.border_px, int) and not isinstance(self.border_px, bool)
                and 0 <= self.border_px <= 64):
            raise InputError(f"border_px must be an integer in [0, 64], got {self.border_px!r}")
        if not (isinstance(self.hole_px, int) and not isinstance(self.hole_px, bool)
                and self.hole_px >= 0):
            raise InputError(f"hole_px must be an integer >= 0, got {self.hole_px!r}")
        if not (_finite(self.full_confidence_m) and self.full_confidence_m > 0):
            raise InputError("full_confidence_m must be a finite number of metres > 0, got "
                             f"{self.full_confidence_m!r}")
        if not (_finite(self.full_confidence_cos) and 0 <= self.full_confidence_cos <= 1):
            raise InputError("full_confidence_cos must be in [0, 1], got "
                             f"{self.full_confidence_cos!r}")
        if self.decisive_range_m is not None and not (_finite(self.decisive_range_m)
                                                      and self.decisive_range_m > 0):
            raise InputError("decisive_range_m must be None or a number of metres > 0, got "
                             f"{self.decisive_range_m!r}")

    def _check_decision(self) -> None:
        if not (_finite(self.target_rate) and 0 <= self.target_rate < 0.5):
            raise InputError(f"target_rate must be in [0, 0.5), got {self.target_rate!r}")
        lim = self.untraversable_limits
        if not (isinstance(lim, tuple) and len(lim) == 2 and all(_finite(v) for v in lim)
                and 0 < lim[0] <= lim[1] <= 1):
            raise InputError("untraversable_limits must be (low, high) with 0 < low <= high "
                             f"<= 1, got {lim!r}")
        if self.max_step_m is not None and not (_finite(self.max_step_m)
                                                and 0 < self.max_step_m <= 2):
            raise InputError(f"max_step_m must be None or in (0, 2] m, got "
                             f"{self.max_step_m!r}")
        if not (_finite(self.traversable_logit)
                and 0 < self.traversable_logit <= self.clamp_max):
            raise InputError(f"traversable_logit must be in (0, clamp_max = "
                             f"{self.clamp_max:g}] (P above 0.5 that fused evidence can "
                             f"reach), got {self.traversable_logit!r}")


def _finite(value: Any) -> bool:
    """A real number (not a bool) that is finite."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def usable_pixels(logit: np.ndarray, border_px: int, hole_px: int = 0) -> np.ndarray:
    """(H, W) bool: finite pixels more than ``border_px`` pixels (chessboard distance) from
    the edge of the frame's finite-score region: the image border, and non-finite blobs
    (8-connected) except those of at most ``hole_px`` pixels that do not touch the image
    border (``FusionParams.border_px``, ``hole_px``: patches near the edge reach into
    invalid depth; a small depth hole inside the region is not an edge)."""
    finite = np.isfinite(np.asarray(logit))
    if border_px == 0:
        return finite
    region = finite
    if hole_px > 0 and not finite.all():
        _, label, stats, _ = cv2.connectedComponentsWithStats((~finite).astype(np.uint8),
                                                              connectivity=8)
        small = stats[:, cv2.CC_STAT_AREA] <= hole_px
        small[0] = False  # the finite pixels
        small[np.unique(np.r_[label[0], label[-1], label[:, 0], label[:, -1]])] = False
        region = finite | small[label]
    padded = np.pad(region, 1).astype(np.uint8)  # the image border counts as an edge
    inside = cv2.distanceTransform(padded, cv2.DIST_C, 3)[1:-1, 1:-1]
    return finite & (inside > border_px)


def pixel_confidence(depth: np.ndarray, cos_incidence: np.ndarray, params: FusionParams
                     ) -> np.ndarray:
    """Confidence in (0, 1] of pixels at z-depth ``depth`` (m) seen at ``cos_incidence``
    (cosine between the reversed camera ray and the surface normal, 1 head on, 0 grazing):
    ``min(1, full_confidence_m / depth) * min(1, cos_incidence / full_confidence_cos)``
    (``FusionParams``; the second factor is 1 when full_confidence_cos is 0), floored at
    1e-3 so that a grazing view still counts a little."""
    d = np.maximum(np.asarray(depth, dtype=np.float64), 1e-9)
    c = np.minimum(1.0, params.full_confidence_m / d)
    if params.full_confidence_cos > 0:
        c = c * np.clip(np.asarray(cos_incidence) / params.full_confidence_cos, 0.0, 1.0)
    return np.maximum(c, 1e-3)


def _frame_evidence(raw_depth: np.ndarray, logit: np.ndarray, T_world_camera: np.ndarray,
                    K: np.ndarray, params: FusionParams
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One frame's evidence, its depth back-projected once: world (x, y) (N, 2) float64,
    log-odds (N,) and confidence (N,) of its usable pixels (finite score, more than
    ``border_px`` inside the finite-score region, depth in range), and the (P, 3) world
    points (m) of all its in-range pixels, for the step test (``_heights``). The depth's
    speckles are dropped first (``params.despeckle``): a rain drop's false return would
    stand as a phantom step in the blind zone just in front of the feet, where nothing
    else is measured."""
    depth = despeckled(raw_depth) if params.despeckle else raw_depth
    s = params.pixel_step
    d = np.asarray(depth, dtype=np.float64)[::s, ::s]
    rows, cols = np.nonzero(np.isfinite(d) & (d >= params.min_range_m)
                            & (d <= params.max_range_m))
    x_ax, y_ax = ray_axes(K, *np.shape(depth))
    z = d[rows, cols]
    T = np.asarray(T_world_camera, dtype=np.float64)
    R = T[:3, :3]  # rays [x, y, 1] of the optical frame turned into the world frame
    rays = np.outer(x_ax[cols * s], R[:, 0]) + np.outer(y_ax[rows * s], R[:, 1]) + R[:, 2]
    world = rays * z[:, None] + T[:3, 3]
    use = usable_pixels(logit, params.border_px, params.hole_px)[rows * s, cols * s]
    rows, cols, z, rays = rows[use], cols[use], z[use], rays[use]
    cos = _cos_incidence(depth, K, R, rows * s, cols * s, rays, params)
    lg = np.asarray(logit)[rows * s, cols * s].astype(np.float64)
    if params.decisive_range_m is not None:  # far pixels may vouch for ground, not condemn
        lg = np.where(z > params.decisive_range_m, np.maximum(lg, 0.0), lg)
    return world[use, :2], lg, pixel_confidence(z, cos, params), world


def _heights(world: np.ndarray, params: FusionParams, res: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """A frame's (P, 3) world points per cell for the step test (``elevation.height_sums``:
    (M, 2) cells, (M,) median height, m) once its score cells passed their checks; none
    when ``max_step_m`` is None."""
    if params.max_step_m is None:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    if not np.isfinite(world).all():  # a pose with NaN: those points say nothing
        world = world[np.isfinite(world).all(axis=1)]
    return height_sums(world, res, params.min_pixels)


def _cos_incidence(depth: np.ndarray, K: np.ndarray, R: np.ndarray, rows: np.ndarray,
                   cols: np.ndarray, rays: np.ndarray, params: FusionParams) -> np.ndarray:
    """(N,) cosine between the reversed camera ray of pixels (rows, cols) ((N, 3) rays in
    the world frame, any length) and the surface normal there (FALS normals of the depth
    frame, in the gravity-aligned world frame; ``R`` = rotation optical -> world), world up
    where the normal is invalid (holes, depth jumps: the ground is roughly level)."""
    if params.full_confidence_cos == 0 or len(rows) == 0:
        return np.ones(len(rows))
    normals, valid = fals_normals(np.asarray(depth, dtype=np.float32), K, R)
    flat = rows * normals.shape[1] + cols
    n = np.take(normals.reshape(-1, 3), flat, axis=0).astype(np.float64)
    dot = np.where(np.take(valid.reshape(-1), flat), np.einsum("ij,ij->i", rays, n),
                   rays[:, 2])
    return -dot / np.sqrt(np.einsum("ij,ij->i", rays, rays))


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


def _frame_means(cell: np.ndarray, lg: np.ndarray, conf: np.ndarray, params: FusionParams
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Cells (M, 2) seen by at least ``min_pixels`` of a frame's pixels, and their evidence
    (M,): the mean over the cell's pixels of confidence x clipped log-odds."""
    c0 = cell.min(axis=0)
    span = cell.max(axis=0) - c0 + 1
    key = (cell[:, 1] - c0[1]) * span[0] + (cell[:, 0] - c0[0])
    clipped = np.clip(lg, -params.max_obs_logit, params.max_obs_logit)
    if span[0] * span[1] <= DENSE_CELLS:  # the usual frame: count per cell, no sort
        n = np.bincount(key, minlength=int(span[0] * span[1]))
        total = np.bincount(key, weights=conf * clipped, minlength=len(n))
        uniq = np.flatnonzero(n >= params.min_pixels)
        mean = total[uniq] / n[uniq]
    else:  # cells far apart (a pose far off the others): by the distinct keys
        uniq, inv, n = np.unique(key, return_inverse=True, return_counts=True)
        total = np.bincount(inv, weights=conf * clipped)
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


def _frame_cells(observations: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 K: np.ndarray, res: float, params: FusionParams,
                 window: tuple[np.ndarray, np.ndarray] | None, src: Path | None
                 ) -> tuple[list[tuple[np.ndarray, ...]], np.ndarray, np.ndarray]:
    """Per frame, its cells and their mean log-odds (``_frame_means``) and its points'
    heights per cell (``_heights``); score cells kept inside
    ``window`` (first, last cell) if given; and the first and last cell seen (float, inf
    if none)."""
    per_frame: list[tuple[np.ndarray, ...]] = []
    lo = np.array([np.inf, np.inf])
    hi = np.array([-np.inf, -np.inf])
    for raw, logit, T in observations:
        xy, lg, conf, world = _frame_evidence(raw, logit, T, K, params)
        f = _floor_cells(xy, res, src)
        if window is not None:
            inside = ((f >= window[0]) & (f <= window[1])).all(axis=1)
            f, lg, conf = f[inside], lg[inside], conf[inside]
        if len(f) == 0:
            continue
        cells, mean = _frame_means(_int_cells(f, res, src), lg, conf, params)
        per_frame.append((cells, mean, *_heights(world, params, res)))
        if len(cells):
            lo = np.minimum(lo, cells.min(axis=0))
            hi = np.maximum(hi, cells.max(axis=0))
            _check_cells(lo, hi, res, src)
    return per_frame, lo, hi


def fuse_observations(observations: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                      K: np.ndarray, *, resolution: float = 0.1,
                      params: FusionParams = FusionParams(),
                      bounds: tuple[float, float, float, float] | None = None,
                      source: str | Path | None = None,
                      walked: np.ndarray | None = None,
                      footholds: np.ndarray | None = None) -> TraversabilityMap:
    """Fuse per-pixel log-odds of traversability of many frames into a grid.

    Args:
        observations: per frame ``(depth, logit, T_world_camera)``: (H, W) z-depth in
            metres (0 = invalid), (H, W) log-odds of P(traversable) per pixel (NaN =
            unknown, not projected), (4, 4) camera pose in the world frame.
        K: (3, 3) camera matrix.
        resolution: cell side in metres.
        params: fusion parameters (see ``FusionParams``).
        bounds: (xmin, ymin, xmax, ymax) of the map in metres; default: the extent of all
            projected pixels (and walked cells). Cell edges lie on multiples of
            ``resolution`` either way.
        source: the input (sortie folder) that errors name.
        walked: (M, 2) int64 cells (column, row; floor(xy / resolution)) the robot walked on
            (``pipeline.experience``): inside the map (unless ``bounds`` cut them), set to
            the traversable clamp after fusion and counted as one more observation.
        footholds: (F, 2) int64 cells holding the robot's footholds, on which the decision
            levels are calibrated (``FusionGrid.decision``); default: the walked cells.
    Returns:
        The fused map (frame id "odom"; ``meta`` records the fusion and the decision).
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
    window = None if bounds is None else _bounds_cells(bounds, res, src)
    per_frame, lo, hi = _frame_cells(observations, K, res, params, window, src)
    if window is None and not np.isfinite(lo).all():
        raise InputError("no pixel could be projected into the map (no depth in range, or "
                         "no finite scores)", src)
    walked = np.zeros((0, 2), np.int64) if walked is None else walked
    if window is not None:
        lo, hi = window[0].astype(np.float64), window[1].astype(np.float64)
    elif len(walked):
        lo, hi = np.minimum(lo, walked.min(axis=0)), np.maximum(hi, walked.max(axis=0))
        _check_cells(lo, hi, res, src)
    lo_i, hi_i = lo.astype(np.int64), hi.astype(np.int64)
    w, h = (hi_i - lo_i + 1).tolist()
    origin = lo_i.astype(np.float64) * res
    fusion = FusionGrid(GridGeometry((float(origin[0]), float(origin[1])), res, (h, w)), K,
                        params)
    for cells, mean, h_cells, z in per_frame:
        fusion.add_cell_means(cells, mean)
        fusion.add_heights(h_cells, z)
    fusion.add_walked(walked)
    return fusion.to_map(footholds)


class FusionGrid:
    """Log-odds fusion into a fixed grid, one frame at a time (``fuse_observations`` and the
    closed loop of ``anomalynav navigate``, which updates its map as it walks).

    Cells are addressed absolutely: (column, row) = floor(world xy / resolution); the
    grid's origin must lie on a multiple of its resolution. Observations outside the grid
    are dropped.
    """

    def __init__(self, grid: GridGeometry, K: np.ndarray,
                 params: FusionParams = FusionParams()) -> None:
        self.grid, self.K, self.params = grid, np.asarray(K, dtype=np.float64), params
        self.first_cell = np.rint(np.asarray(grid.origin) / grid.resolution).astype(np.int64)
        self.L = np.zeros(grid.shape, dtype=np.float64)
        self.count = np.zeros(grid.shape, dtype=np.int32)
        self.walked = np.zeros(grid.shape, dtype=bool)
        self.height = HeightGrid(grid.shape)
        self._steps: np.ndarray | None = None
        self.n_frames = 0

    def _inside(self, cells: np.ndarray) -> np.ndarray:
        c = cells - self.first_cell
        h, w = self.grid.shape
        return (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)

    def add_frame(self, depth: np.ndarray, logit: np.ndarray, T_world_camera: np.ndarray,
                  source: Path | None = None) -> None:
        """Fuse one frame: (H, W) z-depth (m), (H, W) log-odds (NaN unknown), (4, 4) pose;
        the depth's speckles are dropped (``FusionParams.despeckle``)."""
        xy, lg, conf, world = _frame_evidence(depth, logit, T_world_camera, self.K,
                                              self.params)
        f = _floor_cells(xy, self.grid.resolution, source)
        last = self.first_cell + np.asarray(self.grid.shape[::-1]) - 1
        inside = ((f >= self.first_cell) & (f <= last)).all(axis=1)
        if inside.any():
            self.add_cell_means(*_frame_means(f[inside].astype(np.int64), lg[inside],
                                              conf[inside], self.params))
        self.add_heights(*_heights(world, self.params, self.grid.resolution))

    def add_heights(self, cells: np.ndarray, z: np.ndarray) -> None:
        """Add one frame's height per cell ((M, 2) int64 cells, column and row; (M,) height
        in m; ``elevation.height_sums``); cells outside the grid are dropped."""
        inside = self._inside(cells)
        c = cells[inside] - self.first_cell
        self.height.add(c[:, 1], c[:, 0], z[inside])
        self._steps = None

    def steps(self) -> np.ndarray:
        """(H, W) bool: cells the terrain's height marks as a step the robot cannot take
        (``FusionParams.max_step_m``; none when it is None), computed once per new frame
        (the closed loop asks for it in ``to_map`` and again when it plans)."""
        if self._steps is None:
            self._steps = (np.zeros(self.grid.shape, dtype=bool)
                           if self.params.max_step_m is None
                           else self.height.steps(self.params.max_step_m,
                                                  self.grid.resolution))
        return self._steps

    def add_cell_means(self, cells: np.ndarray, mean: np.ndarray) -> None:
        """One frame's update: (M, 2) int64 cells inside the grid, (M,) evidence (the mean
        of confidence x clipped log-odds over the frame's pixels in each cell)."""
        p = self.params
        c = cells - self.first_cell
        j, i = c[:, 1], c[:, 0]
        self.L[j, i] = np.clip(self.L[j, i] + p.weight * mean, p.clamp_min, p.clamp_max)
        self.count[j, i] += 1
        self.n_frames += 1

    def add_walked(self, cells: np.ndarray) -> None:
        """Mark (M, 2) int64 cells the robot walked on (those inside the grid)."""
        c = cells[self._inside(cells)] - self.first_cell
        self.walked[c[:, 1], c[:, 0]] = True

    def calibration_p(self, foothold_cells: np.ndarray | None = None
                      ) -> tuple[np.ndarray, str]:
        """(N,) float32 frames-only P(traversable) of the observed calibration cells, and
        what they are: ``foothold_cells`` ((M, 2) int64 cells, column and row; those inside
        the grid), or all walked cells when None. ``L`` holds the frames' evidence alone
        (the walked override is applied only in ``to_map``), so the robot's own ground
        says how the frames score terrain known to be traversable."""
        if foothold_cells is None:
            mask, what = self.walked, "walked cells"
        else:
            cells = np.asarray(foothold_cells, dtype=np.int64).reshape(-1, 2)
            c = cells[self._inside(cells)] - self.first_cell
            mask = np.zeros(self.grid.shape, dtype=bool)
            mask[c[:, 1], c[:, 0]] = True
            what = "foothold cells"
        sel = mask & (self.count > 0)
        return (1.0 / (1.0 + np.exp(-self.L[sel]))).astype(np.float32), what

    def decision(self, foothold_cells: np.ndarray | None = None) -> dict[str, Any]:
        """The decision levels from this grid's own state (``decision_rule`` on
        ``calibration_p(foothold_cells)``): call it again as the robot walks to recalibrate
        on the footholds so far."""
        return decision_rule(*self.calibration_p(foothold_cells), self.params)

    def to_map(self, foothold_cells: np.ndarray | None = None) -> TraversabilityMap:
        """The fused map: walked cells at the traversable clamp with one more observation;
        other cells the terrain's height marks as steps (``steps``) at the anomalous clamp,
        observed; cells never observed are unknown (NaN, count 0). ``meta["decision"]`` holds the
        decision levels calibrated on ``foothold_cells`` (default: the walked cells) and
        ``meta["calibration"]`` the histogram of their frames-only P."""
        step = self.steps() & ~self.walked
        L = np.where(step, np.minimum(self.L, self.params.clamp_min), self.L)
        L = np.where(self.walked, self.params.clamp_max, L)
        count = np.where(step, np.maximum(self.count, 1), self.count) + self.walked
        prob = (1.0 / (1.0 + np.exp(-L))).astype(np.float32)
        prob[count == 0] = np.nan
        calib_p, what = self.calibration_p(foothold_cells)
        edges = np.linspace(0.0, 1.0, 51)
        info = {"fusion": {"method": "log-odds, one confidence-weighted update per frame per "
                                     "cell, clamped",
                           **{k: getattr(self.params, k)
                              for k in self.params.__dataclass_fields__}},
                "n_frames_fused": self.n_frames, "step_cells": int(step.sum()),
                "decision": decision_rule(calib_p, what, self.params),
                "calibration": {
                    "cells": len(calib_p), "what": f"frames-only P of observed {what}",
                    "histogram": {"edges": edges.round(4).tolist(),
                                  "counts": np.histogram(calib_p, edges)[0].tolist()}}}
        return TraversabilityMap(prob=prob, count=count.astype(np.int32), grid=self.grid,
                                 meta=info)


def decision_rule(foothold_p: np.ndarray, what: str = "calibration cells",
                  params: FusionParams = FusionParams()) -> dict[str, Any]:
    """The map's three states from the frames-only P(traversable) of cells known to be
    traversable (the robot's footholds): ``meta["decision"]``.

    ``untraversable_below``: the highest level with at most ``target_rate`` of the (N,)
    ``foothold_p`` strictly below it (the k-th smallest, k = floor(target_rate N)), clamped
    to ``untraversable_limits``; their upper limit (the most cautious level) when N = 0.
    ``traversable_from``: sigmoid(min(traversable_logit, clamp_max)), at least
    ``untraversable_below``: the evidence of one near frame that scores like the median
    held-out foothold patch (weight x ln 19 = 1.47 in log-odds), or of several farther or
    weaker views that agree; one frame of far or grazing pixels does not reach it.
    """
    p = np.sort(np.asarray(foothold_p, dtype=np.float32).ravel())
    lo, hi = params.untraversable_limits
    n = len(p)
    if n == 0:
        quantile, below = None, float(hi)
        source = f"no observed {what}: the upper limit (the most cautious level)"
    else:
        quantile = float(p[min(math.floor(params.target_rate * n), n - 1)])
        below = float(min(max(quantile, lo), hi))
        source = (f"frames-only P of {n} observed {what}: at most target_rate of them below, "
                  f"clamped to [{lo:g}, {hi:g}]")
    free = 1.0 / (1.0 + math.exp(-min(params.traversable_logit, params.clamp_max)))
    return {"untraversable_below": below, "traversable_from": float(max(free, below)),
            "target_rate": params.target_rate, "calibration_cells": n, "source": source,
            "calibration_quantile": quantile,
            "calibration_below": float(np.mean(p < below)) if n else None,
            "traversable_logit": params.traversable_logit}


@dataclass(frozen=True)
class MapSettings:
    """How ``build_map`` turns score maps into a grid; validated once, here.

    Attributes:
        resolution: cell side in metres (default 0.1).
        every: fuse the frames at sortie positions 0, n, 2n, ... (of those scored).
        threshold, scale: override the probability ramp (``ScoreRamp.from_model``).
        params: fusion parameters (``FusionParams``); default ``FusionParams()`` with
            ``max_range_m`` = the 99th percentile of the model's training patches' centre
            depth (recorded by ``Detector.fit``; 4 m for models without it).
        bounds: (xmin, ymin, xmax, ymax) in metres; default: what the frames saw.
        frame_id: the world frame's name (written to map.json and used by nav2 users);
            default the sortie's odometry frame (ingested logs record it), else "odom".
        experience: the robot's own footholds and swept path as known traversable cells
            (``pipeline.experience.Experience``); None leaves the map to the frames alone.
        target_rate, traversable_logit, border_px, full_confidence_m,
            full_confidence_cos: override these ``FusionParams`` fields of ``params`` (or of
            the model's default), keeping the rest; None keeps them.
        max_step_m: override ``FusionParams.max_step_m`` (the robot's step limit); 0
            switches the step test off; None keeps it.
        decisive_range_m: override ``FusionParams.decisive_range_m``; 0 lets pixels at
            every range condemn a cell; None keeps it.
    """

    resolution: float = 0.1
    every: int = 1
    threshold: float | None = None
    scale: float | None = None
    params: FusionParams | None = None
    bounds: tuple[float, float, float, float] | None = None
    frame_id: str | None = None
    experience: Experience | None = field(default_factory=Experience)
    target_rate: float | None = None
    traversable_logit: float | None = None
    border_px: int | None = None
    full_confidence_m: float | None = None
    full_confidence_cos: float | None = None
    max_step_m: float | None = None
    decisive_range_m: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.resolution, int | float) and math.isfinite(self.resolution)
                and self.resolution > 0):
            raise InputError("resolution must be a positive number of metres, got "
                             f"{self.resolution!r}")
        if not isinstance(self.every, int) or self.every < 1:
            raise InputError(f"every must be a positive integer, got {self.every!r}")
        if self.bounds is not None:
            _bounds_cells(self.bounds, float(self.resolution), None)
        self.fusion_params(self.params or FusionParams())  # the overrides are checked here

    def fusion_params(self, base: FusionParams) -> FusionParams:
        """``base`` with this settings' fusion overrides (those that are not None)."""
        names = ("target_rate", "traversable_logit", "border_px", "full_confidence_m",
                 "full_confidence_cos")
        given = {k: getattr(self, k) for k in names if getattr(self, k) is not None}
        for name in ("max_step_m", "decisive_range_m"):  # 0: off
            if getattr(self, name) is not None:
                given[name] = getattr(self, name) or None
        return replace(base, **given) if given else base


def _about(path: str | None) -> contextlib.AbstractContextManager[None]:
    """``errors.naming(path)``, or nothing when there is no path (a Detector in memory)."""
    return contextlib.nullcontext() if path is None else naming(path)


def model_range(model: ModelRecord) -> tuple[FusionParams, str]:
    """Default fusion parameters, with the range the model was trained at if it records it."""
    if model.centre_depth_q99 is None:
        return FusionParams(), "default (model records no depths)"
    return (FusionParams(max_range_m=max(round(model.centre_depth_q99, 2),
                                         FusionParams.min_range_m + 0.1)),
            "99th percentile of the training patches' centre depth")


def _selected(source: ScoreMaps, every: int) -> Iterator[tuple[Frame, np.ndarray]]:
    """(frame, scores) of the maps at sortie positions that are multiples of ``every``."""
    sortie = source.sortie
    position = {int(k): i for i, k in enumerate(sortie.indices)}
    for index, scores in source.maps:
        i = position.get(int(index))
        if i is None:
            raise InputError(f"frame {index} is not in the sortie", sortie.root)
        if i % every == 0:
            yield sortie.frame(i), scores


def build_map(source: ScoreMaps | str | Path, settings: MapSettings = MapSettings(), *,
              progress: bool = False) -> TraversabilityMap:
    """Fuse a sortie's score maps into a traversability grid (``anomalynav map``).

    Args:
        source: score maps with their sortie and model record, from memory
            (``pipeline.infer.score_maps``: scored as they are fused) or an infer folder
            (read, never scored again: the network is not needed).
        settings: resolution, frames, ramp overrides, fusion, bounds, frame id.
        progress: tqdm bar over the fused frames.
    Returns:
        The fused ``TraversabilityMap``; ``meta`` records the model, ramp and fusion, the
        decision levels calibrated on the sortie's foothold cells (``decision``,
        ``calibration``) and, when the sortie has a world's ground truth, ``errors``
        (``map_errors``).
    """
    from tqdm import tqdm

    src = read_score_maps(source) if isinstance(source, str | Path) else source
    model, sortie = src.model, src.sortie
    frame_id = settings.frame_id or str(sortie.meta.get("odom_frame") or "odom")
    params, range_source = settings.params, "given"
    if params is None:
        with _about(model.run):
            params, range_source = model_range(model)
    params = settings.fusion_params(params)
    ramps: list[ScoreRamp] = []
    if settings.scale is not None or "q95" in model.score_quantiles:
        with _about(model.run):
            ramps.append(ScoreRamp.from_model(model, threshold=settings.threshold,
                                              scale=settings.scale))

    def observations() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        with naming(sortie.root):
            for frame, scores in tqdm(_selected(src, settings.every), desc="map",
                                      unit="frame", disable=not progress):
                if not ramps:  # older model: spread from the first frame's scores
                    with _about(model.run):
                        ramps.append(ScoreRamp.from_model(model, threshold=settings.threshold,
                                                          fallback_scores=scores))
                yield frame.depth, ramps[0].logit(scores), frame.T_world_camera

    meta: dict[str, Any] = {
        "model": {"method": model.method, "modalities": model.modalities, "run": model.run},
        "sortie": str(sortie.root.resolve()), "every": settings.every,
        "max_range_source": range_source, "start_xy": list(start_xy(sortie))}
    walked, feet = _walk(sortie, settings, meta)
    tmap = fuse_observations(observations(), sortie.K, resolution=settings.resolution,
                             params=params, bounds=settings.bounds, source=sortie.root,
                             walked=walked, footholds=feet)
    tmap = replace(tmap, frame_id=frame_id, meta={**tmap.meta, **meta})
    ramp = ramps[0]
    tmap.meta["ramp"] = {"threshold": ramp.threshold, "scale": ramp.scale,
                         "source": ramp.source,
                         "formula": "P = 1 / (1 + exp((score - threshold) / scale))"}
    truth = sortie.world
    if truth is not None:
        tmap.meta["errors"] = map_errors(tmap, truth)
    return tmap


def _walk(sortie: Sortie, settings: MapSettings, meta: dict[str, Any]
          ) -> tuple[np.ndarray | None, np.ndarray]:
    """The walked cells (None without ``settings.experience``; recorded in ``meta``) and
    the (F, 2) int64 cells holding the sortie's footholds, which calibrate the decision."""
    res = float(settings.resolution)
    xy = np.asarray(sortie.footholds.xyz, dtype=np.float64).reshape(-1, 3)[:, :2]
    with np.errstate(over="ignore", invalid="ignore"):
        f = np.floor(xy / res)
    f = f[(np.abs(f) <= 2.0**52).all(axis=1)]  # NaN too; a grid that far is refused anyway
    feet = np.unique(f.astype(np.int64), axis=0).reshape(-1, 2)
    if settings.experience is None:
        return None, feet
    walked = experience_cells(sortie, res, settings.experience, MAX_CELLS)
    meta["experience"] = {
        "foot_radius_m": settings.experience.foot_radius_m,
        "body_radius_m": settings.experience.body_radius_m,
        "cells": len(walked), "footholds": len(sortie.footholds),
        "rule": "cells within foot_radius_m of a foothold or body_radius_m of the camera's "
                "swept ground track: traversable clamp, one more observation"}
    return walked, feet


# --------------------------------------------------------------------------------------------
# The map against ground truth
# --------------------------------------------------------------------------------------------

def map_levels(tmap: TraversabilityMap, untraversable_below: float | None = None,
               traversable_from: float | None = None) -> tuple[float, float]:
    """The decision levels (untraversable below, traversable from): those given, else the
    map's ``meta["decision"]``, else the detector's own decision 0.5 for both."""
    rule = tmap.meta.get("decision")
    rule = rule if isinstance(rule, dict) else {}
    below = untraversable_below if untraversable_below is not None else \
        float(rule.get("untraversable_below", 0.5))
    free = traversable_from if traversable_from is not None else \
        float(rule.get("traversable_from", max(below, 0.5)))
    if not 0 < below <= free <= 1:
        raise InputError(f"need 0 < untraversable_below ({below:g}) <= traversable_from "
                         f"({free:g}) <= 1")
    return below, free


def _states(p: np.ndarray, below: float, free: float) -> dict[str, Any]:
    """Cell count and the shares marked untraversable / uncertain / traversable (None when
    there are no cells)."""
    n = int(p.size)
    if n == 0:
        return {"cells": 0, "untraversable": None, "uncertain": None, "traversable": None}
    bad, good = float(np.mean(p < below)), float(np.mean(p >= free))
    return {"cells": n, "untraversable": bad, "uncertain": 1.0 - bad - good,
            "traversable": good}


def _reliability(p: np.ndarray, free: np.ndarray, bins: int = 10) -> dict[str, Any]:
    """Per P bin (``bins`` equal bins of [0, 1]): cells and the fraction truly traversable."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.floor(p * bins).astype(np.int64), 0, bins - 1)
    n = np.bincount(idx, minlength=bins)
    k = np.bincount(idx, weights=free.astype(np.float64), minlength=bins)
    frac = [None if c == 0 else float(v / c) for v, c in zip(k, n, strict=True)]
    return {"edges": edges.round(6).tolist(), "cells": n.tolist(),
            "traversable_fraction": frac}


def map_errors(tmap: TraversabilityMap, truth: WorldTruth, *,
               untraversable_below: float | None = None,
               traversable_from: float | None = None) -> dict[str, Any]:
    """The map's decisions over its observed cells against a simulated world's truth.

    Each observed cell (count > 0, finite P) takes the hazard class at its centre
    (``truth.hazard_at``; "no return" cells are left out) and the state of the decision
    levels (``map_levels``: given, else ``tmap.meta["decision"]``, else 0.5): untraversable
    if P < untraversable_below, traversable if P >= traversable_from, uncertain between.

    Returns:
        ``untraversable_below``, ``traversable_from``; ``free_untraversable`` (the share of
        truly free observed cells marked untraversable: false anomalies) and
        ``hazard_traversable`` (the share of hazard cells marked traversable: misses);
        ``free`` and ``hazard`` (``cells`` and the shares ``untraversable``, ``uncertain``,
        ``traversable``), the same per hazard class name in ``classes``; ``reliability``
        (``edges`` of ten P bins, ``cells`` and ``traversable_fraction`` per bin). Shares are
        None where there are no cells.
    """
    below, free_p = map_levels(tmap, untraversable_below, traversable_from)
    rows, cols = np.nonzero(tmap.known & np.isfinite(tmap.prob))
    hz = truth.hazard_at(tmap.grid.centre_of(rows, cols)).astype(np.int64)
    p = tmap.prob[rows, cols].astype(np.float64)
    scored = hz != Hazard.NO_RETURN
    free, hazard = scored & (hz == Hazard.NONE), scored & (hz != Hazard.NONE)
    out: dict[str, Any] = {"untraversable_below": below, "traversable_from": free_p,
                           "observed_cells": int(scored.sum()),
                           "free": _states(p[free], below, free_p),
                           "hazard": _states(p[hazard], below, free_p)}
    out["free_untraversable"] = out["free"]["untraversable"]
    out["hazard_traversable"] = out["hazard"]["traversable"]
    out["classes"] = {HAZARD_NAMES.get(int(c), str(int(c))): _states(p[hz == c], below, free_p)
                      for c in np.unique(hz[scored])}
    out["reliability"] = _reliability(p[scored], free[scored])
    return out


def map_errors_line(errors: dict[str, Any]) -> str:
    """``map_errors``' two rates at the map's decision levels for people, in the words every
    evaluation uses (traversable rejected, untraversable accepted)."""
    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f} %"

    return (f"against the world's truth ({errors['observed_cells']} observed cells): "
            f"traversable rejected {pct(errors['free_untraversable'])} of free cells "
            f"(untraversable on the map), untraversable accepted "
            f"{pct(errors['hazard_traversable'])} of hazard cells (traversable on the map)")


# --------------------------------------------------------------------------------------------
# The map folder
# --------------------------------------------------------------------------------------------

def save_map(tmap: TraversabilityMap, out_dir: str | Path, *, free_p: float | None = None,
             occupied_p: float | None = None) -> Path:
    """Write a map folder (``anomalynav.data.artifacts``: arrays, map.json, nav2 maps,
    figures; read back by ``load_map``); returns ``out_dir``.

    Written atomically: the folder appears complete or not at all; an existing folder is
    replaced only if it is an earlier map folder, and never the sortie of ``tmap.meta``.

    Args:
        tmap: the map.
        out_dir: the folder.
        free_p, occupied_p: P(traversable) thresholds of the trinary nav2 map: free if
            P >= free_p, occupied (lethal) if P < occupied_p, unknown in between. None: the
            map's decision levels (``meta["decision"]``: ``traversable_from``,
            ``untraversable_below``), else 0.5.
    """
    out = Path(out_dir)
    sortie = tmap.meta.get("sortie")
    check_map_out(out, sortie if isinstance(sortie, str) else None)
    occupied_p, free_p = map_levels(tmap, occupied_p, free_p)
    trinary = tmap.occupancy(free_p, occupied_p)
    errors = tmap.meta.get("errors")
    calibration_png = calibration_figure(
        tmap.meta.get("decision"), tmap.meta.get("calibration"),
        errors.get("reliability") if isinstance(errors, dict) else None)
    with atomic_dir(out) as tmp:
        np.save(tmp / "prob.npy", np.ascontiguousarray(tmap.prob, dtype=np.float32),
                allow_pickle=False)
        np.save(tmp / "count.npy", np.ascontiguousarray(tmap.count, dtype=np.int32),
                allow_pickle=False)
        write_nav2_map(tmp / "nav2.yaml", OccupancyGrid(trinary, tmap.grid), mode="trinary")
        write_nav2_map(tmp / "nav2_cost.yaml", OccupancyGrid(tmap.cost_percent(), tmap.grid),
                       mode="raw")
        (tmp / "map.png").write_bytes(map_figure(tmap))
        (tmp / "calibration.png").write_bytes(calibration_png)
        (tmp / "map.json").write_text(map_description(tmap, free_p, occupied_p),
                                      encoding="utf-8")
    return out
