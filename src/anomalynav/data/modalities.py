"""Input modalities of the paper (RGB, D, G, N, A) and how they are stacked for the networks.

Raw values (colour, z-depth, gravity-aligned points and normals) are kept as they are
stored in the ANNA dataset; ``stack`` scales them exactly as the authors' loader did, so
models trained on ANNA patches run on frames computed by this package. ``Preprocessing``
records all of it (modalities, scaling, FALS normal settings) for a model file, and turns a
raw frame into the network input exactly as the model's training patches were made.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields
from typing import Any

import numba
import numpy as np

from anomalynav.camera import ray_axes
from anomalynav.cores import current_threads
from anomalynav.data.depthclean import speckles_filled
from anomalynav.errors import InputError
from anomalynav.jsonfile import finite_number

#: Modalities in canonical stack order, with their channel counts.
CHANNELS: dict[str, int] = {"RGB": 3, "D": 1, "G": 2, "N": 2, "A": 1}
CHANNEL_NAMES: dict[str, tuple[str, ...]] = {
    "RGB": ("R", "G", "B"),
    "D": ("depth",),
    "G": ("g_horz", "g_vert"),
    "N": ("n_horz", "n_vert"),
    "A": ("angle",),
}
#: Depth and gravity-aligned distances are divided by this (metres) before the network.
DEPTH_SCALE_M = 10.0
#: Physical range of raw values: a depth or a point coordinate beyond this many metres, or a
#: normal component beyond 1 (unit vectors; a little rounding allowed), is not a measurement
#: and is treated like NaN: invalid, then 0. Huge finite values would otherwise overflow the
#: networks (a 1e30 depth gives an infinite score).
MAX_RANGE_M = 1000.0
MAX_NORMAL_COMPONENT = 1.0 + 1e-3
#: RGB values are multiplied by this (8-bit colour to [0, 1]).
RGB_SCALE = 1 / 255
#: Scaled G channels are kept where G_HORZ_MIN <= horz <= G_HORZ_MAX and vert <= G_VERT_MAX
#: (beyond 10 m from the camera or 10 m above it), else 0, as the ANNA loader did.
G_HORZ_MIN, G_HORZ_MAX, G_VERT_MAX = 0.0, 1.0, 1.0
#: A = atan2(n_vert, n_horz) divided by this, in [-1, 1].
ANGLE_SCALE = math.pi


@dataclass(frozen=True)
class ModalitySet:
    """An ordered set of modalities, e.g. ``RGB+G+N``; always in canonical order."""

    names: tuple[str, ...]

    @classmethod
    def parse(cls, spec: str | ModalitySet) -> ModalitySet:
        """Parse ``"RGB+G+N"`` (any order, case-insensitive); raise InputError if unknown."""
        if isinstance(spec, ModalitySet):
            return spec
        parts = [p.strip().upper() for p in str(spec).split("+") if p.strip()]
        unknown = [p for p in parts if p not in CHANNELS]
        if not parts or unknown:
            raise InputError(
                f"unknown modality {'+'.join(unknown) or repr(spec)!s} in {spec!r}; "
                f"choose from {', '.join(CHANNELS)} joined by '+', e.g. RGB+G+N")
        if len(set(parts)) != len(parts):
            raise InputError(f"modality listed twice in {spec!r}")
        return cls(tuple(m for m in CHANNELS if m in parts))

    @property
    def n_channels(self) -> int:
        """Number of stacked channels."""
        return sum(CHANNELS[m] for m in self.names)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Name of every stacked channel, in order."""
        return tuple(c for m in self.names for c in CHANNEL_NAMES[m])

    @property
    def needs_geometry(self) -> bool:
        """Whether any channel comes from depth."""
        return any(m != "RGB" for m in self.names)

    def __str__(self) -> str:
        return "+".join(self.names)


def _horz_vert(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (..., 3) gravity-frame vectors into horizontal norm and vertical component."""
    v = np.asarray(v, dtype=np.float32)
    return np.hypot(v[..., 0], v[..., 1]), v[..., 2]


def stack(modalities: str | ModalitySet, *, rgb: np.ndarray | None = None,
          depth: np.ndarray | None = None, points: np.ndarray | None = None,
          normals: np.ndarray | None = None) -> np.ndarray:
    """Stack raw values into the network input, scaled as the ANNA loader did.

    Args:
        rgb: (..., H, W, 3) uint8 in R,G,B order.
        depth: (..., H, W) float32 z-depth in metres, 0 = invalid.
        points: (..., H, W, 3) float32 gravity-aligned camera-centred points, metres.
        normals: (..., H, W, 3) float32 gravity-aligned unit normals towards the camera.
    Returns:
        (..., C, H, W) float32, channels in canonical order; only the raw arrays the
        modality set needs are required. Raw values outside their physical range
        (``invalid_raw``: NaN, inf, a 1e30 depth) are invalid and become 0.
    """
    ms = ModalitySet.parse(modalities)
    names = set(ms.names)
    if depth is not None and "D" in names:
        depth = _valid_only("depth", depth)
    if points is not None and "G" in names:
        points = _valid_only("points", points)
    if normals is not None and names & {"N", "A"}:
        normals = _valid_only("normals", normals)
    needed = {"RGB": rgb, "D": depth, "G": points, "N": normals, "A": normals}
    for m in ms.names:
        if needed[m] is None:
            raise ValueError(f"modality {m} needs its raw array")
    base = np.shape(needed[ms.names[0]])
    lead_hw = base if ms.names[0] == "D" else base[:-1]
    out = np.empty((*lead_hw[:-2], ms.n_channels, *lead_hw[-2:]), dtype=np.float32)
    k = 0
    for m in ms.names:
        if m == "RGB":
            for c in range(3):
                np.multiply(rgb[..., c], np.float32(RGB_SCALE), out=out[..., k + c, :, :],
                            dtype=np.float32)
        elif m == "D":
            np.divide(depth, np.float32(DEPTH_SCALE_M), out=out[..., k, :, :],
                      dtype=np.float32)
        elif m == "G":
            horz, vert = _horz_vert(points)
            horz, vert = horz / np.float32(DEPTH_SCALE_M), vert / np.float32(DEPTH_SCALE_M)
            keep = (horz <= G_HORZ_MAX) & (horz >= G_HORZ_MIN) & (vert <= G_VERT_MAX)
            np.multiply(horz, keep, out=out[..., k, :, :])
            np.multiply(vert, keep, out=out[..., k + 1, :, :])
        elif m == "N":
            horz, vert = _horz_vert(normals)
            out[..., k, :, :] = horz
            out[..., k + 1, :, :] = vert
        else:  # "A"
            horz, vert = _horz_vert(normals)
            np.divide(np.arctan2(vert, horz), np.float32(ANGLE_SCALE), out=out[..., k, :, :])
        k += CHANNELS[m]
    if not np.isfinite(out).all():
        np.nan_to_num(out, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    return out


# --------------------------------------------------------------------------------------------
# Geometry per frame: gravity-aligned points (G) and FALS normals (N, A)
# --------------------------------------------------------------------------------------------

#: Default FALS window (pixels, odd). FACTS.md §3: with D435 noise at 848x480, 11-21 px gives
#: ~5-1.5 deg of normal noise at 2 m; 15 px gives ~2.8 deg.
DEFAULT_WINDOW = 15
#: Largest FALS window accepted (pixels): wider windows smooth away every obstacle.
MAX_WINDOW = 255
#: Default depth-jump threshold: two 4-neighbours whose depths differ by more than this
#: factor (z_far > (1 + max_jump) z_near) are taken to lie on different surfaces.
DEFAULT_MAX_JUMP = 0.25
#: A window whose valid pixels are nearly collinear cannot fix a plane: its (u, v) covariance
#: determinant must reach this share of a full window's.
_MIN_DET_SHARE = 0.05


def _rotation(R_oc: np.ndarray) -> np.ndarray:
    R = np.ascontiguousarray(R_oc, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R_oc must be a finite 3x3 rotation, got shape {R.shape}")
    return R


def invalid_raw(kind: str, values: np.ndarray) -> np.ndarray:
    """Bool mask of raw values outside their physical range (NaN and inf included).

    ``kind``: ``"depth"`` (valid: 0 <= z <= MAX_RANGE_M; 0 itself means "no return"),
    ``"points"`` (|coordinate| <= MAX_RANGE_M) or ``"normals"`` (|component| <= 1).
    """
    limit = {"depth": MAX_RANGE_M, "points": MAX_RANGE_M,
             "normals": MAX_NORMAL_COMPONENT}[kind]
    with np.errstate(invalid="ignore"):
        ok = (values >= 0) & (values <= limit) if kind == "depth" else np.abs(values) <= limit
    return ~ok


def _valid_only(kind: str, values: np.ndarray) -> np.ndarray:
    """``values`` with the entries outside their physical range set to 0 (a copy if any);
    for points and normals the whole vector of a pixel with one bad component."""
    limit = MAX_RANGE_M if kind != "normals" else MAX_NORMAL_COMPONENT
    lo, hi = float(np.min(values)), float(np.max(values))  # NaN fails both tests below
    if (lo >= 0 if kind == "depth" else lo >= -limit) and hi <= limit:
        return values  # the usual case: one pass, no temporaries
    bad = invalid_raw(kind, values)
    if kind != "depth":
        bad = bad.any(axis=-1, keepdims=True)
    return np.where(bad, np.float32(0.0), values) if bad.any() else values


def _depth_and_mask(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 depth with invalid set to 0, and the (H, W) bool mask of valid depth.

    Invalid: not finite, not positive, or beyond ``MAX_RANGE_M``.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = (d > 0) & (d <= MAX_RANGE_M)
    return np.where(valid, d, np.float32(0.0)), valid


def gravity_points(depth: np.ndarray, K: np.ndarray, R_oc: np.ndarray) -> np.ndarray:
    """Back-project z-depth and rotate it into the gravity-aligned odometry frame (ANNA depth_3d).

    ``p = R_oc K^-1 [u, v, 1]^T d`` (paper eq. 4): camera-centred, rotation only.

    Args:
        depth: (H, W) float32 z-depth in metres; 0 (or NaN/inf/negative) = invalid.
        K: 3x3 camera matrix (no skew) of the depth image.
        R_oc: 3x3 rotation taking optical-frame vectors (x right, y down, z forward) into the
            gravity-aligned odometry frame (z up).
    Returns:
        (H, W, 3) float32 points in metres, gravity frame, camera at the origin; 0 where the
        depth is invalid. ``p[..., 2]`` is the height relative to the camera (negative below).
    """
    d, _ = _depth_and_mask(depth)
    R = _rotation(R_oc)
    x, y = ray_axes(K, *d.shape)
    x32, y32 = x.astype(np.float32), y.astype(np.float32)
    out = np.empty((*d.shape, 3), dtype=np.float32)
    for k in range(3):
        # Rotated ray R q, q = [x, y, 1], built separably; then scaled by the z-depth.
        row = (np.float32(R[k, 1]) * y32 + np.float32(R[k, 2]))[:, None]
        np.multiply(np.float32(R[k, 0]) * x32[None, :] + row, d, out=out[..., k])
    return out


def fals_normals(depth: np.ndarray, K: np.ndarray, R_oc: np.ndarray,
                 window: int = DEFAULT_WINDOW, min_valid_fraction: float = 0.5,
                 max_jump: float = DEFAULT_MAX_JUMP) -> tuple[np.ndarray, np.ndarray]:
    """Surface normals by FALS (Badino et al., ICRA 2011) with masked box filters, O(1)/pixel.

    Method. On a plane ``n~ . p = 1`` seen through rays ``q = [x, y, 1]`` (x = (u-cx)/fx,
    y = (v-cy)/fy) the inverse depth ``w = 1/z = n~ . q`` is affine in (u, v). Per pixel we fit
    ``w = w0 + gu (u-u0) + gv (v-v0)`` by least squares over the valid pixels of the
    ``window x window`` neighbourhood and read off ``n~ = [fx gu, fy gv, w0 - gu (u0-cx) -
    gv (v0-cy)]``. This is FALS's normal equation ``M n~ = b`` (M = sum m q q^T,
    b = sum m q w) solved in centred pixel coordinates: the 2x2 (u, v) covariance of a window
    is ~(N^2-1)/12 I, condition ~1, instead of FALS's M (~1e4 at 15 px, ~1e5 at 5 px). The
    residual is in inverse depth, which for stereo has depth-independent noise (sigma_z ~ z^2),
    so the unweighted fit is the right one (FALS weights by 1/|q|^2, nearly constant in a
    window). Holes: nine masked window sums (count, u, v, uu, uv, vv, w, uw, vw; zero outside
    the image), kept as running sums: each row's sums along the row from a prefix sum, the
    window's as a running column sum over the last ``window`` rows, so the cost does not
    depend on the window and no (9, H, W) array is made; one numba pass per band of
    ``BAND_ROWS`` rows, the bands on ``cores.current_threads()`` threads (fixed bands: the
    result does not depend on the thread count). The sums are float64 because the centred
    moments are small differences of large sums (~1e-5 relative): float32 sums give up to
    0.2 deg error on noise-free planes at 15 px (measured), float64 ~1e-4 deg.
    ~14 ms at 848x480 on one core.

    A normal is invalid (zero) where: the pixel's depth is invalid; fewer than
    ``min_valid_fraction`` of the window's pixels have depth (outside the image counts as
    missing); the valid pixels are nearly collinear; or the window contains a depth jump,
    i.e. a pair of 4-neighbours with ``z_far > (1 + max_jump) z_near`` (neighbours across
    up to ``window // 2`` missing pixels: the holes a stereo camera leaves between the two
    surfaces of an occlusion edge must not hide it). A per-pair ratio is
    used, not the window's depth range, because a ground plane near the horizon legitimately
    spans a large depth range in one window (adjacent pixels on the ground differ by
    ~z / (fy h), ~5 % at 10 m for a camera 0.5 m high), and D435 noise on the ratio of two
    neighbours is ~0.54 % per metre of range (FACTS.md §4; ~5 % at 10 m): 0.25 keeps both
    (4-5 sigma at 10 m) while catching occlusion edges (e.g. 2 m in front of 3 m is 0.5).
    Smaller steps are not flagged; their windows give blended normals.

    Args:
        depth: (H, W) float32 z-depth in metres; 0 (or NaN/inf/negative) = invalid.
        K: 3x3 camera matrix (no skew).
        R_oc: 3x3 rotation optical frame -> gravity-aligned odometry frame.
        window: odd window side in pixels (default 15, for 848x480 D435 data; 11-21 suits it).
        min_valid_fraction: share of the window area (window^2) that must have valid depth.
        max_jump: relative depth jump between neighbours treated as a discontinuity.
    Returns:
        normals: (H, W, 3) float32 unit normals in the gravity-aligned frame, oriented towards
            the camera (n . p < 0 for the pixel's point p); 0 where invalid.
        valid: (H, W) bool.
    """
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd integer >= 3, got {window}")
    if not 0.0 < min_valid_fraction <= 1.0:
        raise ValueError(f"min_valid_fraction must be in (0, 1], got {min_valid_fraction}")
    if max_jump <= 0.0:
        raise ValueError(f"max_jump must be > 0, got {max_jump}")
    d, _ = _depth_and_mask(depth)
    R = _rotation(R_oc)
    H, W = d.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])

    ratio, full_var = 1.0 + float(max_jump), (window * window - 1) / 12.0
    out = np.empty((H, W, 3), dtype=np.float32)
    ok = np.empty((H, W), dtype=np.bool_)

    def band(r0: int) -> None:
        _fals_band(d, ratio, window, min_valid_fraction * window * window - 1e-6,
                   _MIN_DET_SHARE * full_var * full_var, (fx, fy, cx, cy), R,
                   (r0, min(r0 + BAND_ROWS, H)), out, ok)

    starts = range(0, H, BAND_ROWS)
    threads = min(current_threads(), len(starts))
    if threads > 1:
        with ThreadPoolExecutor(threads, thread_name_prefix="fals") as pool:
            list(pool.map(band, starts))
    else:
        for r0 in starts:
            band(r0)
    return out, ok


#: Rows of one FALS band: the unit of its parallel work (each band starts its running
#: window sums afresh, ``window - 1`` rows of extra work).
BAND_ROWS = 120


@numba.njit(cache=True, nogil=True)
def _apart(z1: float, z2: float, ratio: float) -> bool:
    """Two depths (0 = none) on different surfaces: both valid, one beyond ratio x the other."""
    return (z1 > 0.0) & (z2 > 0.0) & ((z1 > ratio * z2) | (z2 > ratio * z1))


@numba.njit(cache=True, nogil=True)
def _next_valid(d: np.ndarray, y: int, x: int, dy: int, dx: int, reach: int) -> float:
    """The depth of the first valid pixel from (y, x) in the direction (dy, dx), at most
    ``reach`` pixels away; 0 if there is none (holes or the image's edge)."""
    H, W = d.shape
    for k in range(1, reach + 1):
        yy, xx = y + k * dy, x + k * dx
        if yy < 0 or yy >= H or xx < 0 or xx >= W:
            return 0.0
        if d[yy, xx] > 0.0:
            return d[yy, xx]
    return 0.0


@numba.njit(cache=True, nogil=True)
def _row_sums(d: np.ndarray, ratio: float, y: int, r: int, prefix: np.ndarray,
              out: np.ndarray) -> None:
    """out[j] = the (count, u, v, uu, uv, vv, w, uw, vw, jump) terms of row y summed over
    columns j-r..j+r (zero outside the image); u, v pixel coordinates centred on the image,
    w = 1/z, jump = 1 where the pixel and the next valid pixel left, right, up or down of it
    (across up to r holes: a stereo camera's occlusion shadow lies between the two surfaces
    of an edge) lie apart. ``prefix``: (W + 1, 10) scratch."""
    H, W = d.shape
    uc, vc = 0.5 * (W - 1), 0.5 * (H - 1)
    dv = y - vc
    prefix[0, :] = 0.0
    for x in range(W):
        z = d[y, x]
        if z > 0.0:
            # the 4-neighbours, read directly where they are valid (the common case)
            left = d[y, x - 1] if x > 0 else 0.0
            right = d[y, x + 1] if x + 1 < W else 0.0
            up = d[y - 1, x] if y > 0 else 0.0
            down = d[y + 1, x] if y + 1 < H else 0.0
            if left <= 0.0:
                left = _next_valid(d, y, x, 0, -1, r)
            if right <= 0.0:
                right = _next_valid(d, y, x, 0, 1, r)
            if up <= 0.0:
                up = _next_valid(d, y, x, -1, 0, r)
            if down <= 0.0:
                down = _next_valid(d, y, x, 1, 0, r)
            jump = 1.0 if (_apart(z, left, ratio) | _apart(z, right, ratio)
                           | _apart(z, up, ratio) | _apart(z, down, ratio)) else 0.0
            du, w = x - uc, 1.0 / z
            t = (1.0, du, dv, du * du, du * dv, dv * dv, w, w * du, w * dv, jump)
            for k in range(10):
                prefix[x + 1, k] = prefix[x, k] + t[k]
        else:
            prefix[x + 1, :] = prefix[x, :]
    for j in range(W):
        lo, hi = max(j - r, 0), min(j + r + 1, W)
        for k in range(10):
            out[j, k] = prefix[hi, k] - prefix[lo, k]


@numba.njit(cache=True, nogil=True)
def _fals_band(d: np.ndarray, ratio: float, window: int, min_count: float, min_det: float,
               camera: tuple[float, float, float, float], R: np.ndarray,
               rows: tuple[int, int], out: np.ndarray, ok: np.ndarray) -> None:
    """Normals of rows [rows[0], rows[1]): running window sums, then per pixel the centred
    moments, the 2x2 solve for the inverse-depth gradient and the unit normal."""
    H, W = d.shape
    fx, fy, cx, cy = camera
    r0, r1 = rows
    r = window // 2
    uc, vc = 0.5 * (W - 1), 0.5 * (H - 1)
    ring = np.zeros((window, W, 10))  # row sums of the window's rows, slot y % window
    prefix = np.empty((W + 1, 10))
    col = np.zeros((W, 10))
    for y in range(max(r0 - r, 0), min(r0 + r, H)):
        _row_sums(d, ratio, y, r, prefix, ring[y % window])
        col += ring[y % window]
    for i in range(r0, r1):
        if i + r < H:
            slot = ring[(i + r) % window]
            _row_sums(d, ratio, i + r, r, prefix, slot)
            col += slot
        dv = i - vc
        for j in range(W):
            out[i, j, 0] = 0.0
            out[i, j, 1] = 0.0
            out[i, j, 2] = 0.0
            ok[i, j] = False
            s = col[j, 0]
            if d[i, j] <= 0.0 or col[j, 9] > 0.5 or s < min_count:
                continue
            inv = 1.0 / s
            mu = col[j, 1] * inv
            mv = col[j, 2] * inv
            mw = col[j, 6] * inv
            cuu = col[j, 3] * inv - mu * mu
            cuv = col[j, 4] * inv - mu * mv
            cvv = col[j, 5] * inv - mv * mv
            cuw = col[j, 7] * inv - mu * mw
            cvw = col[j, 8] * inv - mv * mw
            det = cuu * cvv - cuv * cuv
            if det <= min_det:
                continue  # valid pixels (nearly) collinear: no plane
            inv_det = 1.0 / det
            gu = (cvv * cuw - cuv * cvw) * inv_det
            gv = (cuu * cvw - cuv * cuw) * inv_det
            w0 = mw + gu * (j - uc - mu) + gv * (dv - mv)  # fitted 1/z at this pixel
            if w0 <= 0.0:
                continue  # fitted plane not in front of the camera
            # n~ = [fx gu, fy gv, c] with n~ . q = 1/z on the plane; it points away from the
            # camera (n~ . q > 0), so the normal towards it is -n~ / |n~|.
            nx = fx * gu
            ny = fy * gv
            nz = w0 - gu * (j - cx) - gv * (i - cy)
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if not norm > 0.0:
                continue
            scale = -1.0 / norm
            nx, ny, nz = nx * scale, ny * scale, nz * scale
            for k in range(3):
                out[i, j, k] = R[k, 0] * nx + R[k, 1] * ny + R[k, 2] * nz
            ok[i, j] = True
        if i - r >= 0:
            col -= ring[(i - r) % window]


@dataclass(frozen=True, eq=False)
class FrameGeometry:
    """Raw geometry of one depth frame (see ``frame_geometry``).

    Attributes:
        points: (H, W, 3) float32 gravity-aligned camera-centred points, metres; 0 if invalid.
        normals: (H, W, 3) float32 gravity-aligned unit normals towards the camera; 0 if invalid.
        valid_depth: (H, W) bool, depth present (finite, > 0).
        valid_normals: (H, W) bool, FALS normal valid (implies ``valid_depth``).
    """

    points: np.ndarray
    normals: np.ndarray
    valid_depth: np.ndarray
    valid_normals: np.ndarray


def frame_geometry(depth: np.ndarray, K: np.ndarray, R_oc: np.ndarray,
                   window: int = DEFAULT_WINDOW, *, min_valid_fraction: float = 0.5,
                   max_jump: float = DEFAULT_MAX_JUMP) -> FrameGeometry:
    """Points and FALS normals of a (H, W) float32 z-depth frame (metres, 0 = invalid).

    ``K``: 3x3 camera matrix; ``R_oc``: 3x3 optical -> gravity-aligned rotation. Other
    arguments as in ``fals_normals``.
    """
    _, valid_depth = _depth_and_mask(depth)
    points = gravity_points(depth, K, R_oc)
    normals, valid_normals = fals_normals(depth, K, R_oc, window, min_valid_fraction, max_jump)
    return FrameGeometry(points, normals, valid_depth, valid_normals)


def frame_stack(modalities: str | ModalitySet, rgb: np.ndarray | None,
                depth: np.ndarray | None, K: np.ndarray | None, R_oc: np.ndarray | None,
                window: int = DEFAULT_WINDOW, *, min_valid_fraction: float = 0.5,
                max_jump: float = DEFAULT_MAX_JUMP) -> tuple[np.ndarray, np.ndarray]:
    """Network input for a whole frame, scaled as ``stack`` does for patches.

    Args:
        modalities: e.g. ``"RGB+G+N"``.
        rgb: (H, W, 3) uint8 R,G,B (needed for RGB only).
        depth: (H, W) float32 z-depth, metres, 0 = invalid (needed for D, G, N, A).
        K: 3x3 camera matrix of the depth image (needed for G, N, A).
        R_oc: 3x3 optical -> gravity-aligned rotation (needed for G, N, A).
        window, min_valid_fraction, max_jump: FALS settings (``fals_normals``); normals are
            only computed when N or A is requested.
    Returns:
        stack: (C, H, W) float32, channels in canonical order, never NaN. Depth-derived
            channels are 0 where their input is invalid (D, G: no depth; N, A: no normal);
            RGB is kept everywhere.
        valid: (H, W) bool, AND of what the requested modalities need: all True for RGB
            only; depth valid for D and G; normal valid for N and A.
    """
    ms = ModalitySet.parse(modalities)
    names = set(ms.names)
    geo = names - {"RGB"}
    if geo and depth is None:
        raise ValueError(f"modalities {ms} need a depth image")
    if geo - {"D"} and (K is None or R_oc is None):
        raise ValueError(f"modalities {ms} need K and R_oc")
    if "RGB" in names and rgb is None:
        raise ValueError(f"modalities {ms} need an RGB image")
    if depth is not None:
        shape = np.shape(depth)
    elif rgb is not None:
        shape = np.shape(rgb)[:2]
    else:
        raise ValueError("frame_stack needs an RGB or a depth image")
    if "RGB" in names and np.shape(rgb) != (*shape, 3):
        raise ValueError(f"rgb has shape {np.shape(rgb)}, expected {(*shape, 3)}")

    valid = np.ones(shape[:2], dtype=bool)
    d = points = normals = None
    if geo:
        d, valid_depth = _depth_and_mask(depth)
        valid &= valid_depth
    if "G" in names:
        points = gravity_points(d, K, R_oc)
    if names & {"N", "A"}:
        normals, valid_normals = fals_normals(d, K, R_oc, window, min_valid_fraction, max_jump)
        valid &= valid_normals
    out = stack(ms, rgb=rgb, depth=d, points=points, normals=normals)
    return out, valid


#: Scaling of this package, fixed (the ANNA loader's): a model file recording other values is
#: refused rather than misread.
_FIXED_SCALING: dict[str, float] = {
    "rgb_scale": RGB_SCALE, "depth_scale_m": DEPTH_SCALE_M, "g_horz_min": G_HORZ_MIN,
    "g_horz_max": G_HORZ_MAX, "g_vert_max": G_VERT_MAX, "angle_scale": ANGLE_SCALE,
    "max_range_m": MAX_RANGE_M, "max_normal_component": MAX_NORMAL_COMPONENT}


@dataclass(frozen=True)
class Preprocessing:
    """How a raw frame becomes the network input; what model.json records as ``preprocessing``.

    ``modalities`` and the FALS normal settings (``normals_window`` px, odd;
    ``normals_min_valid_fraction``; ``normals_max_jump``; see ``fals_normals``) are applied
    by ``frame_input``, after the depth's speckles are filled when ``fill_speckles``
    (``data.depthclean.speckles_filled``, as ``extract`` cuts patches; model files written
    before it have no such key and are read with False, as they were trained).
    The scaling fields state the fixed scaling of ``stack`` (RGB x
    ``rgb_scale``; D and G / ``depth_scale_m`` metres; G kept inside the ``g_*`` limits;
    A = atan2 / ``angle_scale``; raw values beyond ``max_range_m`` / ``max_normal_component``
    invalid); other values are refused. Validated once, here (InputError).
    """

    modalities: ModalitySet
    normals_window: int = DEFAULT_WINDOW
    normals_min_valid_fraction: float = 0.5
    normals_max_jump: float = DEFAULT_MAX_JUMP
    fill_speckles: bool = True
    rgb_scale: float = RGB_SCALE
    depth_scale_m: float = DEPTH_SCALE_M
    g_horz_min: float = G_HORZ_MIN
    g_horz_max: float = G_HORZ_MAX
    g_vert_max: float = G_VERT_MAX
    angle_scale: float = ANGLE_SCALE
    max_range_m: float = MAX_RANGE_M
    max_normal_component: float = MAX_NORMAL_COMPONENT

    def __post_init__(self) -> None:
        object.__setattr__(self, "modalities", ModalitySet.parse(self.modalities))
        w = self.normals_window
        if (isinstance(w, bool) or not isinstance(w, int | np.integer)
                or not 3 <= w <= MAX_WINDOW or w % 2 == 0):
            raise InputError(f"preprocessing.normals_window must be an odd integer from 3 to "
                             f"{MAX_WINDOW}, got {w!r}")
        object.__setattr__(self, "normals_window", int(w))
        frac = finite_number(self.normals_min_valid_fraction,
                             "preprocessing.normals_min_valid_fraction")
        if not 0.0 < frac <= 1.0:
            raise InputError(f"preprocessing.normals_min_valid_fraction must be in (0, 1], "
                             f"got {frac}")
        if finite_number(self.normals_max_jump, "preprocessing.normals_max_jump") <= 0:
            raise InputError(f"preprocessing.normals_max_jump must be positive, got "
                             f"{self.normals_max_jump}")
        if not isinstance(self.fill_speckles, bool):
            raise InputError(f"preprocessing.fill_speckles must be true or false, got "
                             f"{self.fill_speckles!r}")
        for key, value in _FIXED_SCALING.items():
            if finite_number(getattr(self, key), f"preprocessing.{key}") != value:
                raise InputError(f"preprocessing.{key} is {getattr(self, key)!r}; this "
                                 f"anomalynav scales with {value!r} only")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (modalities as a string)."""
        return {**asdict(self), "modalities": str(self.modalities)}

    @classmethod
    def from_dict(cls, record: object) -> Preprocessing:
        """Inverse of ``to_dict``, validated; InputError for a missing or unknown key."""
        if not isinstance(record, dict):
            raise InputError("'preprocessing' must be a JSON object")
        names = {f.name for f in fields(cls)}
        record = {"fill_speckles": False, **record}  # written before the key existed
        unknown, missing = sorted(set(record) - names), sorted(names - set(record))
        if unknown or missing:
            raise InputError(f"preprocessing: unknown keys {unknown}, missing keys {missing}")
        if not isinstance(record["modalities"], str):
            raise InputError(f"preprocessing.modalities must be a string, got "
                             f"{record['modalities']!r}")
        return cls(**record)

    def frame_input(self, rgb: np.ndarray | None, depth: np.ndarray | None,
                    K: np.ndarray | None, R_oc: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(C, H, W) float32 network input and (H, W) bool validity of one frame.

        ``frame_stack`` with these modalities and normal settings, of the depth with its
        speckles filled if ``fill_speckles``; rgb (H, W, 3) uint8, depth (H, W) float32
        metres, K 3x3, R_oc 3x3 optical -> gravity-aligned rotation.
        """
        if self.fill_speckles and depth is not None:
            depth = speckles_filled(depth)
        return frame_stack(self.modalities, rgb, depth, K, R_oc, self.normals_window,
                           min_valid_fraction=self.normals_min_valid_fraction,
                           max_jump=self.normals_max_jump)
