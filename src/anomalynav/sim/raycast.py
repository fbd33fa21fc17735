"""Exact ray casting of a bilinear height field, and its sun-shadow map (numba kernels).

The surface is the bilinear interpolation of height samples on a regular grid (vertex (j, i)
at x = ox + i*res, y = oy + j*res). A ray is walked cell by cell with a two-level grid
traversal (blocks of ``BLOCK`` x ``BLOCK`` cells, skipped when the ray passes above their
maximum height), and inside a cell the ray meets the bilinear patch where a quadratic in the
ray parameter has its first root: no step size, no missed thin objects, no refinement error.

Rays are ``o + t * R q`` with q = [(u - cx)/fx, (v - cy)/fy, 1], so the ray parameter t at
the hit is the z-depth in the camera's optical frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from anomalynav import camera
from anomalynav.sim.sensor import CameraModel

#: Cells per side of a coarse block of the two-level traversal.
BLOCK = 8
#: Height range (m) above which a cell is a vertical face: it takes its highest vertex's class.
FACE_RANGE = 0.08


@dataclass(frozen=True, eq=False)
class CameraRays:
    """The pixel rays of a camera at a pose: o + t R [xs[u], ys[v], 1], t the z-depth.

    Attributes:
        origin: (3,) float64 camera centre (world, m); R: (3, 3) float64 world-from-optical
            rotation; xs, ys: (W,), (H,) float64 normalised image coordinates (see
            ``camera.ray_axes``); fx: focal length (px), which sets texture detail.
    """

    origin: np.ndarray
    R: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    fx: float

    @classmethod
    def of(cls, cam: CameraModel, T_world_camera: np.ndarray) -> CameraRays:
        """The rays of ``cam`` at the (4, 4) optical-frame pose ``T_world_camera``."""
        xs, ys = camera.ray_axes(cam.K, cam.height, cam.width)
        return cls(origin=np.ascontiguousarray(T_world_camera[:3, 3], dtype=np.float64),
                   R=np.ascontiguousarray(T_world_camera[:3, :3], dtype=np.float64),
                   xs=xs, ys=ys, fx=float(cam.fx))


def block_max(height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Maximum height per cell (ny-1, nx-1) and per coarse block of BLOCK x BLOCK cells."""
    h = np.asarray(height, dtype=np.float32)
    cell = np.maximum(np.maximum(h[:-1, :-1], h[:-1, 1:]), np.maximum(h[1:, :-1], h[1:, 1:]))
    ny, nx = cell.shape
    nby, nbx = -(-ny // BLOCK), -(-nx // BLOCK)
    pad = np.full((nby * BLOCK, nbx * BLOCK), -np.inf, dtype=np.float32)
    pad[:ny, :nx] = cell
    blocks = pad.reshape(nby, BLOCK, nbx, BLOCK).max(axis=(1, 3))
    return np.ascontiguousarray(cell), np.ascontiguousarray(blocks)


@njit(cache=True)
def _patch_root(h, i, j, px, py, pz, dx, dy, dz, ta, tb, ox, oy, res):
    """First t in [ta, tb] where the ray meets the bilinear patch of cell (j, i); -1 if none."""
    h00 = np.float64(h[j, i])
    h10 = np.float64(h[j, i + 1])
    h01 = np.float64(h[j + 1, i])
    h11 = np.float64(h[j + 1, i + 1])
    u0 = (px + dx * ta - (ox + i * res)) / res
    v0 = (py + dy * ta - (oy + j * res)) / res
    du = dx / res
    dv = dy / res
    a = h10 - h00
    b = h01 - h00
    c = h00 - h10 - h01 + h11
    c0 = pz + dz * ta - (h00 + a * u0 + b * v0 + c * u0 * v0)
    c1 = dz - (a * du + b * dv + c * (u0 * dv + v0 * du))
    c2 = -c * du * dv
    if c0 <= 0.0:
        return ta
    span = tb - ta
    disc = c1 * c1 - 4.0 * c2 * c0
    if disc < 0.0:
        return -1.0
    q = -0.5 * (c1 + math.copysign(math.sqrt(disc), c1))
    best = np.inf
    if q != 0.0:
        r = c0 / q
        if 0.0 <= r <= span:
            best = r
        if c2 != 0.0:
            r = q / c2
            if 0.0 <= r <= span and r < best:
                best = r
    if best == np.inf:
        return -1.0
    return ta + best


@njit(cache=True)
def clip_to_slab(o, d, lo, hi, t0, t1):
    """Clip the ray interval [t0, t1] to lo <= o + t d <= hi (empty: t0 >= t1)."""
    if d == 0.0:
        if o < lo or o > hi:
            return 1.0, 0.0
        return t0, t1
    ta = (lo - o) / d
    tb = (hi - o) / d
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@njit(cache=True)
def _cast(h, cmax, bmax, zmax, ox, oy, res, px, py, pz, dx, dy, dz, t0, t1):
    """Hit of one ray: (t, cell column i, cell row j), t = -1 when it hits nothing."""
    ncy, ncx = cmax.shape
    nby, nbx = bmax.shape
    size = res * BLOCK
    # clip to the grid's xy extent and to below the highest cell
    t0, t1 = clip_to_slab(px, dx, ox, ox + ncx * res, t0, t1)
    t0, t1 = clip_to_slab(py, dy, oy, oy + ncy * res, t0, t1)
    if dz > 0.0:
        t1 = min(t1, (zmax - pz) / dz)
    elif dz < 0.0:
        t0 = max(t0, (zmax - pz) / dz)
    elif pz > zmax:
        return -1.0, 0, 0
    if t0 >= t1:
        return -1.0, 0, 0

    tm = t0 + 1e-9
    bi = min(max(int((px + dx * tm - ox) / size), 0), nbx - 1)
    bj = min(max(int((py + dy * tm - oy) / size), 0), nby - 1)
    sx = 1 if dx > 0 else -1
    sy = 1 if dy > 0 else -1
    if dx != 0.0:
        tnx = (ox + (bi + (1 if dx > 0 else 0)) * size - px) / dx
        dtx = size / abs(dx)
    else:
        tnx = np.inf
        dtx = np.inf
    if dy != 0.0:
        tny = (oy + (bj + (1 if dy > 0 else 0)) * size - py) / dy
        dty = size / abs(dy)
    else:
        tny = np.inf
        dty = np.inf
    t = t0
    while t < t1:
        te = min(tnx, tny, t1)
        if min(pz + dz * t, pz + dz * te) <= bmax[bj, bi]:
            # fine traversal of the cells of block (bj, bi) over [t, te]
            i_lo = bi * BLOCK
            j_lo = bj * BLOCK
            i_hi = min(i_lo + BLOCK, ncx) - 1
            j_hi = min(j_lo + BLOCK, ncy) - 1
            tm = t + 1e-9
            ci = min(max(int((px + dx * tm - ox) / res), i_lo), i_hi)
            cj = min(max(int((py + dy * tm - oy) / res), j_lo), j_hi)
            if dx != 0.0:
                fnx = (ox + (ci + (1 if dx > 0 else 0)) * res - px) / dx
                fdx = res / abs(dx)
            else:
                fnx = np.inf
                fdx = np.inf
            if dy != 0.0:
                fny = (oy + (cj + (1 if dy > 0 else 0)) * res - py) / dy
                fdy = res / abs(dy)
            else:
                fny = np.inf
                fdy = np.inf
            tc = t
            while tc < te:
                tce = min(fnx, fny, te)
                if min(pz + dz * tc, pz + dz * tce) <= cmax[cj, ci]:
                    th = _patch_root(h, ci, cj, px, py, pz, dx, dy, dz, tc, tce, ox, oy, res)
                    if th >= 0.0:
                        return th, ci, cj
                tc = tce
                if fnx < fny:
                    ci += sx
                    fnx += fdx
                else:
                    cj += sy
                    fny += fdy
                if ci < i_lo or ci > i_hi or cj < j_lo or cj > j_hi:
                    break
        t = te
        if tnx < tny:
            bi += sx
            tnx += dtx
        else:
            bj += sy
            tny += dty
        if bi < 0 or bi >= nbx or bj < 0 or bj >= nby:
            break
    return -1.0, 0, 0


@njit(cache=True, inline="always")
def ray_direction(R, qx, qy):
    """World direction of the ray through normalised image point (qx, qy): R @ (qx, qy, 1)
    (not unit length; its z-component in the optical frame is 1, so t is z-depth)."""
    return (R[0, 0] * qx + R[0, 1] * qy + R[0, 2],
            R[1, 0] * qx + R[1, 1] * qy + R[1, 2],
            R[2, 0] * qx + R[2, 1] * qy + R[2, 2])


@njit(cache=True)
def render_gbuffer(h, cmax, bmax, ox, oy, res, hazard, material, shadow, warp, warp_tile,
                   origin, R, xs, ys, t_min, t_max,
                   depth, point, normal, hz_out, mat_out, shade, vidx):
    """Cast one ray per pixel and fill the geometry buffers (in place).

    Args:
        h: (ny, nx) float32 heights; cmax, bmax from ``block_max``; ox, oy, res: grid origin
            and spacing (m).
        hazard, material: (ny, nx) uint8 classes; shadow: (ny, nx) float32 sun visibility.
        warp: (n, n, 2) float32 offsets (cells) that make flat class boundaries organic;
            warp_tile: metres per warp tile.
        origin: (3,) camera centre; R: (3, 3) camera rotation (world from optical);
        xs: (W,) (u - cx)/fx; ys: (H,) (v - cy)/fy; t_min, t_max: z-depth range (m).
    Outputs (H, W[, 3]): depth float32 z-depth (0 = no hit), point float32 world hit point,
        normal float32 unit surface normal (world), hz_out/mat_out uint8 class (255 = none),
        shade float32 sun visibility, vidx int32 flat index of the class vertex (-1 = none).
    """
    ny, nx = h.shape
    nw = warp.shape[0]
    zmax = np.float64(bmax.max())
    px, py, pz = origin[0], origin[1], origin[2]
    for v in range(ys.shape[0]):
        for u in range(xs.shape[0]):
            dx, dy, dz = ray_direction(R, xs[u], ys[v])
            t, i, j = _cast(h, cmax, bmax, zmax, ox, oy, res, px, py, pz, dx, dy, dz,
                            t_min, t_max)
            if t < 0.0:
                depth[v, u] = 0.0
                hz_out[v, u] = 255
                mat_out[v, u] = 255
                vidx[v, u] = -1
                shade[v, u] = 1.0
                for k in range(3):
                    point[v, u, k] = 0.0
                    normal[v, u, k] = 0.0
                continue
            x = px + dx * t
            y = py + dy * t
            z = pz + dz * t
            fu = min(max((x - (ox + i * res)) / res, 0.0), 1.0)
            fv = min(max((y - (oy + j * res)) / res, 0.0), 1.0)
            h00 = np.float64(h[j, i])
            h10 = np.float64(h[j, i + 1])
            h01 = np.float64(h[j + 1, i])
            h11 = np.float64(h[j + 1, i + 1])
            gx = ((h10 - h00) + (h00 - h10 - h01 + h11) * fv) / res
            gy = ((h01 - h00) + (h00 - h10 - h01 + h11) * fu) / res
            inv = 1.0 / math.sqrt(gx * gx + gy * gy + 1.0)
            lo = min(min(h00, h10), min(h01, h11))
            hi = max(max(h00, h10), max(h01, h11))
            if hi - lo > FACE_RANGE:
                # a vertical face belongs to the object on top of it
                ci, cj = i, j
                top = h00
                if h10 > top:
                    ci, cj, top = i + 1, j, h10
                if h01 > top:
                    ci, cj, top = i, j + 1, h01
                if h11 > top:
                    ci, cj = i + 1, j + 1
            else:
                wu = int(x / warp_tile * nw) % nw
                wv = int(y / warp_tile * nw) % nw
                ci = min(max(math.floor(i + fu + 0.5 + warp[wv, wu, 0]), 0), nx - 1)
                cj = min(max(math.floor(j + fv + 0.5 + warp[wv, wu, 1]), 0), ny - 1)
            depth[v, u] = t
            point[v, u, 0] = x
            point[v, u, 1] = y
            point[v, u, 2] = z
            normal[v, u, 0] = -gx * inv
            normal[v, u, 1] = -gy * inv
            normal[v, u, 2] = inv
            hz_out[v, u] = hazard[cj, ci]
            mat_out[v, u] = material[cj, ci]
            vidx[v, u] = cj * nx + ci
            shade[v, u] = ((shadow[j, i] * (1 - fu) + shadow[j, i + 1] * fu) * (1 - fv)
                           + (shadow[j + 1, i] * (1 - fu) + shadow[j + 1, i + 1] * fu) * fv)


@njit(cache=True)
def _height_at(h, ox, oy, res, x, y):
    ny, nx = h.shape
    gx = min(max((x - ox) / res, 0.0), nx - 1.000001)
    gy = min(max((y - oy) / res, 0.0), ny - 1.000001)
    i = int(gx)
    j = int(gy)
    fu = gx - i
    fv = gy - j
    return ((h[j, i] * (1 - fu) + h[j, i + 1] * fu) * (1 - fv)
            + (h[j + 1, i] * (1 - fu) + h[j + 1, i + 1] * fu) * fv)


@njit(cache=True)
def shadow_map(h, ox, oy, res, sun, max_dist):
    """(ny, nx) float32 sun visibility per vertex: 1 lit, 0 in the shadow of the terrain.

    Marches from each vertex towards the sun (unit vector ``sun``, world frame) in steps of
    one cell, until the ray is above the highest sample or ``max_dist`` metres away.
    """
    ny, nx = h.shape
    out = np.ones((ny, nx), dtype=np.float32)
    horiz = math.sqrt(sun[0] * sun[0] + sun[1] * sun[1])
    if sun[2] <= 0.0:
        out[:, :] = 0.0
        return out
    if horiz < 1e-6:
        return out
    hmax = h.max()
    sx = sun[0] / horiz * res
    sy = sun[1] / horiz * res
    sz = sun[2] / horiz * res
    steps = int(max_dist / res)
    x_hi = ox + (nx - 1) * res
    y_hi = oy + (ny - 1) * res
    for j in range(ny):
        for i in range(nx):
            x = ox + i * res
            y = oy + j * res
            z = h[j, i] + 0.02
            for _ in range(steps):
                x += sx
                y += sy
                z += sz
                if z > hmax or x < ox or y < oy or x > x_hi or y > y_hi:
                    break
                if _height_at(h, ox, oy, res, x, y) > z:
                    out[j, i] = 0.0
                    break
    return out
