"""Self-supervised labels from footholds: which frames see which foothold (paper Sec. III-A).

Every foothold of a sortie (world frame, at touchdown) is a sample of ground the robot walked
on safely. This module decides, for every frame, which footholds it sees well enough to cut a
32x32 positive patch around their projection:

1. *Horizon* (poses only): a frame is a candidate view of a foothold if it was taken before
   the touchdown and at most ``horizon_m`` metres of travel (and, optionally, ``horizon_s``
   seconds) earlier. Travel is the horizontal arclength of the camera's trajectory, so a
   robot standing still adds no distance. Views after the touchdown (where the leg itself
   may hide the spot) are used only if ``after_m > 0`` and always rank below views before it.
2. *In view* (poses only): in front of the camera (z > ``min_depth``), and the whole
   ``patch x patch`` window around the rounded pixel inside the image.
3. *Occlusion* (measured depth, FACTS.md §5): visible if
   ``z_proj <= z_measured + max(min_tolerance, n_sigma * sigma_z_coeff * z_proj^2)``
   (D435: sigma_Z = 0.0038 z^2 m) at the rounded pixel; no measured depth -> not usable.
4. *Cap*: at most ``max_views`` visible views per foothold, so one foothold does not
   dominate; views before touchdown first, then a seeded random order among equals.

Steps 1-2 are vectorised over all (foothold, frame) pairs at once (``candidate_views``);
step 3 needs one frame's depth (``visibility``); step 4 is ``ViewCap``. ``footholds_seen``
applies steps 2-3 to every foothold in one frame, without the horizon (contact sheets).
Conventions: world frame z up; camera optical frame (x right, y down, z forward); poses
``T_world_camera`` (4, 4) float64; pixel centres at integer (u, v); a patch centred on (u, v)
spans rows ``v - patch//2 .. v + patch//2 - 1`` and the same for columns.
"""

from __future__ import annotations

import heapq
from dataclasses import asdict, dataclass

import numpy as np

from anomalynav import camera
from anomalynav.data.sortie import Sortie

#: Visibility codes returned by ``visibility``.
VISIBLE, NO_DEPTH, OCCLUDED = 0, 1, 2


@dataclass(frozen=True)
class ViewRules:
    """Which frames may give a positive patch of a foothold (see the module docstring).

    Attributes:
        horizon_m: metres of (horizontal) camera travel before the touchdown within which a
            frame is a candidate view. 3 m, as Wild Visual Navigation uses.
        horizon_s: optional limit in seconds before the touchdown (None: no time limit).
        after_m: metres of travel after the touchdown still accepted (0: none; those views
            may show the leg standing on the spot).
        min_depth: metres; the foothold must be at least this far in front of the camera.
        max_depth: optional metres; farther projections are not used (None: no limit).
        patch: patch side in pixels (the patch must lie fully inside the image).
        max_views: visible views kept per foothold (None: all).
        min_tolerance: metres, the occlusion test's minimum tolerance (4 cm).
        sigma_z_coeff: depth noise sigma_Z = sigma_z_coeff * z^2 (0.0038 for the D435).
        n_sigma: the tolerance in sigmas (3).
    """

    horizon_m: float = 3.0
    horizon_s: float | None = None
    after_m: float = 0.0
    min_depth: float = 0.3
    max_depth: float | None = None
    patch: int = 32
    max_views: int | None = 3
    min_tolerance: float = 0.04
    sigma_z_coeff: float = 0.0038
    n_sigma: float = 3.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.horizon_m) and self.horizon_m >= 0):
            raise ValueError(f"horizon_m must be >= 0, got {self.horizon_m}")
        if self.horizon_s is not None and not self.horizon_s >= 0:
            raise ValueError(f"horizon_s must be >= 0 or None, got {self.horizon_s}")
        if not self.after_m >= 0:
            raise ValueError(f"after_m must be >= 0, got {self.after_m}")
        if not self.min_depth >= 0:
            raise ValueError(f"min_depth must be >= 0, got {self.min_depth}")
        if self.max_depth is not None and not self.max_depth > self.min_depth:
            raise ValueError("max_depth must exceed min_depth")
        if self.patch < 1:
            raise ValueError(f"patch must be >= 1, got {self.patch}")
        if self.max_views is not None and self.max_views < 1:
            raise ValueError(f"max_views must be >= 1 or None, got {self.max_views}")

    def as_dict(self) -> dict[str, object]:
        """JSON-ready settings (for summaries)."""
        return asdict(self)


def occlusion_tolerance(z: np.ndarray, rules: ViewRules = ViewRules()) -> np.ndarray:
    """(N,) metres a projected depth may exceed the measured one: max(4 cm, 3 sigma_Z(z))."""
    z = np.asarray(z, dtype=np.float64)
    return np.maximum(rules.min_tolerance, rules.n_sigma * rules.sigma_z_coeff * z * z)


def visibility(z_proj: np.ndarray, z_measured: np.ndarray,
               rules: ViewRules = ViewRules()) -> np.ndarray:
    """Occlusion test (FACTS.md §5) of projected points against the measured depth.

    Args:
        z_proj: (N,) z-depth (m) of the projected footholds in the camera frame.
        z_measured: (N,) measured z-depth (m) at their pixels; 0, negative or non-finite =
            no measurement.
    Returns:
        (N,) int8 codes: ``VISIBLE`` (z_proj <= z_measured + tolerance), ``NO_DEPTH`` or
        ``OCCLUDED`` (something measured in front of the foothold).
    """
    zp = np.asarray(z_proj, dtype=np.float64)
    zm = np.asarray(z_measured, dtype=np.float64)
    out = np.full(zp.shape, NO_DEPTH, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        has = np.isfinite(zm) & (zm > 0)
    tol = occlusion_tolerance(zp, rules)
    out[has & (zp <= zm + tol)] = VISIBLE
    out[has & ~(zp <= zm + tol)] = OCCLUDED
    return out


def footholds_seen(sortie: Sortie, i: int, depth: np.ndarray | None = None, *,
                   rules: ViewRules = ViewRules(), margin: int = 0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Footholds that frame i sees, whatever their touchdown time (contact sheets).

    Seen: in front of the camera (``rules.min_depth`` < z, and z <= ``rules.max_depth``
    if set), the rounded pixel at least ``margin`` pixels inside the image, and
    ``VISIBLE`` by the occlusion test (``visibility`` with ``rules``).

    Args:
        sortie: the sortie; i: frame position in it.
        depth: (H, W) float32 measured depth (m) of frame i (read from disk when None).
        rules: the view rules (the horizon, patch and cap are not used here).
        margin: pixels.
    Returns:
        (K,) indices into ``sortie.footholds`` and (K, 2) float64 pixel coordinates (u, v).
    """
    if depth is None:
        depth = sortie.frame(i).depth
    p_cam = camera.transform(camera.invert(sortie.poses[i]), sortie.footholds.xyz)
    uv, z = camera.project(p_cam, sortie.K)
    ok = z > rules.min_depth
    if rules.max_depth is not None:
        ok &= z <= rules.max_depth
    uv = np.where(ok[:, None], uv, -1.0)
    u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    ok &= ((u >= margin) & (u < sortie.width - margin)
           & (v >= margin) & (v < sortie.height - margin))
    idx = np.flatnonzero(ok)
    measured = depth[v[idx].astype(np.intp), u[idx].astype(np.intp)]
    seen = idx[visibility(z[idx], measured, rules) == VISIBLE]
    return seen, uv[seen]


def trajectory_travel(poses: np.ndarray) -> np.ndarray:
    """(N,) float64 cumulative horizontal distance (m) the camera travelled, frame by frame.

    ``poses``: (N, 4, 4) T_world_camera in time order.
    """
    xy = np.asarray(poses, dtype=np.float64)[:, :2, 3]
    if len(xy) == 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


@dataclass(frozen=True, eq=False)
class Views:
    """Candidate (foothold, frame) views that pass the horizon; arrays of length P.

    Attributes:
        foothold: (P,) intp index into the footholds.
        frame: (P,) intp position of the frame in the sortie (0..N-1, not its file number).
        uv: (P, 2) float64 projected pixel coordinates (u, v).
        u, v: (P,) intp rounded pixel (the patch centre).
        z: (P,) float64 projected z-depth (m), camera frame.
        travel: (P,) float64 metres of travel from the frame to the touchdown (< 0 after it).
        before: (P,) bool, frame taken at or before the touchdown.
        in_view: (P,) bool, in front of the camera and the patch inside the image.
    """

    foothold: np.ndarray
    frame: np.ndarray
    uv: np.ndarray
    u: np.ndarray
    v: np.ndarray
    z: np.ndarray
    travel: np.ndarray
    before: np.ndarray
    in_view: np.ndarray

    def __len__(self) -> int:
        return len(self.foothold)

    def subset(self, index: np.ndarray) -> Views:
        """The views at ``index`` (indices or boolean mask)."""
        return Views(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})


def _ranges(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated ranges [lo_i, hi_i) as (owner i, value) arrays, vectorised."""
    n = np.maximum(hi - lo, 0)
    owner = np.repeat(np.arange(len(lo)), n)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
    return owner, start + np.arange(int(n.sum()))


def candidate_views(poses: np.ndarray, stamps: np.ndarray, K: np.ndarray, width: int,
                    height: int, foothold_xyz: np.ndarray, foothold_stamp: np.ndarray,
                    rules: ViewRules = ViewRules()) -> Views:
    """All (foothold, frame) pairs within the horizon, projected, with their in-view flag.

    Args:
        poses: (N, 4, 4) float64 T_world_camera per frame.
        stamps: (N,) float64 frame times (s), non-decreasing (the sortie's frame order).
        K: (3, 3) intrinsics; width, height: image size in pixels.
        foothold_xyz: (M, 3) float64 world points (m); foothold_stamp: (M,) touchdown times.
    Returns:
        ``Views`` sorted by frame, then foothold. Pairs outside the horizon are not listed;
        ``in_view`` marks those in front of the camera with the patch inside the image.
    """
    poses = np.asarray(poses, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64)
    xyz = np.asarray(foothold_xyz, dtype=np.float64).reshape(-1, 3)
    tf = np.asarray(foothold_stamp, dtype=np.float64).reshape(-1)
    if len(poses) != len(stamps) or len(xyz) != len(tf):
        raise ValueError("poses/stamps or foothold xyz/stamp differ in length")
    if len(stamps) > 1 and np.any(np.diff(stamps) < 0):
        raise ValueError("frame stamps must be non-decreasing")
    travel = trajectory_travel(poses)
    if len(stamps) == 0 or len(tf) == 0:
        e = np.zeros(0, dtype=np.intp)
        z = np.zeros(0)
        return Views(e, e, np.zeros((0, 2)), e, e, z, z, np.zeros(0, bool), np.zeros(0, bool))
    s_touch = np.interp(tf, stamps, travel)

    # Frames before (or at) touchdown: k < k_end; within horizon_m (and horizon_s): k >= k_lo.
    k_end = np.searchsorted(stamps, tf, side="right")
    k_lo = np.searchsorted(travel, s_touch - rules.horizon_m, side="left")
    if rules.horizon_s is not None:
        k_lo = np.maximum(k_lo, np.searchsorted(stamps, tf - rules.horizon_s, side="left"))
    # A touchdown more than a frame interval after the last frame (a camera topic that
    # ended early, --max-frames) has no known travel: interp would clamp it to the last
    # frame's, and every frame of the last 3 m would seem to precede it.
    late = tf > stamps[-1] + (float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0)
    k_lo = np.where(late, k_end, k_lo)
    owners, frames = _ranges(k_lo, k_end)
    if rules.after_m > 0:
        k_after = np.where(late, 0, np.searchsorted(travel, s_touch + rules.after_m,
                                                    side="right"))
        o2, f2 = _ranges(k_end, np.maximum(k_after, k_end))
        owners, frames = np.concatenate([owners, o2]), np.concatenate([frames, f2])
    order = np.lexsort((owners, frames))
    f_idx, k_idx = owners[order].astype(np.intp), frames[order].astype(np.intp)

    R = poses[k_idx, :3, :3]
    t = poses[k_idx, :3, 3]
    p_cam = np.einsum("pji,pj->pi", R, xyz[f_idx] - t)  # R^T (p_w - t)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p_cam[:, 0] / z + K[0, 2],
                       K[1, 1] * p_cam[:, 1] / z + K[1, 2]], axis=1)
    in_front = z > rules.min_depth
    if rules.max_depth is not None:
        in_front &= z <= rules.max_depth
    uv_safe = np.where(in_front[:, None] & np.isfinite(uv), uv, -1e9)
    u = np.rint(uv_safe[:, 0]).clip(-1e9, 1e9)
    v = np.rint(uv_safe[:, 1]).clip(-1e9, 1e9)
    half = rules.patch // 2
    inside = ((u - half >= 0) & (u - half + rules.patch <= width)
              & (v - half >= 0) & (v - half + rules.patch <= height))
    in_view = in_front & inside
    u = np.where(in_view, u, -1).astype(np.intp)
    v = np.where(in_view, v, -1).astype(np.intp)
    return Views(foothold=f_idx, frame=k_idx, uv=uv, u=u, v=v, z=z,
                 travel=s_touch[f_idx] - travel[k_idx], before=k_idx < k_end[f_idx],
                 in_view=in_view)


def view_priority(views: Views, seed: int = 0) -> np.ndarray:
    """(P,) float64 rank keys (lower = preferred): before-touchdown views first, then random.

    Deterministic for a seed and the same views.
    """
    key = np.random.default_rng([seed, 0x5EE]).random(len(views))
    return np.where(views.before, key, 1.0 + key)


class ViewCap:
    """Keep at most ``max_views`` visible views per foothold, the lowest priority keys first.

    Views arrive frame by frame (``offer``); an offered view is kept if its foothold has room
    or it outranks one already kept, which is then dropped (``offer`` returns the dropped
    item so its patch can be freed). ``kept()`` gives the survivors. Memory is bounded by
    footholds x max_views items.
    """

    def __init__(self, max_views: int | None) -> None:
        self.max_views = max_views
        self._heaps: dict[int, list[tuple[float, int, object]]] = {}
        self._n = 0

    def offer(self, foothold: int, key: float, item: object) -> tuple[bool, object | None]:
        """Offer a view; returns (kept, dropped item or None)."""
        heap = self._heaps.setdefault(int(foothold), [])
        entry = (-float(key), self._n, item)  # max-heap on key via negation
        self._n += 1
        if self.max_views is None or len(heap) < self.max_views:
            heapq.heappush(heap, entry)
            return True, None
        if -heap[0][0] <= key:
            return False, item
        dropped = heapq.heapreplace(heap, entry)
        return True, dropped[2]

    def kept(self) -> list[object]:
        """Every kept item, ordered by foothold then key."""
        out = []
        for f in sorted(self._heaps):
            out.extend(item for _k, _n, item in sorted(self._heaps[f], key=lambda e: -e[0]))
        return out
