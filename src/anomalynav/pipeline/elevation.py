"""Geometric evidence for the map: where the terrain steps by more than the robot can.

The learned detector judges a patch by what it looks like; when the light or the weather
changes, its scores drift (in rain the sun-trained model marked boxes, rubble and slopes
traversable). Height does not depend on the light. Like the step filter of an elevation
map (Fankhauser et al. 2018), every in-range depth pixel adds its world height to its
cell; a cell whose mean height differs by more than ``max_step_m`` from a neighbour's
(3 x 3 cells) is a step the robot cannot take: walls, boxes, curbs, rubble, poles, the
flanks of steep mounds. Flat hazards (water, mud, fire) stay the detector's job.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from anomalynav.camera import ray_axes

__all__ = ["HeightGrid", "frame_points", "height_sums"]


def frame_points(depth: np.ndarray, T_world_camera: np.ndarray, K: np.ndarray,
                 depth_range: tuple[float, float], step: int = 1) -> np.ndarray:
    """(N, 3) float64 world points (m) of the (H, W) z-depth frame's valid pixels with a
    depth in ``depth_range`` (m), every ``step``-th pixel along each axis."""
    d = np.asarray(depth, dtype=np.float64)[::step, ::step]
    lo, hi = depth_range
    rows, cols = np.nonzero(np.isfinite(d) & (d >= lo) & (d <= hi))
    x_ax, y_ax = ray_axes(K, *np.shape(depth))
    z = d[rows, cols]
    p_cam = np.stack([x_ax[cols * step] * z, y_ax[rows * step] * z, z], axis=1)
    T = np.asarray(T_world_camera, dtype=np.float64)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def height_sums(points: np.ndarray, resolution: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (N, 3) world points per cell: (M, 2) int64 cells (column, row; floor(xy /
    resolution)), (M,) sum of their heights (m) and (M,) int64 number of points."""
    if len(points) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0), np.zeros(0, np.int64)
    cells = np.floor(points[:, :2] / resolution).astype(np.int64)
    uniq, inv, n = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    return uniq, np.bincount(inv.ravel(), weights=points[:, 2]), n.astype(np.int64)


class HeightGrid:
    """Mean height per cell of a fixed (H, W) grid, accumulated frame by frame."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.z_sum = np.zeros(shape, dtype=np.float64)
        self.n = np.zeros(shape, dtype=np.int64)

    def add(self, rows: np.ndarray, cols: np.ndarray, z_sum: np.ndarray, n: np.ndarray
            ) -> None:
        """Add ``n`` points of summed height ``z_sum`` (m) to the distinct cells
        (``rows``, ``cols``), all inside the grid."""
        self.z_sum[rows, cols] += z_sum
        self.n[rows, cols] += n

    def heights(self, min_points: int) -> np.ndarray:
        """(H, W) mean height (m) of the cells with at least ``min_points`` points, NaN
        elsewhere."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.n >= min_points, self.z_sum / self.n, np.nan)

    def steps(self, max_step_m: float, min_points: int) -> np.ndarray:
        """(H, W) bool: cells with a height whose 3 x 3 neighbourhood spans more than
        ``max_step_m`` between its highest and lowest measured cell."""
        h = self.heights(min_points)
        known = np.isfinite(h)
        top = ndimage.maximum_filter(np.where(known, h, -np.inf), size=3, mode="nearest")
        low = ndimage.minimum_filter(np.where(known, h, np.inf), size=3, mode="nearest")
        return known & (top - low > max_step_m)
