"""The world's grid: the mutable ``Canvas`` that builders stamp onto, and the finished ``World``.

The world builders (``world_site``, ``world_base``, via ``objects``) stamp terrain and objects
onto a ``Canvas``; ``Canvas.finish`` freezes it into a ``World`` (height field, material and
hazard maps, route). Geometric hazards (walls, rubble, steps, slopes, poles, vegetation) live
in the height field; visual hazards (water, mud, fire) only in the material and hazard maps.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline

from anomalynav.data.sortie import Hazard, WorldTruth
from anomalynav.sim import raycast
from anomalynav.sim.materials import MATERIAL_NAMES, Mat
from anomalynav.sim.noise import periodic_noise, smooth_noise

RESOLUTION = 0.05  #: metres between height samples
CLEARANCE = 1.0  #: metres kept free of hazards on either side of the route
STEEP_DEG = 25.0  #: terrain steeper than this is a SLOPE hazard
SHADOW_REACH = 30.0  #: metres towards the sun within which terrain casts shadows


@dataclass(frozen=True, eq=False)
class World:
    """A finished world.

    Attributes:
        kind: ``base`` or ``site``; seed: the world seed.
        truth: ground truth in dry conditions (height, hazard, material).
        wet_puddles: (ny, nx) bool cells that hold water after rain (rain, wet conditions).
        fires: (K, 4) float64 fire pits: x, y, radius (m), ground z.
        route: (M, 2) float64 the walked route, sampled every RESOLUTION metres (world xy).
        tint: (ny, nx, 3) float32 low-frequency colour variation of the ground.
        sun_azimuth: radians, direction of the sun in the world's x-y plane.
        wind: (2,) float64 horizontal drift of smoke per metre of rise.
    """

    kind: str
    seed: int
    truth: WorldTruth
    wet_puddles: np.ndarray
    fires: np.ndarray
    route: np.ndarray
    tint: np.ndarray
    sun_azimuth: float
    wind: np.ndarray
    _shadows: dict[tuple[float, float, float], np.ndarray] = field(default_factory=dict,
                                                                  repr=False)

    @functools.cached_property
    def cell_max(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-cell and per-block maximum heights for the ray caster."""
        return raycast.block_max(self.truth.height)

    @functools.cached_property
    def warp(self) -> np.ndarray:
        """(128, 128, 2) float32 offsets (cells) that roughen flat class boundaries."""
        rng = np.random.default_rng([self.seed, 7])
        return np.stack([periodic_noise(128, rng, 3.0), periodic_noise(128, rng, 3.0)],
                        axis=-1) * np.float32(0.45)

    def truth_for(self, wet: bool) -> WorldTruth:
        """Ground truth for a condition: after rain the wet puddles are water."""
        if not wet:
            return self.truth
        hazard = self.truth.hazard.copy()
        material = self.truth.material.copy()
        hazard[self.wet_puddles] = Hazard.WATER
        material[self.wet_puddles] = Mat.WATER
        return WorldTruth(height=self.truth.height, hazard=hazard, material=material,
                          resolution=self.truth.resolution, origin=self.truth.origin,
                          material_names=self.truth.material_names)

    def shadow(self, sun: np.ndarray) -> np.ndarray:
        """(ny, nx) float32 sun visibility per vertex for a unit sun direction (cached)."""
        key = tuple(round(float(s), 6) for s in sun)
        if key not in self._shadows:
            self._shadows[key] = sun_visibility(self.truth, sun)
        return self._shadows[key]


def sun_visibility(truth: WorldTruth, sun: np.ndarray) -> np.ndarray:
    """(ny, nx) float32 sun visibility per height vertex (1 lit, 0 in the terrain's shadow)
    for a (3,) unit world-frame sun direction; terrain up to SHADOW_REACH metres casts it."""
    return raycast.shadow_map(truth.height, float(truth.origin[0]), float(truth.origin[1]),
                              truth.resolution, np.asarray(sun, np.float64), SHADOW_REACH)


def dense_route(waypoints: np.ndarray, step: float = RESOLUTION) -> np.ndarray:
    """(M, 2) points every ``step`` metres along a C2 spline through (K, 2) waypoints."""
    wp = np.asarray(waypoints, dtype=np.float64)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    spline = CubicSpline(chord, wp, bc_type="natural")
    fine = spline(np.linspace(0.0, chord[-1], int(chord[-1] / step * 4) + 2))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
    samples = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(samples, s, fine[:, 0]), np.interp(samples, s, fine[:, 1])], 1)


def _blob_radius(theta: np.ndarray, r: float, rng: np.random.Generator) -> np.ndarray:
    """Radius of an irregular blob outline at angles theta (few random harmonics)."""
    out = np.ones_like(theta)
    for k in range(2, 6):
        out += rng.uniform(0, 0.22 / k * 2) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    return r * out


class Canvas:
    """Mutable world grid: stamp terrain and objects, then ``finish``.

    Vertex (j, i) is at x = i * RESOLUTION, y = j * RESOLUTION (origin 0, 0).
    """

    def __init__(self, size: tuple[float, float], rng: np.random.Generator,
                 ground: Mat = Mat.GRAVEL) -> None:
        self.rng = rng
        self.res = RESOLUTION
        self.nx = round(size[0] / self.res) + 1
        self.ny = round(size[1] / self.res) + 1
        self.height = np.zeros((self.ny, self.nx), dtype=np.float32)
        self.hazard = np.zeros((self.ny, self.nx), dtype=np.uint8)
        self.material = np.full((self.ny, self.nx), ground, dtype=np.uint8)
        self.wet_puddles = np.zeros((self.ny, self.nx), dtype=bool)
        self.fires: list[tuple[float, float, float, float]] = []
        self.route = np.zeros((0, 2))
        self.route_dist = np.full((self.ny, self.nx), np.inf, dtype=np.float32)

    # -- grid helpers -----------------------------------------------------------------
    @property
    def size(self) -> tuple[float, float]:
        """World extent (x, y) in metres."""
        return (self.nx - 1) * self.res, (self.ny - 1) * self.res

    def noise(self, feature_m: float) -> np.ndarray:
        """(ny, nx) smooth noise, unit std, with features of ``feature_m`` metres."""
        return smooth_noise((self.ny, self.nx), self.rng, feature_m / self.res)

    def window(self, cx: float, cy: float, r: float
               ) -> tuple[tuple[slice, slice], np.ndarray, np.ndarray]:
        """Index window around (cx, cy) of half-size r, and its local X, Y offsets (m)."""
        i0 = max(int(np.floor((cx - r) / self.res)), 0)
        i1 = min(int(np.ceil((cx + r) / self.res)) + 1, self.nx)
        j0 = max(int(np.floor((cy - r) / self.res)), 0)
        j1 = min(int(np.ceil((cy + r) / self.res)) + 1, self.ny)
        X = np.arange(i0, i1) * self.res - cx
        Y = np.arange(j0, j1) * self.res - cy
        X, Y = np.meshgrid(X, Y)
        return (slice(j0, j1), slice(i0, i1)), X, Y

    def set_route(self, waypoints: np.ndarray) -> None:
        """Set the walked route (spline through waypoints) and the distance map to it."""
        self.route = dense_route(waypoints)
        mask = np.zeros((self.ny, self.nx), dtype=bool)
        ij = np.rint(self.route / self.res).astype(np.intp)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.nx) & (ij[:, 1] >= 0) & (ij[:, 1] < self.ny)
        mask[ij[ok, 1], ij[ok, 0]] = True
        self.route_dist = (ndimage.distance_transform_edt(~mask) * self.res).astype(np.float32)

    def free(self, cx: float, cy: float, r: float, clearance: float = CLEARANCE,
             gap: float = 0.3) -> bool:
        """Whether a footprint of radius r at (cx, cy) keeps the route clear and overlaps
        no other hazard (with ``gap`` metres between them)."""
        w, X, Y = self.window(cx, cy, r + gap)
        if X.size == 0:
            return False
        sx, sy = self.size
        if cx - r < 0.5 or cy - r < 0.5 or cx + r > sx - 0.5 or cy + r > sy - 0.5:
            return False
        near = np.hypot(X, Y) <= r + gap
        return bool(self.route_dist[w][near].min() > clearance + gap
                    and not self.hazard[w][near].any() and not self.wet_puddles[w][near].any())

    def _stamp(self, w: tuple[slice, slice], mask: np.ndarray, top: np.ndarray | float | None,
               hazard: Hazard, material: Mat) -> None:
        if top is not None:
            h = self.height[w]
            h[mask] = np.maximum(h, np.broadcast_to(top, h.shape).astype(np.float32))[mask]
        self.hazard[w][mask] = hazard
        self.material[w][mask] = material

    @staticmethod
    def rect_mask(X: np.ndarray, Y: np.ndarray, length: float, width: float,
                  angle: float) -> np.ndarray:
        """Points (X, Y) inside a length x width rectangle rotated by ``angle``."""
        c, s = np.cos(angle), np.sin(angle)
        return (np.abs(c * X + s * Y) <= length / 2) & (np.abs(-s * X + c * Y) <= width / 2)

    # -- objects ----------------------------------------------------------------------
    def block(self, cx: float, cy: float, length: float, width: float, angle: float,
              height: float, hazard: Hazard, material: Mat) -> None:
        """A flat-topped box (building, wall, crate): top at the highest ground + height."""
        w, X, Y = self.window(cx, cy, np.hypot(length, width) / 2 + self.res)
        mask = self.rect_mask(X, Y, length, width, angle)
        if mask.any():
            self._stamp(w, mask, float(self.height[w][mask].max()) + height, hazard, material)

    def wall(self, p0: tuple[float, float], p1: tuple[float, float], thickness: float,
             height: float, material: Mat = Mat.CONCRETE, hazard: Hazard = Hazard.WALL) -> None:
        """A straight wall (or curb, with hazard STEP) from p0 to p1."""
        (x0, y0), (x1, y1) = p0, p1
        self.block((x0 + x1) / 2, (y0 + y1) / 2, float(np.hypot(x1 - x0, y1 - y0)), thickness,
                   float(np.arctan2(y1 - y0, x1 - x0)), height, hazard, material)

    def steps(self, cx: float, cy: float, angle: float, n: int, rise: float, run: float,
              width: float, material: Mat = Mat.CONCRETE) -> None:
        """A flight of n steps up along ``angle``, ending in a landing of depth 2 runs."""
        length = (n + 2) * run
        w, X, Y = self.window(cx, cy, np.hypot(length, width) / 2 + self.res)
        c, s = np.cos(angle), np.sin(angle)
        along = c * X + s * Y + length / 2
        mask = (along >= 0) & (along <= length) & (np.abs(-s * X + c * Y) <= width / 2)
        if not mask.any():
            return
        base = float(self.height[w][mask].max())
        top = base + rise * np.minimum(np.floor(along / run) + 1, n)
        self._stamp(w, mask, top, Hazard.STEP, material)

    def rubble(self, cx: float, cy: float, radius: float) -> None:
        """A heap of rubble: a noisy mound plus a few broken slabs."""
        w, X, Y = self.window(cx, cy, radius * 1.4)
        rr = np.hypot(X, Y)
        edge = _blob_radius(np.arctan2(Y, X), radius, self.rng)
        mask = rr <= edge
        if not mask.any():
            return
        bumps = smooth_noise(X.shape, self.rng, 0.25 / self.res)
        peak = self.rng.uniform(0.35, 0.8)
        prof = peak * np.clip(1 - rr / edge, 0, 1) ** 0.7 + 0.08 * bumps + 0.12
        base = self.height[w]
        self._stamp(w, mask, base + np.maximum(prof, 0.1), Hazard.RUBBLE, Mat.RUBBLE)
        for _ in range(self.rng.integers(2, 5)):
            a = self.rng.uniform(0, 2 * np.pi)
            d = self.rng.uniform(0, radius * 0.6)
            self.block(cx + d * np.cos(a), cy + d * np.sin(a), self.rng.uniform(0.3, 0.8),
                       self.rng.uniform(0.2, 0.5), self.rng.uniform(0, np.pi),
                       self.rng.uniform(0.1, 0.3), Hazard.RUBBLE,
                       Mat.CONCRETE if self.rng.random() < 0.5 else Mat.BRICK)

    def mound(self, cx: float, cy: float, radius: float, height: float,
              slope_deg: float = 40.0, material: Mat = Mat.DIRT) -> None:
        """An embankment with flanks of ``slope_deg``; its steep parts become SLOPE hazards
        when the world is finished (flat top and toe stay traversable)."""
        w, X, Y = self.window(cx, cy, radius + self.res)
        rr = np.hypot(X, Y)
        run = height / np.tan(np.radians(slope_deg))
        prof = height * np.clip((radius - rr) / run, 0, 1)
        # round off the toe and the crest (smoothstep), keeping the flank steep
        prof = height * (3 * (prof / height) ** 2 - 2 * (prof / height) ** 3)
        mask = rr <= radius
        self.height[w][mask] += prof[mask].astype(np.float32)
        self.material[w][mask] = material

    def pole(self, cx: float, cy: float, radius: float, height: float,
             material: Mat = Mat.METAL) -> None:
        """A pole or tree trunk (POLE)."""
        w, X, Y = self.window(cx, cy, radius + self.res)
        mask = np.hypot(X, Y) <= max(radius, self.res * 0.6)
        if mask.any():
            self._stamp(w, mask, float(self.height[w][mask].max()) + height, Hazard.POLE,
                        material)

    def vegetation(self, cx: float, cy: float, radius: float, height: float,
                   material: Mat = Mat.FOLIAGE) -> None:
        """Tall vegetation: a bush or a patch of tall grass with a bumpy crown."""
        w, X, Y = self.window(cx, cy, radius * 1.4)
        rr = np.hypot(X, Y)
        edge = _blob_radius(np.arctan2(Y, X), radius, self.rng)
        mask = rr <= edge
        crown = smooth_noise(X.shape, self.rng, 0.12 / self.res)
        top = self.height[w] + height * (0.75 + 0.15 * crown) * np.sqrt(
            np.clip(1 - (rr / np.maximum(edge, 1e-6)) ** 2, 0.15, 1))
        self._stamp(w, mask, top, Hazard.VEGETATION, material)

    def flat_patch(self, cx: float, cy: float, radius: float, hazard: Hazard,
                   material: Mat, *, level: bool = False, wet_only: bool = False) -> None:
        """A flat, irregular patch: water (level=True: a flat surface), mud, fire pit, or
        (wet_only) a depression that holds water only after rain."""
        w, X, Y = self.window(cx, cy, radius * 1.4)
        mask = np.hypot(X, Y) <= _blob_radius(np.arctan2(Y, X), radius, self.rng)
        if not mask.any():
            return
        if level:
            self.height[w][mask] = np.float32(self.height[w][mask].min())
        if wet_only:
            self.wet_puddles[w] |= mask
            self.material[w][mask] = Mat.DIRT
        else:
            self._stamp(w, mask, None, hazard, material)
        if hazard == Hazard.FIRE:
            self.fires.append((cx, cy, radius, float(self.height[w][mask].mean())))

    # -- finishing --------------------------------------------------------------------
    def mark_steep(self) -> None:
        """Mark hazard-free vertices steeper than STEEP_DEG as SLOPE.

        Uses the gentler of the forward and backward differences per axis (minmod), so the
        ground at the foot of a wall is not taken for a slope; steep specks narrower than
        three cells are not slopes either.
        """
        h = self.height.astype(np.float64)

        def minmod_x(a: np.ndarray) -> np.ndarray:
            d = np.diff(a, axis=1)
            fwd = np.zeros(a.shape)
            bwd = np.zeros(a.shape)
            fwd[:, :-1] = d
            bwd[:, 1:] = d
            return np.where(fwd * bwd > 0, np.sign(fwd) * np.minimum(np.abs(fwd), np.abs(bwd)),
                            0.0)

        gx = minmod_x(h) / self.res
        gy = minmod_x(h.T).T / self.res
        steep = np.hypot(gx, gy) > np.tan(np.radians(STEEP_DEG))
        steep = ndimage.binary_opening(steep, structure=np.ones((3, 3), bool))
        self.hazard[steep & (self.hazard == Hazard.NONE)] = Hazard.SLOPE

    def finish(self, kind: str, seed: int, sun_azimuth: float) -> World:
        """Freeze into a World; checks that the route keeps its clearance from hazards."""
        self.mark_steep()
        blocked = (self.hazard != Hazard.NONE) | self.wet_puddles
        if blocked.any() and self.route_dist[blocked].min() < CLEARANCE * 0.9:
            j, i = np.unravel_index(np.argmin(np.where(blocked, self.route_dist, np.inf)),
                                    blocked.shape)
            raise RuntimeError(f"{kind} world {seed}: hazard at ({i * self.res:.2f}, "
                               f"{j * self.res:.2f}) m is too close to the route")
        bright = self.noise(6.0)
        hue = self.noise(9.0)
        tint = 1.0 + 0.10 * bright[..., None] + 0.05 * hue[..., None] * np.float32([1, 0.4, -1])
        truth = WorldTruth(height=self.height, hazard=self.hazard, material=self.material,
                           resolution=self.res, origin=np.zeros(2),
                           material_names=dict(MATERIAL_NAMES))
        wind_dir = self.rng.uniform(0, 2 * np.pi)
        return World(kind=kind, seed=seed, truth=truth, wet_puddles=self.wet_puddles,
                     fires=np.array(self.fires, dtype=np.float64).reshape(-1, 4),
                     route=self.route, tint=np.clip(tint, 0.6, 1.4).astype(np.float32),
                     sun_azimuth=sun_azimuth,
                     wind=0.5 * np.array([np.cos(wind_dir), np.sin(wind_dir)]))

