"""The five conditions of the paper's test sorties: light, weather and what they do to sensors.

Radiances are linear, in units where a white surface under the full sun of the ``sun``
condition is about 2; the camera's exposure maps them to 8 bits (see ``shading.tonemap``).

The exposure is where the colour camera's auto-exposure settles in that light (on by default
on RealSense colour sensors): every condition's frames come out as bright as the sun's on
average (mean 8-bit grey 162-173 over the site's test poses), so twilight and rain show in
colour, contrast, noise and the depth, not as a darker image. With fixed exposures (twilight
0.32, rain 0.62, wet 0.95) twilight frames averaged a fifth of the sun's brightness, and a
detector trained in sun without augmentation collapsed there (validation AUROC 0.19), where
the held-out ANNA-layout data of issue 14 put the same training at 0.98 (docs/quality.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Condition:
    """Light, weather and sensor settings of one condition.

    Attributes:
        sun_elevation_deg: elevation of the sun; sun: its radiance (0: overcast or set).
        sun_colour: linear R,G,B of sunlight.
        ambient: irradiance from the sky (hemisphere light), sky_zenith/sky_horizon: sky
            radiance seen by the camera.
        exposure: camera gain, where auto-exposure settles in this light (module docstring);
            cast: colour cast (R,G,B multipliers); rgb_noise: sensor noise std in 8-bit
            units at mid grey (high at twilight: the gain is high).
        visibility: metres of haze/fog extinction length.
        wetness: 0 dry .. 1 soaked (darker, glossy ground); puddles: after-rain puddles hold
            water.
        rain: density of rain streaks (1 = heavy).
        depth_holes: base share of depth pixels lost; false_returns: rain drops per
            megapixel that return a false near depth.
        fire: flames and smoke at the world's fire pits.
    """

    name: str
    sun_elevation_deg: float
    sun: float
    sun_colour: RGB
    ambient: float
    sky_zenith: RGB
    sky_horizon: RGB
    exposure: float
    cast: RGB
    rgb_noise: float
    visibility: float
    wetness: float = 0.0
    puddles: bool = False
    rain: float = 0.0
    depth_holes: float = 0.01
    false_returns: float = 0.0
    fire: bool = False

    def sun_direction(self, azimuth: float) -> np.ndarray:
        """(3,) unit vector towards the sun (world frame, z up)."""
        el = np.radians(self.sun_elevation_deg)
        return np.array([np.cos(el) * np.cos(azimuth), np.cos(el) * np.sin(azimuth), np.sin(el)])


CONDITIONS: dict[str, Condition] = {
    "sun": Condition("sun", 50.0, 2.3, (1.0, 0.96, 0.88), 0.55, (0.45, 0.65, 1.15),
                     (1.0, 1.05, 1.15), 1.0, (1.0, 1.0, 1.0), 2.0, 400.0),
    "twilight": Condition("twilight", -3.0, 0.0, (1.0, 0.6, 0.35), 0.45, (0.10, 0.13, 0.32),
                          (0.75, 0.45, 0.30), 12.4, (0.92, 0.86, 1.15), 9.0, 200.0,
                          depth_holes=0.03),
    "rain": Condition("rain", 40.0, 0.0, (1.0, 1.0, 1.0), 1.0, (0.55, 0.57, 0.62),
                      (0.70, 0.72, 0.76), 2.43, (0.96, 1.0, 1.05), 3.0, 45.0, wetness=1.0,
                      puddles=True, rain=1.0, depth_holes=0.07, false_returns=900.0),
    "wet": Condition("wet", 28.0, 1.8, (1.0, 0.95, 0.85), 0.6, (0.50, 0.66, 1.05),
                     (0.95, 1.0, 1.08), 1.83, (1.0, 1.0, 1.0), 2.5, 250.0, wetness=1.0,
                     puddles=True, depth_holes=0.02),
    "fire": Condition("fire", 45.0, 2.0, (1.0, 0.93, 0.82), 0.55, (0.50, 0.62, 0.95),
                      (0.95, 0.95, 0.95), 1.0, (1.0, 0.98, 0.95), 2.5, 180.0,
                      depth_holes=0.015, fire=True),
}
