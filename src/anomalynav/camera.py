"""Pinhole camera geometry: intrinsics, projection and back-projection (optical frame).

Optical frame: x right, y down, z forward. Poses ``T_world_camera`` are 4x4 float64 and map
camera-frame points into the (gravity-aligned, z-up) world frame.
"""

from __future__ import annotations

import numpy as np

#: Rotation taking optical-frame axes into a REP 103 body/link frame (x fwd, y left, z up).
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 float64 camera matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def ray_axes(K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the pixel grid, separably.

    Returns ``(x, y)``: (W,) float64 ``(u - cx) / fx`` per column and (H,) float64
    ``(v - cy) / fy`` per row, so that the ray of pixel (v, u) is ``[x[u], y[v], 1]``
    (optical frame, z component 1; pixel centres at integer coordinates). Assumes K has no
    skew, as ``intrinsics`` builds it.
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    x = (np.arange(width, dtype=np.float64) - cx) / fx
    y = (np.arange(height, dtype=np.float64) - cy) / fy
    return x, y


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 rays q = K^-1 [u, v, 1] per pixel centre (z component 1)."""
    x, y = ray_axes(K, height, width)
    out = np.ones((height, width, 3), dtype=np.float64)
    out[..., 0] = x[None, :]
    out[..., 1] = y[:, None]
    return out


def back_project(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) z-depth in metres -> (H, W, 3) float32 camera-frame points (0 where invalid)."""
    depth = np.asarray(depth, dtype=np.float64)
    pts = pixel_rays(K, *depth.shape) * depth[..., None]
    return pts.astype(np.float32)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame points -> ((N, 2) float64 pixel coordinates u, v; (N,) depth z)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
    return uv, z


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out
