"""Geometric modalities: gravity-aligned points (G), FALS normals (N, A), stacking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from anomalynav.camera import R_LINK_OPTICAL, intrinsics, pixel_rays
from anomalynav.data import modalities as mod
from anomalynav.data.modalities import (
    FrameGeometry,
    ModalitySet,
    fals_normals,
    frame_geometry,
    frame_stack,
    gravity_points,
    stack,
)

H, W = 480, 848
K = intrinsics(425.0, 425.0, 424.0, 238.0)  # RealSense D435 depth at 848x480


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_rotation(pitch_down_deg: float = 0.0, yaw: float = 0.0, roll: float = 0.0):
    """R_oc of a camera looking along the body x axis, pitched down (REP 103: +pitch = down)."""
    return rot_z(yaw) @ rot_y(np.radians(pitch_down_deg)) @ rot_x(roll) @ R_LINK_OPTICAL


def plane_depth(R_oc, normal, dist, K=K, shape=(H, W), z_max=10.0):
    """Z-depth of the plane {p : normal . p = -dist} (gravity frame, camera-centred) by
    ray-plane intersection; ``normal`` points towards the camera. 0 where missed/beyond z_max."""
    rays = pixel_rays(K, *shape) @ np.asarray(R_oc).T  # gravity-frame rays, optical z = 1
    den = rays @ np.asarray(normal, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -dist / den
    t[(den >= 0) | ~np.isfinite(t) | (t > z_max)] = 0.0
    return t.astype(np.float32)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between (..., 3) vectors, in degrees, accurate near 0."""
    a = np.asarray(a, dtype=np.float64)
    b = np.broadcast_to(np.asarray(b, dtype=np.float64), a.shape)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


OBLIQUE = unit([-0.5, 0.3, 0.8])
PLANES = {
    "ground_pitch10": (camera_rotation(10), (0.0, 0.0, 1.0), 0.5),
    "ground_pitch30": (camera_rotation(30), (0.0, 0.0, 1.0), 0.5),
    "ground_pitch45": (camera_rotation(45), (0.0, 0.0, 1.0), 0.6),
    "ground_pitch60": (camera_rotation(60, roll=0.1), (0.0, 0.0, 1.0), 0.4),
    "wall": (camera_rotation(20, yaw=0.2), (-1.0, 0.0, 0.0), 3.0),
    "oblique": (camera_rotation(30, yaw=0.4), OBLIQUE, 2.0),
}


# ---------------------------------------------------------------------------- FALS normals

@pytest.mark.parametrize("name", list(PLANES))
def test_fals_normals_of_planes_within_one_degree(name):
    R, n, dist = PLANES[name]
    depth = plane_depth(R, n, dist)
    normals, valid = fals_normals(depth, K, R)
    assert normals.shape == (H, W, 3) and normals.dtype == np.float32
    assert valid.shape == (H, W) and valid.dtype == bool
    on_plane = depth > 0
    assert valid[on_plane].mean() > 0.95  # a noise-free plane is valid almost everywhere
    err = angle_deg(normals[valid], n)
    print(f"{name}: max error {err.max():.5f} deg over {valid.sum()} px")
    assert err.max() < 1.0
    assert err.max() < 0.01  # noise-free: only float32 depth rounding remains (~1e-4 deg)


def _direct_fals(d: np.ndarray, R: np.ndarray, i: int, j: int, window: int = 15):
    """The FALS normal of pixel (i, j) by a direct least-squares fit over its window, or
    None where fals_normals must call it invalid: the oracle for the running sums."""
    r = window // 2
    apart = lambda a, b: (a > 0) & (b > 0) & ((a > 1.25 * b) | (b > 1.25 * a))  # noqa: E731
    jump = np.zeros(d.shape, bool)
    for axis, step in ((0, 1), (0, -1), (1, 1), (1, -1)):
        # the next valid depth in this direction, across up to r holes (0: none)
        nxt = np.zeros_like(d)
        for k in range(r, 0, -1):  # nearest last, so it wins
            shifted = np.zeros_like(d)
            src = [slice(None)] * 2
            dst = [slice(None)] * 2
            src[axis] = slice(k, None) if step > 0 else slice(None, -k)
            dst[axis] = slice(None, -k) if step > 0 else slice(k, None)
            shifted[tuple(dst)] = d[tuple(src)]
            nxt = np.where(shifted > 0, shifted, nxt)
        jump |= apart(d, nxt)
    rows, cols = slice(max(i - r, 0), i + r + 1), slice(max(j - r, 0), j + r + 1)
    vv, uu = np.nonzero(d[rows, cols] > 0)
    vv, uu = vv + rows.start, uu + cols.start
    if d[i, j] <= 0 or jump[rows, cols].any() or len(vv) < 0.5 * window**2:
        return None
    A = np.stack([np.ones(len(vv)), uu - j, vv - i], axis=1).astype(np.float64)
    cov = np.cov(A[:, 1:].T, bias=True)
    if np.linalg.det(cov) <= 0.05 * ((window**2 - 1) / 12.0) ** 2:
        return None
    (w0, gu, gv), *_ = np.linalg.lstsq(A, 1.0 / d[vv, uu].astype(np.float64), rcond=None)
    n = np.array([K[0, 0] * gu, K[1, 1] * gv, w0 - gu * (j - K[0, 2]) - gv * (i - K[1, 2])])
    return -(R @ n) / np.linalg.norm(n)


def test_fals_running_sums_match_a_direct_fit_at_band_edges_and_any_thread_count():
    """Holes, depth jumps and noise; pixels on the bands' first and last rows and at the
    image border agree with a per-pixel least-squares fit, and the normals are the same
    bytes with 1 and 2 threads (the bands are fixed, not one per thread)."""
    from anomalynav.cores import thread_limit

    rng = np.random.default_rng(5)
    R, n, dist = PLANES["oblique"]
    depth = plane_depth(R, n, dist)
    depth = depth * (1 + 0.05 * np.sin(np.arange(W) / 40.0))[None, :]
    depth = (depth + rng.normal(size=depth.shape) * 0.002 * depth**2).astype(np.float32)
    depth[rng.random(depth.shape) < 0.08] = 0  # holes
    depth[100:140, 300:360] *= 0.6  # a box in front: depth jumps around it, across a band edge
    with thread_limit(1):
        one, valid = fals_normals(depth, K, R)
    with thread_limit(2):
        two, valid2 = fals_normals(depth, K, R)
    assert np.array_equal(one, two) and np.array_equal(valid, valid2)
    edges = [0, 3, mod.BAND_ROWS - 1, mod.BAND_ROWS, 2 * mod.BAND_ROWS + 1, H - 1]
    pixels = [(i, j) for i in edges for j in (0, 5, 290, 330, 423, W - 1)]
    # windows whose last row or column just reaches one side of the box's edge
    pixels += [(120, 292), (120, 293), (120, 367), (92, 330), (93, 330), (147, 330)]
    pixels += [tuple(p) for p in rng.integers((0, 0), (H, W), (150, 2))]
    checked = 0
    for i, j in pixels:
        expected = _direct_fals(depth, R, i, j)
        assert valid[i, j] == (expected is not None), (i, j)
        if expected is not None:
            assert angle_deg(one[i, j], expected) < 1e-3, (i, j)
            checked += 1
    assert checked > 60  # most of the sample is a fitted normal, not only invalid pixels


@pytest.mark.parametrize("window", [5, 11, 21, 31])
def test_window_is_configurable_and_well_conditioned(window):
    R, n, dist = PLANES["oblique"]
    depth = plane_depth(R, n, dist)
    normals, valid = fals_normals(depth, K, R, window=window)
    assert valid[depth > 0].mean() > 0.9
    assert angle_deg(normals[valid], n).max() < 0.1  # small windows too: no conditioning loss


@pytest.mark.parametrize("window", [0, 4, 2])
def test_bad_window_rejected(window):
    with pytest.raises(ValueError):
        fals_normals(np.ones((20, 20), np.float32), K, np.eye(3), window=window)


def test_normals_unit_length_and_towards_camera_with_noise():
    rng = np.random.default_rng(1)
    R, n, dist = PLANES["oblique"]
    depth = plane_depth(R, n, dist)
    # Bumpy surface plus D435-like noise (sigma_z = 0.0038 z^2).
    v, u = np.mgrid[0:H, 0:W]
    depth = depth * (1 + 0.05 * np.sin(u / 40.0) * np.cos(v / 30.0))
    depth = (depth + rng.normal(size=depth.shape) * 0.0038 * depth**2).astype(np.float32)
    depth[plane_depth(R, n, dist) == 0] = 0
    normals, valid = fals_normals(depth, K, R)
    assert valid.mean() > 0.5
    length = np.linalg.norm(normals, axis=-1)
    np.testing.assert_allclose(length[valid], 1.0, atol=1e-5)
    assert np.all(normals[~valid] == 0)
    points = gravity_points(depth, K, R)
    assert np.all(np.sum(normals * points, axis=-1)[valid] < 0)  # n . p < 0: faces the camera


def test_ground_with_d435_noise_stays_valid_and_accurate():
    """Grazing ground out to 10 m with sensor noise is not mistaken for depth jumps."""
    rng = np.random.default_rng(2)
    R = camera_rotation(10)
    clean = plane_depth(R, (0, 0, 1), 0.5)
    noisy = (clean + rng.normal(size=clean.shape) * 0.0038 * clean**2).astype(np.float32)
    noisy[clean == 0] = 0
    normals, valid = fals_normals(noisy, K, R)
    assert valid[clean > 0].mean() > 0.95
    assert np.median(angle_deg(normals[valid], (0, 0, 1))) < 2.0


def test_invalid_where_depth_missing_or_window_too_sparse():
    R, n, dist = PLANES["ground_pitch45"]
    depth = plane_depth(R, n, dist)
    depth[300, 400] = 0.0
    depth[310, 410] = np.nan  # NaN / inf also count as missing
    depth[320, 420] = np.inf
    normals, valid = fals_normals(depth, K, R)
    for v, u in ((300, 400), (310, 410), (320, 420)):
        assert not valid[v, u] and np.all(normals[v, u] == 0)
        assert valid[v, u + 1]  # neighbours are fine: masked sums skip the hole
    assert np.isfinite(normals).all()
    # Image borders: a corner window is 8x8 of 15x15 (28 % < 50 %); an edge one 8x15 (53 %).
    assert not valid[0, 0] and not valid[H - 1, W - 1]
    assert valid[H - 1, W // 2]

    rng = np.random.default_rng(0)
    sparse = depth.copy()
    sparse[rng.random(depth.shape) < 0.7] = 0  # ~30 % of each window valid
    _, valid = fals_normals(sparse, K, R)
    assert not valid.any()
    normals, valid = fals_normals(sparse, K, R, min_valid_fraction=0.2)
    assert valid[sparse > 0].mean() > 0.9
    assert angle_deg(normals[valid], n).max() < 1.0

    holey = depth.copy()
    holey[rng.random(depth.shape) < 0.3] = 0  # 70 % valid: masked fit stays exact
    normals, valid = fals_normals(holey, K, R)
    assert valid[holey > 0].mean() > 0.9
    assert angle_deg(normals[valid], n).max() < 1.0


def test_nearly_collinear_support_is_invalid():
    R, n, dist = PLANES["wall"]
    depth = plane_depth(R, n, dist)
    lines = np.zeros_like(depth)
    lines[240:242] = depth[240:242]  # two rows: no plane can be fixed across them
    lines[300:316] = depth[300:316]  # a 16-row band: fine
    normals, valid = fals_normals(lines, K, R, min_valid_fraction=0.05)
    assert not valid[240:242].any()
    assert valid[300:316, 20:-20].all()
    assert angle_deg(normals[valid], n).max() < 0.01


def test_valid_mask_excludes_depth_jump_edges():
    R = R_LINK_OPTICAL  # level camera looking along +x
    depth = np.full((H, W), 6.0, np.float32)  # far background
    depth[:, 300:548] = 2.0  # fronto-parallel wall in front of it
    normals, valid = fals_normals(depth, K, R, window=15)
    dist_to_edge = np.minimum(np.abs(np.arange(W) - 299.5), np.abs(np.arange(W) - 547.5))
    near = dist_to_edge < 7.5  # window reaches across the edge
    far = (dist_to_edge > 8) & (np.arange(W) > 8) & (np.arange(W) < W - 9)
    rows = slice(10, H - 10)
    assert not valid[rows][:, near].any()
    assert valid[rows][:, far].all()
    assert angle_deg(normals[valid], (-1.0, 0.0, 0.0)).max() < 1e-3
    # The threshold is what removes them: with a huge max_jump the edge becomes "valid".
    _, valid_loose = fals_normals(depth, K, R, window=15, max_jump=10.0)
    assert valid_loose[rows][:, near].all()


@pytest.mark.parametrize("band", [0, 1, 2, 4, 7])
def test_a_depth_jump_is_seen_across_the_holes_between_its_surfaces(band: int):
    """A stereo camera leaves 1-4 px without depth between the two surfaces of an occlusion
    edge; windows spanning the edge must still be invalid (they gave blended normals up to
    81 degrees off, marked valid), not only where the two surfaces touch."""
    R = R_LINK_OPTICAL
    depth = np.full((H, W), 3.0, np.float32)  # a wall at 3 m
    depth[:, 300:548] = 1.5                   # a box face in front of it
    depth[:, 300 - band:300] = 0.0             # the occlusion shadow
    normals, valid = fals_normals(depth, K, R, window=15)
    rows = slice(10, H - 10)
    assert valid[rows].any()
    assert angle_deg(normals[valid], (-1.0, 0.0, 0.0)).max() < 1e-3


def test_yaw_does_not_change_g_or_n():
    k = intrinsics(106.25, 106.25, 106.0, 59.5)
    shape = (120, 212)
    R0 = camera_rotation(25)
    depth = plane_depth(R0, unit([-0.2, 0.1, 1.0]), 0.7, K=k, shape=shape, z_max=30.0)
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    depth = (depth * (1 + 0.1 * np.sin(u / 9.0) + 0.05 * np.cos(v / 7.0))).astype(np.float32)
    ref, valid_ref = frame_stack("G+N+A", None, depth, k, R0, window=11)
    for yaw in (0.7, -2.3, np.pi):
        got, valid = frame_stack("G+N+A", None, depth, k, rot_z(yaw) @ R0, window=11)
        np.testing.assert_array_equal(valid, valid_ref)
        np.testing.assert_allclose(got, ref, atol=2e-5)
    assert valid_ref.mean() > 0.5
    # Pitch does change them (the test can fail).
    other, _ = frame_stack("G+N+A", None, depth, k, camera_rotation(35), window=11)
    assert np.abs(other - ref).max() > 0.05


# ------------------------------------------------------------------------- gravity points, G

def test_gravity_points_and_g_of_ground_below_pitched_camera():
    h = 0.6
    R = camera_rotation(12, yaw=0.3)
    depth = plane_depth(R, (0, 0, 1), h, z_max=40.0)  # ground out to 40 m; sky is 0
    points = gravity_points(depth, K, R)
    assert points.shape == (H, W, 3) and points.dtype == np.float32
    on = depth > 0
    assert 0.3 < on.mean() < 1.0
    np.testing.assert_allclose(points[..., 2][on], -h, atol=1e-5)  # height below camera
    assert np.all(points[~on] == 0)
    # Analytic: p = R K^-1 [u, v, 1] z.
    expected = (pixel_rays(K, H, W) @ R.T) * depth[..., None].astype(np.float64)
    np.testing.assert_allclose(points, expected, rtol=1e-5, atol=1e-5)

    g = stack("G", points=points)
    assert g.shape == (2, H, W)
    horz = np.hypot(expected[..., 0], expected[..., 1])
    inside = on & (horz < 9.99)
    beyond = on & (horz > 10.01)
    assert inside.any() and beyond.any()
    np.testing.assert_allclose(g[1][inside], -h / 10, atol=1e-6)  # g_vert = -h/10
    np.testing.assert_allclose(g[0][inside], horz[inside] / 10, rtol=1e-5)
    assert np.all(g[:, beyond] == 0) and np.all(g[:, ~on] == 0)  # > 10 m zeroed; no depth 0


def test_stack_g_zeroing_rules():
    pts = np.array([[3.0, 4.0, -1.0],   # horz 5 m: kept
                    [6.0, 8.0, 0.0],    # horz exactly 10 m: kept
                    [6.0, 8.1, 0.0],    # horz > 10 m: zeroed
                    [1.0, 0.0, 10.0],   # vert exactly +10 m: kept
                    [1.0, 0.0, 10.5],   # vert > +10 m: zeroed
                    [1.0, 0.0, -12.0]], dtype=np.float32)  # far below: kept (as ANNA)
    g = stack("G", points=pts[:, None, :])[..., 0]  # (H=6, W=1, 3) -> (2, 6)
    np.testing.assert_allclose(g[0], [0.5, 1.0, 0.0, 0.1, 0.0, 0.1], atol=1e-6)
    np.testing.assert_allclose(g[1], [-0.1, 0.0, 0.0, 1.0, 0.0, -1.2], atol=1e-6)


# ---------------------------------------------------------------------------------- stacking

def test_stack_matches_anna_formulas_in_canonical_order():
    rng = np.random.default_rng(3)
    n, s = 2, 8
    rgb = rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8)
    depth = rng.uniform(0, 12, (n, s, s)).astype(np.float32)
    points = rng.uniform(-8, 8, (n, s, s, 3)).astype(np.float32)
    normals = rng.normal(size=(n, s, s, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    ms = ModalitySet.parse("a+n+G+d+rgb")
    assert str(ms) == "RGB+D+G+N+A" and ms.n_channels == 9
    x = stack("A+N+G+D+RGB", rgb=rgb, depth=depth, points=points, normals=normals)
    assert x.shape == (n, 9, s, s) and x.dtype == np.float32
    np.testing.assert_allclose(x[:, 0:3], np.moveaxis(rgb, -1, 1) / 255.0, atol=1e-7)
    np.testing.assert_allclose(x[:, 3], depth / 10.0, rtol=1e-6)
    horz = np.hypot(points[..., 0], points[..., 1]) / 10
    vert = points[..., 2] / 10
    keep = (horz <= 1) & (vert <= 1)
    np.testing.assert_allclose(x[:, 4], np.where(keep, horz, 0), rtol=1e-6)
    np.testing.assert_allclose(x[:, 5], np.where(keep, vert, 0), rtol=1e-6)
    nh, nv = np.hypot(normals[..., 0], normals[..., 1]), normals[..., 2]
    np.testing.assert_allclose(x[:, 6], nh, rtol=1e-6)
    np.testing.assert_allclose(x[:, 7], nv, rtol=1e-6)
    np.testing.assert_allclose(x[:, 8], np.arctan2(nv, nh) / np.pi, rtol=1e-6, atol=1e-7)
    assert np.abs(x[:, 8]).max() <= 0.5 + 1e-6  # n_horz >= 0: angle in [-pi/2, pi/2] / pi

    depth[0, 0, 0] = np.nan
    points[0, 1, 1] = np.nan
    normals[1, 2, 2] = np.inf
    x = stack("D+G+N+A", depth=depth, points=points, normals=normals)
    assert np.isfinite(x).all()


# ------------------------------------------------------------------------------ frame stack

@pytest.fixture(scope="module")
def frame():
    R = camera_rotation(30)
    depth = plane_depth(R, (0, 0, 1), 0.5)
    depth[200:260, 100:160] = 0.0  # a hole
    depth[100, 600] = np.nan
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    return rgb, depth, R


def test_frame_stack_rgb_only(frame, monkeypatch):
    rgb, _, _ = frame
    monkeypatch.setattr(mod, "fals_normals", _forbidden)
    x, valid = frame_stack("RGB", rgb, None, None, None)
    assert x.shape == (3, H, W) and x.dtype == np.float32
    assert valid.shape == (H, W) and valid.all()
    np.testing.assert_allclose(x, np.moveaxis(rgb, -1, 0) / 255.0, atol=1e-7)


def test_frame_stack_depth_only(frame, monkeypatch):
    rgb, depth, R = frame
    monkeypatch.setattr(mod, "fals_normals", _forbidden)  # D needs no normals
    x, valid = frame_stack("D", rgb, depth, K, R)
    assert x.shape == (1, H, W)
    good = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(valid, good)
    assert np.isfinite(x).all() and np.all(x[0][~good] == 0)
    np.testing.assert_allclose(x[0][good], depth[good] / 10, rtol=1e-6)
    x, valid_g = frame_stack("RGB+G", rgb, depth, K, R)  # G needs no normals either
    assert x.shape == (5, H, W)
    np.testing.assert_array_equal(valid_g, good)


def test_frame_stack_rgb_g_n(frame):
    rgb, depth, R = frame
    x, valid = frame_stack("RGB+G+N", rgb, depth, K, R)
    assert x.shape == (7, H, W) and x.dtype == np.float32
    assert np.isfinite(x).all()
    geo = frame_geometry(depth, K, R)
    assert isinstance(geo, FrameGeometry)
    with pytest.raises(dataclasses.FrozenInstanceError):
        geo.points = None
    np.testing.assert_array_equal(valid, geo.valid_normals)
    assert not (geo.valid_normals & ~geo.valid_depth).any()
    assert not valid[200:260, 100:160].any() and not valid[100, 600]
    assert 0.9 < valid.mean() < 1.0
    expected = stack("RGB+G+N", rgb=rgb, points=geo.points, normals=geo.normals)
    np.testing.assert_array_equal(x, expected)
    np.testing.assert_allclose(x[0:3], np.moveaxis(rgb, -1, 0) / 255.0, atol=1e-7)  # RGB kept
    assert np.all(x[3:][:, ~geo.valid_depth] == 0)
    assert np.all(x[5:7][:, ~valid] == 0)
    # Ground: n = (0, 0, 1) -> n_horz 0, n_vert 1; g_vert = -0.05 where G is kept.
    np.testing.assert_allclose(x[5][valid], 0.0, atol=1e-4)
    np.testing.assert_allclose(x[6][valid], 1.0, atol=1e-6)
    kept = valid & (x[3] > 0)
    np.testing.assert_allclose(x[4][kept], -0.05, atol=1e-6)


def test_frame_stack_d_a(frame):
    _, depth, R = frame
    x, valid = frame_stack("D+A", None, depth, K, R, window=11)
    assert x.shape == (2, H, W)
    _, valid_n = fals_normals(depth, K, R, window=11)
    np.testing.assert_array_equal(valid, valid_n)
    assert np.all(x[1][~valid] == 0)
    np.testing.assert_allclose(x[1][valid], 0.5, atol=1e-5)  # ground: atan2(1, 0) / pi


def test_frame_stack_needs_its_inputs(frame):
    rgb, depth, R = frame
    with pytest.raises(ValueError):
        frame_stack("RGB+D", None, depth, K, R)
    with pytest.raises(ValueError):
        frame_stack("G", rgb, None, K, R)
    with pytest.raises(ValueError):
        frame_stack("N", rgb, depth, None, R)
    with pytest.raises(ValueError):
        frame_stack("RGB+D", rgb[:-1], depth, K, R)


def _forbidden(*args, **kwargs):
    raise AssertionError("normals computed although no N or A was requested")
