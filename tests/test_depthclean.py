"""Depth speckles (rain drops): dropped for the map, filled for the network, kept for
surfaces large enough to be real."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from anomalynav.camera import R_LINK_OPTICAL, intrinsics
from anomalynav.data.depthclean import despeckled, speckles_filled
from anomalynav.data.grid import GridGeometry
from anomalynav.data.modalities import Preprocessing
from anomalynav.errors import InputError
from anomalynav.pipeline.mapping import FusionGrid, FusionParams

H, W = 120, 160
K = intrinsics(100.0, 100.0, 79.5, 59.5)
DROPS = [(30, 20), (80, 60), (120, 90), (50, 100), (140, 30)]  # (u, v)


def ground() -> np.ndarray:
    """(H, W) float32 depth of a slanted surface, 2 m at the top to 1.4 m at the bottom,
    with a hole (no return) and a box 20 px x 20 px standing 0.3 m proud."""
    v = np.arange(H, dtype=np.float32)[:, None]
    depth = np.broadcast_to(2.0 - 0.005 * v, (H, W)).copy()
    depth[5:15, 140:155] = 0.0
    depth[70:90, 10:30] -= 0.3
    return depth


def rained(depth: np.ndarray) -> np.ndarray:
    """``depth`` with rain drops: disks of radius 3 px returning 0.5 m."""
    out = depth.copy()
    for u, v in DROPS:
        cv2.circle(out, (u, v), 3, 0.5, -1)
    return out


def drop_mask() -> np.ndarray:
    return rained(np.zeros((H, W), np.float32)) > 0


def test_drops_are_dropped_or_filled_and_real_surfaces_kept() -> None:
    clean, wet = ground(), rained(ground())
    drops = drop_mask()
    dropped = despeckled(wet)
    assert (dropped[drops] == 0).all()
    np.testing.assert_array_equal(dropped[~drops], clean[~drops])  # the box and hole stay
    filled = speckles_filled(wet)
    assert filled.dtype == np.float32
    np.testing.assert_array_equal(filled[~drops], clean[~drops])
    # each drop pixel takes the depth of the nearest ground pixel: within 4 rows of it
    np.testing.assert_allclose(filled[drops], clean[drops], atol=0.005 * 4 + 1e-6)
    assert (filled[5:15, 140:155] == 0).all()  # no return stays no return
    np.testing.assert_array_equal(speckles_filled(clean), clean)
    np.testing.assert_array_equal(speckles_filled(np.zeros((H, W))), np.zeros((H, W)))


def test_filled_frames_give_the_network_the_ground_behind_the_drops() -> None:
    """The normals of a rained frame, filled, match the dry frame's almost everywhere; raw,
    every drop spoils the 15 px FALS window around it."""
    R = R_LINK_OPTICAL @ np.array([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]]).T
    rgb = np.full((H, W, 3), 128, np.uint8)
    dry, _ = Preprocessing("G+N").frame_input(rgb, ground(), K, R)
    raw, _ = Preprocessing("G+N", fill_speckles=False).frame_input(rgb, rained(ground()), K, R)
    filled, _ = Preprocessing("G+N").frame_input(rgb, rained(ground()), K, R)
    off_raw = (np.abs(raw - dry) > 0.02).any(axis=0).mean()
    off_filled = (np.abs(filled - dry) > 0.02).any(axis=0).mean()
    assert off_raw > 0.05 and off_filled < off_raw / 5


def test_a_drop_neither_condemns_nor_lifts_the_ground_in_front_of_the_feet() -> None:
    """Looking down from 1.5 m on level ground scored traversable, drops 1 m nearer and
    scored anomalous: every cell gets the dry frame's evidence, and none is a step."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, 1.5]
    depth = rained(np.full((H, W), 1.5, np.float32))
    logit = np.where(drop_mask(), -4.0, 3.0).astype(np.float32)
    params = FusionParams(max_range_m=10.0, border_px=0, min_pixels=1,
                          full_confidence_cos=0.0)
    grid = GridGeometry((-3.0, -3.0), 0.1, (60, 60))
    dry, wet = FusionGrid(grid, K, params), FusionGrid(grid, K, params)
    dry.add_frame(np.full((H, W), 1.5, np.float32), np.full((H, W), 3.0, np.float32), T)
    wet.add_frame(depth, logit, T)
    seen = wet.count > 0
    assert seen.sum() > 100
    np.testing.assert_array_equal(wet.count, dry.count)
    np.testing.assert_allclose(wet.L, dry.L, rtol=1e-12)
    assert not wet.steps().any()


@pytest.mark.parametrize("value", [1, "yes", None])
def test_fill_speckles_must_be_a_bool(value: object) -> None:
    with pytest.raises(InputError, match="fill_speckles"):
        Preprocessing("RGB", fill_speckles=value)  # type: ignore[arg-type]


def test_sparse_depth_keeps_its_pixels_with_despeckle_off() -> None:
    """Isolated valid pixels are speckles by definition: dropped by default, kept when the
    fusion is told its depth is sparse."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, 1.5]
    depth = np.zeros((H, W), np.float32)
    depth[20:100:10, 20:140:10] = 1.5
    logit = np.full((H, W), 3.0, np.float32)
    grid = GridGeometry((-3.0, -3.0), 0.1, (60, 60))
    counts = []
    for despeckle in (True, False):
        params = FusionParams(max_range_m=10.0, border_px=0, min_pixels=1, despeckle=despeckle)
        fusion = FusionGrid(grid, K, params)
        fusion.add_frame(depth, logit, T)
        counts.append(int((fusion.count > 0).sum()))
    assert counts == [0, 96]
    with pytest.raises(InputError, match="despeckle"):
        FusionParams(despeckle="no")  # type: ignore[arg-type]


def test_noisy_far_ground_is_no_speckle_and_islands_are_not_given_far_depth() -> None:
    """A D435's depth noise (0.0038 z^2 m) on ground 3-10 m away stays as measured: in
    inverse depth no patch of it stands apart (an absolute 0.1 m cut 85-100 % of the ground
    beyond 5 m into speckles, and the fill made it a wall of the nearest depth). An island
    of depth among holes is left invalid, never given depth from metres away."""
    rng = np.random.default_rng(0)
    z = np.broadcast_to(np.linspace(10.0, 3.0, H, dtype=np.float64)[:, None], (H, W))
    noisy = np.rint((z + rng.normal(0.0, 1.0, z.shape) * 0.0038 * z**2) * 1000) / 1000
    assert np.array_equal(speckles_filled(noisy), noisy.astype(np.float32))
    assert np.array_equal(despeckled(noisy), noisy)
    island = np.zeros((H, W))
    island[:40] = 2.0            # measured ground at the top
    island[100:105, 70:75] = 5.0  # a 25 px island 60 px below it, holes around
    filled = speckles_filled(island)
    assert (filled[100:105, 70:75] == 0).all() and (filled[:40] == 2.0).all()
