"""RGB-D camera models (RealSense D435-like, ZR300-like) and their depth failures.

Depth noise and failures follow FACTS.md §4: sigma_Z = Z^2 eps / (f B) (eps ~ 0.08 px;
~0.0038 Z^2 m for the D435); holes on washed-out, low-texture and specular surfaces and on
water; an invalid band at the left border about f B / Z px wide; flying pixels at depth
edges; range limits; rain drops that return a false near depth; returns from flames and
smoke.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from anomalynav.camera import intrinsics
from anomalynav.sim.noise import uniform_field


@dataclass(frozen=True)
class CameraModel:
    """A stereo depth camera with a registered colour image.

    Attributes:
        name: model name; width, height: pixels; fx, fy, cx, cy: intrinsics (pixels).
        baseline: stereo baseline (m); native_fx: focal length (px) of the depth imager at
            its native resolution (sets the noise); z_min, z_max: valid range (m).
        eps_px: disparity noise (px); sun_weakness: how easily sunlight washes it out.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    native_fx: float
    z_min: float
    z_max: float
    eps_px: float = 0.08
    sun_weakness: float = 1.0

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics."""
        return intrinsics(self.fx, self.fy, self.cx, self.cy)

    def resized(self, width: int, height: int) -> CameraModel:
        """The same camera at another image size (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def sigma_z(self, z: np.ndarray) -> np.ndarray:
        """Depth noise std (m) at z-depth z (m)."""
        return self.eps_px * z * z / (self.native_fx * self.baseline)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready description (sortie.json "camera")."""
        return {"name": self.name, "baseline_m": self.baseline, "depth_min_m": self.z_min,
                "depth_max_m": self.z_max,
                "depth_noise": f"sigma_Z = {self.eps_px} Z^2 / ({self.native_fx} * "
                               f"{self.baseline}) m"}


D435 = CameraModel("RealSense D435-like", 848, 480, 425.0, 425.0, 424.0, 238.0,
                   baseline=0.05, native_fx=425.0, z_min=0.2, z_max=10.0)
ZR300 = CameraModel("RealSense ZR300-like", 640, 480, 565.0, 565.0, 320.0, 240.0,
                    baseline=0.07, native_fx=565.0, z_min=0.55, z_max=8.0, sun_weakness=2.5)


@dataclass(frozen=True, eq=False)
class DepthCues:
    """Per-pixel facts that decide where the depth camera fails (all (H, W)).

    Attributes:
        luminance: 0..1 displayed grey level; sunlit: 0..1 direct-sun share of the light;
        specular: 0..1 strength of specular reflection; water: bool water surface;
        flame_alpha/flame_t: flame coverage and its depth; smoke_tau/smoke_t: smoke optical
        depth and where it becomes dense (0 = none).
    """

    luminance: np.ndarray
    sunlit: np.ndarray
    specular: np.ndarray
    water: np.ndarray
    flame_alpha: np.ndarray | None = None
    flame_t: np.ndarray | None = None
    smoke_tau: np.ndarray | None = None
    smoke_t: np.ndarray | None = None


def measure_depth(z: np.ndarray, cam: CameraModel, cues: DepthCues, *, hole_rate: float,
                  false_returns: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 measured z-depth (m, 0 = invalid) from the true surface z-depth z."""
    h, w = z.shape
    z = z.astype(np.float32)
    valid = z > 0
    scale = w / 848.0
    # where stereo matching fails: washed-out, featureless, specular, water, far
    lum = cues.luminance
    mean = cv2.blur(lum, (7, 7))
    contrast = np.sqrt(np.maximum(cv2.blur(lum * lum, (7, 7)) - mean * mean, 0.0)) / (
        mean + 0.02)
    p = np.full((h, w), hole_rate, dtype=np.float32)
    p += 0.5 * np.clip(1.0 - contrast / 0.03, 0.0, 1.0)
    p += 0.5 * cam.sun_weakness * cues.sunlit * np.clip((lum - 0.8) / 0.15, 0.0, 1.0)
    p += 0.8 * np.clip(cues.specular, 0.0, 1.0)
    p += 0.85 * cues.water
    p += 0.5 * np.clip((z - 0.6 * cam.z_max) / (0.4 * cam.z_max), 0.0, 1.0) ** 2
    holes = uniform_field((h, w), rng, 6.0 * scale + 1.0) < p
    out = np.where(valid & ~holes, z, 0.0).astype(np.float32)
    # flying pixels: edges mix foreground and background depth
    right = np.zeros_like(out)
    right[:, :-1] = out[:, 1:]
    jump = (out > 0) & (right > 0) & (np.abs(out - right) > 0.08 * out)
    fly = jump & (rng.random((h, w), dtype=np.float32) < 0.4)
    mix = rng.random((h, w), dtype=np.float32)
    out = np.where(fly, out * mix + right * (1 - mix), out)
    # noise grows with z^2
    out = np.where(out > 0, out + rng.standard_normal((h, w), dtype=np.float32)
                   * cam.sigma_z(out), 0.0)
    # flames and smoke: holes or returns from inside the volume
    if cues.flame_alpha is not None:
        r = rng.random((h, w))
        flame = cues.flame_alpha > 0.4
        out = np.where(flame & (r < 0.5), 0.0, out)
        out = np.where(flame & (r >= 0.5), cues.flame_t * (1 + 0.05 * (r - 0.75)), out)
        p_smoke = np.clip((cues.smoke_tau - 0.25) * 1.5, 0.0, 0.9)
        smoke = (cues.smoke_t > 0) & (uniform_field((h, w), rng, 4.0 * scale + 1.0) < p_smoke)
        out = np.where(smoke, cues.smoke_t * (1 + 0.1 * rng.standard_normal((h, w))), out)
    # rain drops: false near returns
    n_drops = rng.poisson(false_returns * h * w / 1e6)
    if n_drops:
        us, vs = rng.integers(0, w, n_drops), rng.integers(0, h, n_drops)
        radii = np.maximum(1, np.rint(rng.uniform(0.5, 3.0, n_drops) * scale)).astype(int)
        dz = rng.uniform(0.25, 1.2, n_drops)
        for u, v, r, d in zip(us, vs, radii, dz, strict=True):
            cv2.circle(out, (int(u), int(v)), int(r), float(d), -1)
    # the left imager's border band and the range limits
    cols = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(divide="ignore"):
        band = cols < cam.fx * cam.baseline / np.where(out > 0, out, np.inf)
    out[band | (out < cam.z_min) | (out > cam.z_max)] = 0.0
    return out.astype(np.float32)


def ideal_depth(z: np.ndarray, cam: CameraModel) -> np.ndarray:
    """(H, W) float32 noise-free depth: the true z-depth within the camera's range, else 0."""
    z = z.astype(np.float32)
    return np.where((z >= cam.z_min) & (z <= cam.z_max), z, 0.0).astype(np.float32)


def rgb_sensor(img: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add shot-like sensor noise (std ``sigma`` 8-bit units at mid grey) to 0..1 colour."""
    noise = rng.standard_normal(img.shape, dtype=np.float32)
    return img + noise * (sigma / 255.0) * np.sqrt(np.clip(img, 0.02, 1.0) / 0.5)
