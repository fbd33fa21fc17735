"""Small ANNA-like raw patch sets with analytic geometry, for tests and benchmarks.

``make_patches(n, kind, seed)`` returns a ``PatchSet`` of n raw 32x32 patches:

- ``"flat"``: ground plane seen by a pitched camera, target 1-6 m away (horizontally),
  slight random terrain tilt (<= 3 deg), roughness noise on depth and normals;
- ``"step"``: a curb/step (riser 8-30 cm high) whose edge lies in the patch, with ground in
  front and the raised plane behind it;
- ``"wall"``: a vertical wall (0.8-2.5 m high) filling most of the patch;
- ``"noise"``: sensor garbage, every pixel independently random (colour, depth 0.2-10 m
  along the true pixel ray, normal direction): an easy anomaly for every modality, used
  for score-polarity checks.

Geometry is exact: the 32x32 pixel rays of a random window of an 848x480 pinhole image
(fx = fy = 425) are intersected with the scene's planes (nearest hit wins). Camera height
0.5-0.7 m, pitch 15-30 deg down, roll +-3 deg, so ground points have z ~ -0.6 in the
gravity-aligned, camera-centred frame. Raw arrays follow docs/design.md: depth = z-depth (m,
0 = no hit within 10 m), points = R_oc p_cam, normals = unit surface normals in the same frame
towards the camera, rgb = a textured colour.

Colour: with ``colour="similar"`` (default) every surface draws its base colour, shading and
texture from the same distribution, so RGB alone hardly separates walls from ground (as in
the paper). ``colour="distinct"`` paints risers and walls a saturated colour instead: an easy
anomaly for every modality, used for score-polarity checks.
"""

from __future__ import annotations

import functools

import numpy as np

from anomalynav.camera import R_LINK_OPTICAL, intrinsics, pixel_rays
from anomalynav.data.patchset import PATCH_SIZE, PatchSet

WIDTH, HEIGHT = 848, 480
K = intrinsics(425.0, 425.0, 424.0, 240.0)
MAX_RANGE_M = 10.0
KINDS = ("flat", "step", "wall", "noise")
#: Earth-like base colours (R, G, B): grass, soil, gravel, asphalt, sand, moss.
PALETTE = np.array([[92, 120, 60], [120, 95, 70], [135, 130, 120], [85, 85, 90],
                    [170, 150, 115], [100, 110, 75]], dtype=np.float64)


@functools.cache
def _rays() -> np.ndarray:
    """(480, 848, 3) optical-frame rays of the whole image (z = 1)."""
    return pixel_rays(K, HEIGHT, WIDTH)


def _rot(axis: int, angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations about a coordinate axis by per-sample angles (radians)."""
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros((angle.size, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r[:, axis, axis] = 1.0
    r[:, i, i], r[:, i, j], r[:, j, i], r[:, j, j] = c, -s, s, c
    return r


def _smooth_noise(rng: np.random.Generator, n: int, channels: int, cells: int = 5) -> np.ndarray:
    """(n, 32, 32, channels) bilinear up-sampled coarse Gaussian noise (unit-ish scale)."""
    coarse = rng.standard_normal((n, cells, cells, channels))
    pos = np.linspace(0.0, cells - 1.0, PATCH_SIZE)
    i0 = np.minimum(pos.astype(int), cells - 2)
    w = (pos - i0)[None, :, None, None]
    rows = coarse[:, i0] * (1 - w) + coarse[:, i0 + 1] * w
    w = w.reshape(1, 1, -1, 1)
    return rows[:, :, i0] * (1 - w) + rows[:, :, i0 + 1] * w


def make_patches(n: int, kind: str = "flat", seed: int = 0, *, colour: str = "similar",
                 modalities: str = "RGB+G+N") -> PatchSet:
    """n raw patches of one kind (see ``KINDS``); the same seed gives the same patches."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}")
    if colour not in ("similar", "distinct"):
        raise ValueError("colour must be 'similar' or 'distinct'")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    h = rng.uniform(0.5, 0.7, n)
    # Camera orientation: optical axes -> link frame, then roll and pitch (down) in gravity.
    R_oc = (_rot(1, np.radians(rng.uniform(15, 30, n)))
            @ _rot(0, np.radians(rng.uniform(-3, 3, n))) @ R_LINK_OPTICAL)
    # Terrain tilt: the scene frame is rotated by up to ~3 deg against gravity.
    R_t = _rot(0, np.radians(rng.uniform(-2, 2, n))) @ _rot(1, np.radians(rng.uniform(-2, 2, n)))
    psi = np.radians(rng.uniform(-30, 30, n))                 # facing direction of the step
    u = np.stack([np.cos(psi), np.sin(psi), np.zeros(n)], axis=1)
    dist = rng.uniform(1.0, 6.0, n)
    alpha = psi + np.radians(rng.uniform(-20, 20, n))          # azimuth of the patch centre
    if kind == "flat":
        rise = np.full(n, np.inf)
        target = np.stack([dist * np.cos(alpha), dist * np.sin(alpha), -h], axis=1)
        wall_at = np.full(n, np.inf)
    else:
        rise = rng.uniform(0.08, 0.30, n) if kind == "step" else rng.uniform(0.8, 2.5, n)
        z_t = -h + (rise * rng.uniform(0.0, 1.0, n) if kind == "step"
                    else rng.uniform(0.05, 0.8, n))
        reach = dist / np.cos(alpha - psi)
        target = np.stack([reach * np.cos(alpha), reach * np.sin(alpha), z_t], axis=1)
        wall_at = dist

    # Window of the image around the target's projection.
    p_cam = np.einsum("nji,nj->ni", R_oc, target)
    uv = K[:2, :2] @ (p_cam[:, :2] / p_cam[:, 2:]).T + K[:2, 2:]
    u0 = np.clip(np.round(uv[0] - PATCH_SIZE / 2).astype(int), 0, WIDTH - PATCH_SIZE)
    v0 = np.clip(np.round(uv[1] - PATCH_SIZE / 2).astype(int), 0, HEIGHT - PATCH_SIZE)
    off = np.arange(PATCH_SIZE)
    q = _rays()[(v0[:, None] + off)[:, :, None], (u0[:, None] + off)[:, None, :]]
    r = np.einsum("nij,nhwj->nhwi", R_oc, q)                     # gravity-frame rays
    rs = np.einsum("nji,nhwj->nhwi", R_t, r)                     # scene-frame rays

    # Ray-plane intersections (t = z-depth since q_z = 1); nearest valid hit wins.
    rz, ru = rs[..., 2], np.einsum("nhwi,ni->nhw", rs, u)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rz < 0, -h[:, None, None] / rz, np.inf)
        t_ground = np.where(t_ground * ru < wall_at[:, None, None], t_ground, np.inf)
        t_riser = np.where(ru > 0, wall_at[:, None, None] / ru, np.inf)
        z_riser = t_riser * rz + h[:, None, None]
        t_riser = np.where((z_riser >= 0) & (z_riser <= rise[:, None, None]), t_riser, np.inf)
        top = (rise - h)[:, None, None]
        t_top = np.where((rz < 0) & (top < 0), top / rz, np.inf)
        t_top = np.where(t_top * ru >= wall_at[:, None, None], t_top, np.inf)
    t_all = np.stack([t_ground, t_riser, t_top], axis=-1)
    label = np.argmin(t_all, axis=-1)                            # 0 ground, 1 riser, 2 top
    t = np.take_along_axis(t_all, label[..., None], axis=-1)[..., 0]
    valid = np.isfinite(t) & (t > 0) & (t < MAX_RANGE_M)

    normal_s = np.where((label == 1)[..., None], -u[:, None, None, :], np.array([0.0, 0, 1]))
    normals = np.einsum("nij,nhwj->nhwi", R_t, normal_s)
    normals = normals + rng.normal(0.0, 0.03, normals.shape)   # roughness
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    towards = np.einsum("nhwi,nhwi->nhw", normals, r) > 0
    normals[towards] *= -1.0
    if kind == "noise":
        t = rng.uniform(0.2, MAX_RANGE_M, t.shape)
        valid = np.ones(t.shape, dtype=bool)
        normals = rng.standard_normal(normals.shape)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        normals[np.einsum("nhwi,nhwi->nhw", normals, r) > 0] *= -1.0
    t_noisy = t + rng.normal(0.0, 1.0, t.shape) * (0.003 + 0.002 * np.where(valid, t, 0) ** 2)
    depth = np.where(valid, t_noisy, 0.0)
    points = r * depth[..., None]
    normals = np.where(valid[..., None], normals, 0.0)

    rgb = (rng.integers(0, 256, (n, PATCH_SIZE, PATCH_SIZE, 3), dtype=np.uint8)
           if kind == "noise" else _texture(rng, n, label, colour))
    names = tuple(f"synthetic/{kind}/{seed}/{i:05d}" for i in range(n))
    return PatchSet(rgb=rgb, depth=depth.astype(np.float32), points=points.astype(np.float32),
                    normals=normals.astype(np.float32), names=names, modalities=modalities)


def _texture(rng: np.random.Generator, n: int, label: np.ndarray, colour: str) -> np.ndarray:
    """(n, 32, 32, 3) uint8 colour: per-surface base x shading + smooth and fine texture."""
    base = PALETTE[rng.integers(0, len(PALETTE), (n, 3))]           # per surface
    base = base * rng.uniform(0.7, 1.15, (n, 3, 1)) + rng.normal(0, 12, (n, 3, 3))
    if colour == "distinct":
        vivid = np.array([[230.0, 30, 30], [30, 60, 235], [240, 220, 20], [220, 40, 210]])
        base[:, 1] = vivid[rng.integers(0, len(vivid), n)]
    img = base[np.arange(n)[:, None, None], label]                  # (n, 32, 32, 3)
    img = img + 18.0 * _smooth_noise(rng, n, 1) + rng.normal(0, 8.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def make_split(n_train: int = 400, n_test: int = 100, seed: int = 0,
               modalities: str = "RGB+G+N", colour: str = "similar"
               ) -> tuple[PatchSet, PatchSet, PatchSet]:
    """(train flat, test flat, test anomalies: half steps, half walls) with distinct seeds."""
    train = make_patches(n_train, "flat", seed, modalities=modalities)
    pos = make_patches(n_test, "flat", seed + 1000, modalities=modalities)
    neg = PatchSet.concat([
        make_patches(n_test - n_test // 2, "step", seed + 2000, colour=colour,
                     modalities=modalities),
        make_patches(n_test // 2, "wall", seed + 3000, colour=colour, modalities=modalities)])
    return train, pos, neg
