"""Geometric evidence for the map: where the terrain steps by more than the robot can.

The learned detector judges a patch by what it looks like; when the light or the weather
changes, its scores drift (in rain the sun-trained model marked boxes, rubble and slopes
traversable). Height does not depend on the light. Like the step filter of an elevation
map (Fankhauser et al. 2018), every in-range depth pixel adds its world height to its
cell (each frame contributes the median of its points there); a cell standing more than
``max_step_m`` above the lowest cell within 0.2 m (``STEP_WINDOW_M``, at any resolution)
is a step the robot cannot take: walls, boxes, curbs, rubble, poles, the flanks of steep
mounds. Flat hazards (water, mud, fire) stay the detector's job.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["STEP_WINDOW_M", "WALKABLE_SLOPE_DEG", "HeightGrid", "height_sums"]

#: Horizontal reach of the step test (m): a cell is compared with the lowest cell this
#: close, at any resolution.
STEP_WINDOW_M = 0.2
#: The steepest ground the robot walks (degrees). Cells coarser than ``STEP_WINDOW_M`` are
#: compared with their neighbours, farther away; the rise such a slope makes over that
#: distance is allowed there, so a walkable slope is never a step.
WALKABLE_SLOPE_DEG = 25.0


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
    key, z, n = _cell_keys(cells), points[:, 2], len(points)
    rank = np.empty(n, np.int64)
    rank[np.argsort(z)] = np.arange(n)
    order = np.argsort(key * n + rank)  # by cell, then height: lexsort's order, ~2x faster
    key, z = key[order], z[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, n])
    keep = count >= min_points
    start, count = start[keep], count[keep]
    median = 0.5 * (z[start + (count - 1) // 2] + z[start + count // 2])
    return cells[order[start]], median


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """(N,) int64 key per (N, 2) cell (column, row), ordered by column, then row, below
    2**62 / N: the cell's index in its bounding box, or, for cells too far apart for that,
    its rank among the distinct cells."""
    lo = cells.min(axis=0)
    span = [int(c.max()) - int(c.min()) + 1 for c in cells.T]
    if span[0] * span[1] <= 2**62 // len(cells):
        return (cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])
    return np.unique(cells, axis=0, return_inverse=True)[1].reshape(-1)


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

    def steps(self, max_step_m: float, resolution: float, min_frames: int = 1) -> np.ndarray:
        """(H, W) bool: cells standing more than ``max_step_m`` above the lowest measured
        cell within ``STEP_WINDOW_M`` (cells of ``resolution`` m: a disc of
        round(0.2 / resolution) cells, at least 1; when that radius is longer than 0.2 m
        the rise allowed is at least what a ``WALKABLE_SLOPE_DEG`` slope makes over it):
        the top of a wall, box, curb or rubble heap, or the upper cells of a flank steeper
        than atan(max_step_m / 0.2 m). Only the high side counts, so the free ground at a
        wall's foot stays free."""
        h = self.heights(min_frames)
        known = np.isfinite(h)
        r = max(1, round(STEP_WINDOW_M / resolution))
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        low = ndimage.minimum_filter(np.where(known, h, np.inf),
                                     footprint=xx * xx + yy * yy <= r * r, mode="nearest")
        allowed = max(max_step_m, r * resolution * np.tan(np.radians(WALKABLE_SLOPE_DEG)))
        return known & (h - low > allowed)
