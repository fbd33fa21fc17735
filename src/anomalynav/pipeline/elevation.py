"""Geometric evidence for the map: where the terrain steps by more than the robot can.

The learned detector judges a patch by what it looks like; when the light or the weather
changes, its scores drift (in rain the sun-trained model marked boxes, rubble and slopes
traversable). Height does not depend on the light. Like the step filter of an elevation
map (Fankhauser et al. 2018), every in-range depth pixel adds its world height to its
cell (each frame contributes the median of its points there); a cell standing more than
``max_step_m`` above the lowest cell within 0.2 m is a step the robot cannot take: walls,
boxes, curbs, rubble, poles, the flanks of steep mounds. Flat hazards (water, mud, fire)
stay the detector's job.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from anomalynav.camera import ray_axes

__all__ = ["HeightGrid", "frame_points", "height_sums"]


def frame_points(depth: np.ndarray, T_world_camera: np.ndarray, K: np.ndarray,
                 depth_range: tuple[float, float], step: int = 1) -> np.ndarray:
    """(N, 3) float64 world points (m) of the (H, W) z-depth frame's valid pixels with a
    depth in ``depth_range`` (m), every ``step``-th pixel along each axis. Pass the depth
    ``data.depthclean.despeckled``: a rain drop's false return would stand as a phantom step
    in the blind zone just in front of the feet, where nothing else is measured."""
    d = np.asarray(depth, dtype=np.float64)[::step, ::step]
    lo, hi = depth_range
    rows, cols = np.nonzero(np.isfinite(d) & (d >= lo) & (d <= hi))
    x_ax, y_ax = ray_axes(K, *np.shape(depth))
    z = d[rows, cols]
    p_cam = np.stack([x_ax[cols * step] * z, y_ax[rows * step] * z, z], axis=1)
    T = np.asarray(T_world_camera, dtype=np.float64)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def height_sums(points: np.ndarray, resolution: float, min_points: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """One frame's (N, 3) world points per cell: (M, 2) int64 cells (column, row;
    floor(xy / resolution)) holding at least ``min_points`` of them, and (M,) the median
    of their heights (m). The median, not the mean:
    a rain drop's false return or a flying pixel at an edge lifts a few points of a cell
    by half a metre."""
    if len(points) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    cells = np.floor(points[:, :2] / resolution).astype(np.int64)
    order = np.lexsort((points[:, 2], cells[:, 1], cells[:, 0]))
    cells, z = cells[order], points[order, 2]
    new = np.r_[True, (np.diff(cells, axis=0) != 0).any(axis=1)]
    start = np.flatnonzero(new)
    n = np.diff(np.r_[start, len(z)])
    keep = n >= min_points
    start, n = start[keep], n[keep]
    median = 0.5 * (z[start + (n - 1) // 2] + z[start + n // 2])
    return cells[start], median


class HeightGrid:
    """Height per cell of a fixed (H, W) grid, accumulated frame by frame (``z_sum``: the
    sum of the frames' median heights, ``n``: the number of frames)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.z_sum = np.zeros(shape, dtype=np.float64)
        self.n = np.zeros(shape, dtype=np.int64)

    def add(self, rows: np.ndarray, cols: np.ndarray, z: np.ndarray) -> None:
        """Add one frame's height ``z`` (m) of the distinct cells (``rows``, ``cols``), all
        inside the grid."""
        self.z_sum[rows, cols] += z
        self.n[rows, cols] += 1

    def heights(self, min_frames: int = 1) -> np.ndarray:
        """(H, W) mean over frames of each cell's median height (m), for cells measured
        in at least ``min_frames`` frames, NaN elsewhere."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.n >= min_frames, self.z_sum / self.n, np.nan)

    def steps(self, max_step_m: float, min_frames: int = 1) -> np.ndarray:
        """(H, W) bool: cells standing more than ``max_step_m`` above the lowest measured
        cell within two cells (0.2 m at 0.1 m cells): the top of a wall, box, curb or
        rubble heap, or the upper cells of a flank steeper than atan(max_step_m / 2 cells).
        Only the high side counts, so the free ground at a wall's foot stays free."""
        h = self.heights(min_frames)
        known = np.isfinite(h)
        yy, xx = np.mgrid[-2:3, -2:3]
        low = ndimage.minimum_filter(np.where(known, h, np.inf),
                                     footprint=xx * xx + yy * yy <= 4, mode="nearest")
        return known & (h - low > max_step_m)
