"""Render one RGB-D frame of a world from a camera pose under a condition.

Pipeline: ray cast (geometry buffer) -> shading -> flames and smoke -> haze -> tone curve ->
rain streaks -> sensor noise; depth from the same rays through the depth camera's model.
With ``noise=False`` the colour has no sensor noise and the depth is the exact z-depth of the
surface (within the camera's range), for tests of the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from anomalynav.data.sortie import Hazard, WorldTruth, label_from_hazard
from anomalynav.sim import fire, raycast
from anomalynav.sim.canvas import World
from anomalynav.sim.conditions import Condition
from anomalynav.sim.materials import Mat, texture_bank
from anomalynav.sim.noise import periodic_noise
from anomalynav.sim.raycast import CameraRays
from anomalynav.sim.sensor import CameraModel, DepthCues, ideal_depth, measure_depth, rgb_sensor
from anomalynav.sim.shading import GBuffer, shade, tonemap

T_MAX = 80.0  #: metres of z-depth beyond which rays see the sky
FLAME_RADIANCE = 2.0


@dataclass(frozen=True, eq=False)
class Rendered:
    """One rendered frame.

    Attributes:
        rgb: (H, W, 3) uint8 R,G,B. depth: (H, W) float32 measured z-depth (m, 0 = invalid).
        true_depth: (H, W) float32 exact z-depth of the surface hit (0 = none).
        hazard: (H, W) uint8 class (``Hazard``); label: (H, W) uint8 0/1/2.
    """

    rgb: np.ndarray
    depth: np.ndarray
    true_depth: np.ndarray
    hazard: np.ndarray
    label: np.ndarray


def gbuffer(world: World, truth: WorldTruth, rays: CameraRays, shadow: np.ndarray) -> GBuffer:
    """Cast every pixel's ray into the world (see ``raycast.render_gbuffer``)."""
    H, W = len(rays.ys), len(rays.xs)
    out = {"depth": np.empty((H, W), np.float32), "point": np.empty((H, W, 3), np.float32),
           "normal": np.empty((H, W, 3), np.float32), "hazard": np.empty((H, W), np.uint8),
           "material": np.empty((H, W), np.uint8), "shadow": np.empty((H, W), np.float32),
           "vidx": np.empty((H, W), np.int32)}
    cmax, bmax = world.cell_max
    raycast.render_gbuffer(truth.height, cmax, bmax, float(truth.origin[0]),
                           float(truth.origin[1]), truth.resolution, truth.hazard,
                           truth.material, shadow, world.warp, 3.0, rays.origin, rays.R,
                           rays.xs, rays.ys, 0.05, T_MAX, out["depth"], out["point"],
                           out["normal"], out["hazard"], out["material"], out["shadow"],
                           out["vidx"])
    return GBuffer(**out)


#: Noise texture that makes flames flicker and smoke billow.
FLAME_TEXTURE = periodic_noise(128, np.random.default_rng(99), beta=2.5)


def _rain_streaks(shape: tuple[int, int], density: float, rng: np.random.Generator
                  ) -> np.ndarray:
    """(H, W) float32 0..1 coverage of rain streaks (slanted, motion-blurred lines)."""
    h, w = shape
    scale = w / 848.0
    layer = np.zeros((h, w), np.float32)
    n = rng.poisson(density * 1400 * (w * h) / (848 * 480))
    tilt = rng.normal(0.12, 0.04)
    x0 = rng.uniform(-0.1 * w, 1.1 * w, n)
    y0 = rng.uniform(-0.1 * h, h, n)
    length = rng.uniform(12, 45, n) * scale
    strength = rng.uniform(0.15, 0.45, n)
    for x, y, ln, s in zip(x0, y0, length, strength, strict=True):
        a = tilt + rng.normal(0, 0.02)
        p0 = (round(x), round(y))
        p1 = (round(x + ln * np.sin(a)), round(y + ln * np.cos(a)))
        cv2.line(layer, p0, p1, float(s), 1, cv2.LINE_AA)
    return cv2.GaussianBlur(layer, (3, 3), 0.6)


def render(world: World, truth: WorldTruth, cam: CameraModel, T_world_camera: np.ndarray,
           cond: Condition, rng: np.random.Generator, *, time: float = 0.0,
           noise: bool = True) -> Rendered:
    """Render colour, depth and ground truth of one camera pose.

    Args:
        world: the world; truth: its ground truth for this condition (``World.truth_for``).
        cam: camera model at the output resolution. T_world_camera: (4, 4) optical-frame pose.
        cond: the condition; rng: this frame's random stream; time: seconds (flame flicker).
        noise: False for exact depth and noise-free colour.
    """
    sun = cond.sun_direction(world.sun_azimuth)
    shadow = world.shadow(sun) if cond.sun > 0 else np.ones_like(truth.height)
    rays = CameraRays.of(cam, T_world_camera)
    gb = gbuffer(world, truth, rays, shadow)
    radiance, sunlit, specular = shade(gb, cond, sun, rays, world.tint.reshape(-1, 3),
                                       texture_bank())
    hazard = gb.hazard.copy()
    cues: dict[str, np.ndarray] = {}
    if cond.fire and len(world.fires):
        H, W = gb.depth.shape
        vol = {"alpha": np.empty((H, W), np.float32), "emission": np.empty((H, W, 3), np.float32),
               "flame_t": np.empty((H, W), np.float32), "smoke_tau": np.empty((H, W), np.float32),
               "smoke_t": np.empty((H, W), np.float32)}
        fire.fire_volumes(rays.origin, rays.R, rays.xs, rays.ys, gb.depth, world.fires,
                          world.wind, FLAME_TEXTURE, float(time),
                          vol["alpha"], vol["emission"], vol["flame_t"], vol["smoke_tau"],
                          vol["smoke_t"])
        veil = np.exp(-vol["smoke_tau"])[..., None]
        smoke_light = cond.ambient * 0.8 + cond.sun * 0.35
        radiance = radiance * veil + np.float32(0.32 * smoke_light) * (1 - veil)
        radiance = (radiance * (1 - vol["alpha"])[..., None]
                    + vol["emission"] * np.float32(FLAME_RADIANCE))
        hazard[vol["alpha"] > 0.4] = Hazard.FIRE
        cues = {"flame_alpha": vol["alpha"], "flame_t": vol["flame_t"],
                "smoke_tau": vol["smoke_tau"], "smoke_t": vol["smoke_t"]}
    img = tonemap(radiance, cond)
    if cond.rain > 0:
        streaks = _rain_streaks(gb.depth.shape, cond.rain, rng)[..., None]
        img = img * (1 - streaks) + np.float32(0.85) * streaks
    luminance = img @ np.float32([0.299, 0.587, 0.114])
    if noise:
        img = rgb_sensor(img, cond.rgb_noise, rng)
    rgb = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if noise:
        depth = measure_depth(gb.depth, cam, DepthCues(
            luminance=luminance, sunlit=sunlit, specular=specular,
            water=(gb.material == Mat.WATER), **cues),
            hole_rate=cond.depth_holes, false_returns=cond.false_returns, rng=rng)
    else:
        depth = ideal_depth(gb.depth, cam)
    return Rendered(rgb=rgb, depth=depth, true_depth=gb.depth, hazard=hazard,
                    label=label_from_hazard(hazard))
