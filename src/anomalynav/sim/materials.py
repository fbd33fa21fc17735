"""Surface materials: albedo, texture (scikit-image photographs or procedural), wet look.

Textures are 512x512 tiles with a mip pyramid, stored flat as uint8 so that a whole frame
is sampled with one gather. The photographs (grass, gravel, brick) ship with scikit-image
(no download); they are grey, so each material colours them with its albedo.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum

import cv2
import numpy as np
import skimage.data

from anomalynav.sim.noise import periodic_noise, seamless

TEX_SIZE = 512
MIP_LEVELS = 7  # 512 .. 8 texels


class Mat(IntEnum):
    """Material ids stored in the world's material map."""

    ASPHALT = 0
    GRAVEL = 1
    GRASS = 2
    DIRT = 3
    SAND = 4
    CONCRETE = 5
    BRICK = 6
    RUBBLE = 7
    WOOD = 8
    BARK = 9
    FOLIAGE = 10
    WATER = 11
    MUD = 12
    ASH = 13
    METAL = 14


@dataclass(frozen=True)
class Material:
    """Appearance of one material.

    Attributes:
        albedo: mean linear R,G,B reflectance.
        texture: scikit-image photo name or a procedural kind (noise, fine, grain, planks).
        tile: metres per texture tile.
        contrast: texture modulation depth.
        gloss: specular strength when wet, 0..1.
        wet_dark: albedo factor when wet.
    """

    albedo: tuple[float, float, float]
    texture: str
    tile: float
    contrast: float
    gloss: float
    wet_dark: float


MATERIALS: dict[Mat, Material] = {
    Mat.ASPHALT: Material((0.10, 0.10, 0.105), "gravel", 0.5, 0.45, 0.9, 0.5),
    Mat.GRAVEL: Material((0.24, 0.22, 0.20), "gravel", 1.0, 0.9, 0.35, 0.6),
    Mat.GRASS: Material((0.11, 0.21, 0.05), "grass", 0.8, 0.9, 0.2, 0.8),
    Mat.DIRT: Material((0.23, 0.16, 0.10), "noise", 1.5, 0.45, 0.5, 0.55),
    Mat.SAND: Material((0.52, 0.44, 0.30), "fine", 0.8, 0.3, 0.25, 0.65),
    Mat.CONCRETE: Material((0.38, 0.37, 0.35), "noise", 2.0, 0.25, 0.55, 0.65),
    Mat.BRICK: Material((0.36, 0.15, 0.10), "brick", 1.6, 0.8, 0.25, 0.7),
    Mat.RUBBLE: Material((0.32, 0.27, 0.23), "gravel", 2.5, 1.1, 0.3, 0.65),
    Mat.WOOD: Material((0.32, 0.21, 0.11), "planks", 1.0, 0.5, 0.3, 0.7),
    Mat.BARK: Material((0.13, 0.09, 0.06), "grain", 0.8, 0.7, 0.1, 0.8),
    Mat.FOLIAGE: Material((0.05, 0.14, 0.03), "grass", 0.4, 1.2, 0.15, 0.85),
    Mat.WATER: Material((0.05, 0.055, 0.05), "noise", 2.0, 0.15, 1.0, 1.0),
    Mat.MUD: Material((0.11, 0.075, 0.045), "noise", 1.2, 0.5, 0.75, 0.8),
    Mat.ASH: Material((0.05, 0.045, 0.04), "noise", 1.0, 0.7, 0.1, 0.8),
    Mat.METAL: Material((0.30, 0.31, 0.33), "grain", 1.0, 0.2, 0.6, 0.9),
}
MATERIAL_NAMES: dict[int, str] = {int(m): m.name.lower() for m in Mat}


def _grey_texture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """(512, 512) float32 tileable grey pattern with mean 1."""
    n = TEX_SIZE
    if kind in ("grass", "gravel", "brick"):
        photo = getattr(skimage.data, kind)().astype(np.float32)
        photo = cv2.resize(photo, (n, n), interpolation=cv2.INTER_AREA)
        g = seamless(photo)
    elif kind == "noise":
        g = periodic_noise(n, rng, beta=2.2) + 0.5 * periodic_noise(n, rng, beta=1.2)
    elif kind == "fine":
        g = 0.6 * periodic_noise(n, rng, beta=1.0) + 0.4 * periodic_noise(n, rng, beta=2.5)
    elif kind == "grain":
        g = periodic_noise(n, rng, beta=2.0, aspect=6.0)
    elif kind == "planks":
        rows = np.arange(n, dtype=np.float32)[:, None]
        g = (0.5 * periodic_noise(n, rng, beta=2.0, aspect=8.0)
             - 1.5 * (np.mod(rows, n / 8) < 4).astype(np.float32))
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    g = g.astype(np.float32)
    g = (g - g.mean()) / (g.std() + 1e-6)
    return g


@dataclass(frozen=True, eq=False)
class TextureBank:
    """All material textures and their mip levels, flattened for gathering.

    Attributes:
        texels: (T, 3) uint8 colour, scaled per material by ``scale``.
        offset: (n_materials, MIP_LEVELS) int64 start of each level in ``texels``.
        scale: (n_materials,) float32 albedo of texel value 255.
        tile: (n_materials,) float32 metres per tile.
        gloss, wet_dark: (n_materials,) float32 wet appearance.
    """

    texels: np.ndarray
    offset: np.ndarray
    scale: np.ndarray
    tile: np.ndarray
    gloss: np.ndarray
    wet_dark: np.ndarray

    def sample(self, mat: np.ndarray, s: np.ndarray, t: np.ndarray,
               footprint: np.ndarray) -> np.ndarray:
        """(N, 3) float32 albedo of materials ``mat`` (N,) at surface coordinates s, t (m).

        ``footprint``: (N,) metres that one pixel covers there (chooses the mip level).
        """
        tile = self.tile[mat]
        texel = footprint * (TEX_SIZE / tile)
        level = np.clip(np.floor(np.log2(np.maximum(texel, 1.0))), 0, MIP_LEVELS - 1)
        level = level.astype(np.int64)
        size = TEX_SIZE >> level
        iu = np.floor(s / tile * size).astype(np.int64) % size
        iv = np.floor(t / tile * size).astype(np.int64) % size
        idx = self.offset[mat, level] + iv * size + iu
        return self.texels[idx].astype(np.float32) * (self.scale[mat] / 255.0)[:, None]


@functools.lru_cache(maxsize=1)
def texture_bank() -> TextureBank:
    """The textures of every material (built once per process; fixed seed)."""
    rng = np.random.default_rng(20200101)
    levels: list[np.ndarray] = []
    offsets = np.zeros((len(Mat), MIP_LEVELS), dtype=np.int64)
    scale = np.zeros(len(Mat), dtype=np.float32)
    pos = 0
    for m in Mat:
        spec = MATERIALS[m]
        g = _grey_texture(spec.texture, rng)
        hue = periodic_noise(TEX_SIZE, rng, beta=3.0)[..., None] * np.float32(0.04)
        colour = np.asarray(spec.albedo, np.float32) * np.maximum(
            1.0 + spec.contrast * 0.35 * g[..., None] + hue * np.float32([1, 0.3, -1]), 0.05)
        scale[m] = colour.max()
        img = np.clip(colour / scale[m] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        for level in range(MIP_LEVELS):
            offsets[m, level] = pos
            flat = img.reshape(-1, 3)
            levels.append(flat)
            pos += len(flat)
            if level < MIP_LEVELS - 1:
                size = img.shape[0] // 2
                img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return TextureBank(
        texels=np.concatenate(levels), offset=offsets, scale=scale,
        tile=np.array([MATERIALS[m].tile for m in Mat], np.float32),
        gloss=np.array([MATERIALS[m].gloss for m in Mat], np.float32),
        wet_dark=np.array([MATERIALS[m].wet_dark for m in Mat], np.float32))
