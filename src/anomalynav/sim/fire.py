"""Flames and smoke over the world's fire pits, marched along every camera ray (numba).

Flames fill a flickering cone over each pit; smoke rises in a widening plume that the wind
bends. Both are volumes in front of the surface: flames add light and cover the pixel, smoke
veils it, and both give the depth camera returns that are not on any surface.
"""

from __future__ import annotations

import math

from numba import njit

from anomalynav.sim.raycast import clip_to_slab, ray_direction

FLAME_HEIGHT = 1.8  #: metres, for a pit of radius 1 m
SMOKE_TOP = 9.0  #: metres above the pit where the plume has thinned out
_SAMPLES = 24  #: flame samples per ray
_SMOKE_SLABS = 4
_SLAB = (SMOKE_TOP - 0.5) / _SMOKE_SLABS
_SMOKE_SAMPLES = 8  #: smoke samples per ray and slab


@njit(cache=True)
def _noise(tex, a, b):
    """Bilinear sample of a periodic (n, n) noise texture at texel coordinates (a, b)."""
    n = tex.shape[0]
    fa = math.floor(a)
    fb = math.floor(b)
    i0 = int(fa) % n
    j0 = int(fb) % n
    i1 = (i0 + 1) % n
    j1 = (j0 + 1) % n
    u = a - fa
    v = b - fb
    return ((tex[j0, i0] * (1 - u) + tex[j0, i1] * u) * (1 - v)
            + (tex[j1, i0] * (1 - u) + tex[j1, i1] * u) * v)


@njit(cache=True)
def _cylinder(px, py, dx, dy, cx, cy, r):
    """Ray parameter interval inside the vertical cylinder (cx, cy, r); (1, 0) if none."""
    ox = px - cx
    oy = py - cy
    a = dx * dx + dy * dy
    c = ox * ox + oy * oy - r * r
    if a < 1e-12:
        if c <= 0.0:
            return -1e9, 1e9
        return 1.0, 0.0
    b = 2.0 * (ox * dx + oy * dy)
    disc = b * b - 4.0 * a * c
    if disc <= 0.0:
        return 1.0, 0.0
    sq = math.sqrt(disc)
    return (-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)


@njit(cache=True)
def fire_volumes(origin, R, xs, ys, depth, fires, wind, tex, time,
                 alpha, emission, flame_t, smoke_tau, smoke_t):
    """March flames and smoke of every pit along every pixel's ray (outputs in place).

    Args:
        origin: (3,) camera centre; R: (3, 3) world-from-optical rotation; xs, ys: (W,), (H,)
            normalised image coordinates; depth: (H, W) surface z-depth (0 = no surface).
        fires: (K, 4) x, y, radius, ground z of the pits; wind: (2,) drift per metre of rise;
        tex: (n, n) float32 periodic noise; time: seconds (animates the flicker).
    Outputs (H, W[, 3]) float32: alpha flame coverage 0..1; emission flame radiance; flame_t
        z-depth where the flame becomes opaque (0 = none); smoke_tau smoke optical depth;
        smoke_t z-depth where the smoke becomes dense (0 = none).
    """
    px, py, pz = origin[0], origin[1], origin[2]
    n = tex.shape[0]
    wx, wy = wind[0], wind[1]
    for v in range(ys.shape[0]):
        for u in range(xs.shape[0]):
            dx, dy, dz = ray_direction(R, xs[u], ys[v])
            surface = depth[v, u] if depth[v, u] > 0.0 else 80.0
            a = 0.0
            er = 0.0
            eg = 0.0
            eb = 0.0
            tf = 0.0
            tau = 0.0
            ts = 0.0
            for k in range(fires.shape[0]):
                cx, cy, r, z0 = fires[k, 0], fires[k, 1], fires[k, 2], fires[k, 3]
                hf = FLAME_HEIGHT * (0.7 + 0.3 * r)
                t0, t1 = _cylinder(px, py, dx, dy, cx, cy, r)
                t0, t1 = clip_to_slab(pz, dz, z0, z0 + hf, max(t0, 0.05), min(t1, surface))
                if t0 < t1:
                    dt = (t1 - t0) / _SAMPLES
                    for s in range(_SAMPLES):
                        t = t0 + (s + 0.5) * dt
                        x = px + dx * t
                        y = py + dy * t
                        z = pz + dz * t
                        eta = (z - z0) / hf
                        rho = math.sqrt((x - cx) ** 2 + (y - cy) ** 2) / r
                        flick = _noise(tex, (x + y) * n / 1.6, (z - 1.8 * time) * n / 2.4)
                        width = (1.0 - eta) ** 0.7 * (0.55 + 0.45 * flick)
                        dens = min(max((width - rho) * 5.0, 0.0), 1.0)
                        da = 1.0 - math.exp(-dens * dt * 8.0 / r)
                        w = (1.0 - a) * da
                        er += w * (1.0 - 0.1 * eta)
                        eg += w * (0.62 - 0.42 * eta)
                        eb += w * (0.12 - 0.1 * eta)
                        a += w
                        if tf == 0.0 and a > 0.4:
                            tf = t
                # smoke plume, in height slabs, each bounded by a cylinder around the
                # leaning axis that holds all but exp(-4.8) of its density
                wl = math.sqrt(wx * wx + wy * wy)
                for k in range(_SMOKE_SLABS):
                    z_lo = z0 + 0.5 + k * _SLAB
                    z_hi = z_lo + _SLAB
                    rise = max(0.5 * (z_lo + z_hi) - z0 - 0.8, 0.0)
                    br = 2.2 * (0.4 * r + 0.35 * (z_hi - z0)) + wl * _SLAB
                    t0, t1 = _cylinder(px, py, dx, dy, cx + wx * rise, cy + wy * rise, br)
                    t0, t1 = clip_to_slab(pz, dz, z_lo, z_hi, max(t0, 0.05), min(t1, surface))
                    if t0 >= t1:
                        continue
                    dt = (t1 - t0) / _SMOKE_SAMPLES
                    for s in range(_SMOKE_SAMPLES):
                        t = t0 + (s + 0.5) * dt
                        x = px + dx * t
                        y = py + dy * t
                        z = pz + dz * t
                        rise = max(z - z0 - 0.8, 0.0)
                        rs = 0.4 * r + 0.35 * (z - z0)
                        d2 = ((x - cx - wx * rise) ** 2 + (y - cy - wy * rise) ** 2) / (rs * rs)
                        if d2 > 4.8:
                            continue
                        fade = min((z - z0 - 0.5) / 0.8, 1.0) * (1.0 - (z - z0) / SMOKE_TOP)
                        puff = _noise(tex, (x + 0.3 * z) * n / 5.0, (y - 0.5 * time + 0.4 * z)
                                      * n / 5.0)
                        tau += 0.9 * math.exp(-d2) * fade * max(0.35 + 0.7 * puff, 0.0) * dt
                        if ts == 0.0 and tau > 0.25:
                            ts = t
            alpha[v, u] = a
            emission[v, u, 0] = er
            emission[v, u, 1] = eg
            emission[v, u, 2] = eb
            flame_t[v, u] = tf
            smoke_tau[v, u] = tau
            smoke_t[v, u] = ts
