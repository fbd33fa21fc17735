"""Appearance of the hit surfaces: textures, sun and sky light, cast shadows, wet gloss,
water reflections, haze and the camera's tone curve.

``shade`` runs one numba loop over the pixels (a texture gather, a few dot products and
exponentials each), which is several times faster than the same arithmetic in numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from anomalynav.sim.conditions import Condition
from anomalynav.sim.materials import MIP_LEVELS, TEX_SIZE, Mat, TextureBank
from anomalynav.sim.raycast import CameraRays


@dataclass(frozen=True, eq=False)
class GBuffer:
    """What each pixel's ray hit (all (H, W[, 3]); see ``raycast.render_gbuffer``).

    Attributes:
        depth: float32 z-depth (0 = no hit); point, normal: float32 world hit point and unit
        normal; hazard, material: uint8 (255 = no hit); shadow: float32 sun visibility;
        vidx: int32 flat world vertex of the pixel's class (-1 = no hit).
    """

    depth: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    hazard: np.ndarray
    material: np.ndarray
    shadow: np.ndarray
    vidx: np.ndarray


@njit(cache=True)
def _sky(z, light, k):
    """Sky radiance channel k for a unit direction with vertical component z."""
    up = math.sqrt(min(max(z, 0.0), 1.0))
    return light[3 + k] + (light[k] - light[3 + k]) * up


@njit(cache=True)
def _shade_kernel(depth, point, normal, material, shadow, vidx, origin, R, xs, ys, fx,
                  texels, offset, tscale, tile, gloss_m, wet_dark, tint, light, water_id, mud_id,
                  radiance, sunlit, specular):
    """Per-pixel shading; ``light`` packs the condition (see ``_light_params``)."""
    sun_x, sun_y, sun_z = light[6], light[7], light[8]
    sun_i = light[9]
    amb = light[13]
    wetness = light[14]
    visibility = light[15]
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            qx = xs[u]
            qy = ys[v]
            rx = R[0, 0] * qx + R[0, 1] * qy + R[0, 2]
            ry = R[1, 0] * qx + R[1, 1] * qy + R[1, 2]
            rz = R[2, 0] * qx + R[2, 1] * qy + R[2, 2]
            rl = math.sqrt(rx * rx + ry * ry + rz * rz)
            t = depth[v, u]
            sunlit[v, u] = 0.0
            specular[v, u] = 0.0
            if t <= 0.0:
                for k in range(3):
                    radiance[v, u, k] = _sky(rz / rl, light, k)
                continue
            px, py, pz = point[v, u, 0], point[v, u, 1], point[v, u, 2]
            nx, ny, nz = normal[v, u, 0], normal[v, u, 1], normal[v, u, 2]
            vx, vy, vz = -rx / rl, -ry / rl, -rz / rl
            ndv = min(max(nx * vx + ny * vy + nz * vz, 0.0), 1.0)
            m = material[v, u]
            # texture: planar projection along the dominant axis of the normal, mip level
            if nz > 0.6:
                s, tt = px, py
            elif abs(nx) > abs(ny):
                s, tt = py, pz
            else:
                s, tt = px, pz
            texel = t / fx / max(ndv, 0.25) * (TEX_SIZE / tile[m])
            level = 0
            while level < MIP_LEVELS - 1 and texel >= 2.0:
                texel *= 0.5
                level += 1
            size = TEX_SIZE >> level
            iu = math.floor(s / tile[m] * size) % size
            iv = math.floor(tt / tile[m] * size) % size
            idx = offset[m, level] + iv * size + iu
            vi = vidx[v, u]
            dark = 1.0 - wetness * (1.0 - wet_dark[m])
            ndl = 0.0
            if sun_i > 0.0 and sun_z > 0.0:
                ndl = max(nx * sun_x + ny * sun_y + nz * sun_z, 0.0) * shadow[v, u]
            is_water = m == water_id
            gloss = gloss_m[m] * (1.0 if is_water else max(wetness, 0.25 if m == mud_id else 0.0))
            fres = 0.03 + 0.97 * (1.0 - ndv) ** 5
            rz_ref = 2.0 * ndv * nz - vz
            hx, hy, hz = sun_x + vx, sun_y + vy, sun_z + vz
            hl = math.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
            ndh = max((nx * hx + ny * hy + nz * hz) / hl, 0.0)
            glint = gloss * ndh ** 120 * sun_i * ndl * 2.0
            env_w = fres * gloss * (0.8 if is_water else 0.3)
            dist = t * rl
            trans = math.exp(-dist / visibility)
            hemi = 0.6 + 0.4 * nz
            for k in range(3):
                albedo = texels[idx, k] * (tscale[m] / 255.0) * tint[vi, k] * dark
                sky_mid = 0.5 * _sky(0.5, light, k) + 0.5 * _sky(0.5, light, 1)
                c = albedo * (amb * hemi * sky_mid + sun_i * ndl * light[10 + k])
                if is_water:
                    c *= 1.0 - fres
                c += env_w * _sky(rz_ref, light, k) + glint * light[10 + k]
                radiance[v, u, k] = c * trans + light[3 + k] * (1.0 - trans)
            sunlit[v, u] = 1.0 if ndl > 0.05 else 0.0
            specular[v, u] = min(glint + (0.0 if is_water else fres * gloss * 1.5), 1.0)


def _light_params(cond: Condition, sun: np.ndarray) -> np.ndarray:
    """(16,) float64: zenith rgb, horizon rgb, sun dir, sun radiance, sun rgb, ambient,
    wetness, visibility."""
    return np.array([*cond.sky_zenith, *cond.sky_horizon, *sun, cond.sun, *cond.sun_colour,
                     cond.ambient, cond.wetness, cond.visibility], dtype=np.float64)


def shade(gb: GBuffer, cond: Condition, sun: np.ndarray, rays: CameraRays, tint: np.ndarray,
          bank: TextureBank) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear radiance of every pixel after haze, before exposure.

    Args:
        gb: what the ``rays`` hit; sun: (3,) unit direction to the sun; tint: (ny*nx, 3)
            float32 world colour variation per vertex; bank: the material textures.
    Returns:
        (H, W, 3) float32 radiance; (H, W) float32 1 where the sun lights the surface;
        (H, W) float32 specular strength 0..1.
    """
    h, w = gb.depth.shape
    radiance = np.empty((h, w, 3), np.float32)
    sunlit = np.empty((h, w), np.float32)
    specular = np.empty((h, w), np.float32)
    _shade_kernel(gb.depth, gb.point, gb.normal, gb.material, gb.shadow, gb.vidx,
                  rays.origin, rays.R, rays.xs, rays.ys, rays.fx, bank.texels, bank.offset,
                  bank.scale, bank.tile, bank.gloss, bank.wet_dark, tint,
                  _light_params(cond, sun), int(Mat.WATER), int(Mat.MUD), radiance, sunlit,
                  specular)
    return radiance, sunlit, specular


def tonemap(radiance: np.ndarray, cond: Condition) -> np.ndarray:
    """Camera response: exposure, colour cast, soft highlight roll-off, display gamma; 0..1."""
    x = radiance * (cond.exposure * np.asarray(cond.cast, np.float32))
    return ((1.0 - np.exp(-1.3 * np.maximum(x, 0.0))) ** np.float32(1 / 2.2)).astype(np.float32)
