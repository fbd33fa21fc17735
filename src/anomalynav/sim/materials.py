"""Surface materials: albedo, texture (scikit-image photographs or procedural), wet look.

Textures are 512x512 tiles with a mip pyramid, stored flat as uint8 so that a whole frame
is sampled with one gather. The photographs (grass, gravel, brick) ship with scikit-image
(no download); they are grey, so each material colours them with its albedo.

The validation materials (``REGOLITH`` onwards, appended so the older textures, built in
order from one random stream, stay the same) are crops of other photographs shipped with
scikit-image and scikit-learn (``PHOTO_CROPS``); the colour ones keep their own colour
variation around the material's albedo. Only the ``valsite`` world uses them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum

import cv2
import numpy as np
import skimage.data
import sklearn.datasets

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
    # validation materials (``valsite`` only); appended, so the ids above never change
    REGOLITH = 15
    MEADOW = 16
    LITTER = 17
    FLOOR = 18
    LOAM = 19
    SLURRY = 20
    SHRUB = 21


@dataclass(frozen=True)
class Material:
    """Appearance of one material.

    Attributes:
        albedo: mean linear R,G,B reflectance.
        texture: scikit-image photo name, a ``PHOTO_CROPS`` key, or a procedural kind
            (noise, fine, grain, planks).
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
    Mat.REGOLITH: Material((0.20, 0.19, 0.175), "moon", 3.0, 1.0, 0.3, 0.6),
    Mat.MEADOW: Material((0.14, 0.16, 0.07), "meadow", 0.9, 1.0, 0.2, 0.8),
    Mat.LITTER: Material((0.21, 0.14, 0.08), "fur", 0.9, 1.0, 0.2, 0.75),
    Mat.FLOOR: Material((0.30, 0.28, 0.26), "floor", 1.6, 0.6, 0.55, 0.65),
    Mat.LOAM: Material((0.15, 0.105, 0.07), "clods", 2.2, 0.9, 0.45, 0.55),
    Mat.SLURRY: Material((0.12, 0.085, 0.055), "silt", 1.0, 0.7, 0.7, 0.8),
    Mat.SHRUB: Material((0.09, 0.13, 0.05), "foliage", 0.5, 1.1, 0.15, 0.85),
}
MATERIAL_NAMES: dict[int, str] = {int(m): m.name.lower() for m in Mat}


@dataclass(frozen=True)
class PhotoCrop:
    """A crop of a photograph shipped with scikit-image or scikit-learn, used as a texture.

    Attributes:
        source: ``skimage:<name>`` (``skimage.data.<name>()``) or ``sklearn:<file>``
            (``sklearn.datasets.load_sample_image(<file>)``).
        rows, cols: (start, stop) pixel crop; colour: keep the photo's own colour variation
            (else it is made grey and the albedo colours it).
    """

    source: str
    rows: tuple[int, int]
    cols: tuple[int, int]
    colour: bool


#: Ground-like crops of real photographs (no download): lunar regolith, a lawn (the lower
#: right of ``camera``), cat fur as dry leaf litter, a garage floor, stained tissue as soil
#: clods, a cell image's smooth background as silt, and the trees of ``china.jpg``.
PHOTO_CROPS: dict[str, PhotoCrop] = {
    "moon": PhotoCrop("skimage:moon", (0, 512), (0, 512), False),
    "meadow": PhotoCrop("skimage:camera", (360, 460), (412, 512), False),
    "fur": PhotoCrop("skimage:chelsea", (0, 75), (160, 310), True),
    "floor": PhotoCrop("skimage:stereo_motorcycle", (440, 500), (370, 540), False),
    "clods": PhotoCrop("skimage:immunohistochemistry", (0, 512), (0, 512), False),
    "silt": PhotoCrop("skimage:cell", (0, 300), (0, 300), False),
    "foliage": PhotoCrop("sklearn:china.jpg", (300, 427), (520, 640), True),
}


def _photo(source: str) -> np.ndarray:
    """The full photograph named by a ``PhotoCrop.source``."""
    lib, name = source.split(":", 1)
    if lib == "sklearn":
        return np.asarray(sklearn.datasets.load_sample_image(name))
    img = getattr(skimage.data, name)()
    return np.asarray(img[0] if isinstance(img, tuple) else img)


def _seamless_photo(img: np.ndarray) -> np.ndarray:
    """Make (n, n, C) tile without seams, one axis at a time: cross-fade with the copy
    shifted half a tile along that axis, whose own seam falls where the original has full
    weight (``noise.seamless`` blends both axes at once, which leaves seams in a photo)."""
    n = img.shape[0]
    ramp = 1.0 - np.abs(np.linspace(-1.0, 1.0, n, dtype=np.float32))
    w = np.clip(2.0 * ramp, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    out = img.astype(np.float32)
    for axis in (0, 1):
        wa = w[:, None, None] if axis == 0 else w[None, :, None]
        out = wa * out + (1.0 - wa) * np.roll(out, n // 2, axis=axis)
    return out.astype(np.float32)


def photo_texture(kind: str) -> np.ndarray:
    """(512, 512, C) float32 tileable texture of a ``PHOTO_CROPS`` crop, C = 3 for colour
    crops (each channel's relative variation) else 1; luminance zero mean, unit std."""
    crop = PHOTO_CROPS[kind]
    img = _photo(crop.source)[slice(*crop.rows), slice(*crop.cols)].astype(np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if not crop.colour and img.shape[2] == 3:
        img = img @ np.float32([[0.299], [0.587], [0.114]])
    img = cv2.resize(img, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_CUBIC)
    img = _seamless_photo(img.reshape(TEX_SIZE, TEX_SIZE, -1))
    rel = img / img.mean(axis=(0, 1)) - 1.0
    lum = rel.mean(axis=2, keepdims=True)
    return ((rel - lum.mean()) / (lum.std() + 1e-6)).astype(np.float32)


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
        g = (photo_texture(spec.texture) if spec.texture in PHOTO_CROPS
             else _grey_texture(spec.texture, rng)[..., None])
        hue = periodic_noise(TEX_SIZE, rng, beta=3.0)[..., None] * np.float32(0.04)
        colour = np.asarray(spec.albedo, np.float32) * np.maximum(
            1.0 + spec.contrast * 0.35 * g + hue * np.float32([1, 0.3, -1]), 0.05)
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
