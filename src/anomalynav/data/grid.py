"""One grid type for every 2D map: its geometry, the fused traversability map and a path on it.

Convention (``GridGeometry``): cell (row j, column i) covers world
``x in [origin[0] + i res, origin[0] + (i + 1) res)``, ``y in [origin[1] + j res, ...)``:
row 0 is the smallest y (as nav_msgs/OccupancyGrid); ``origin`` is the lower-left corner of
cell (0, 0), in metres in the map's world frame. Images for people and for nav2 are flipped
(top row = largest y); grid_map messages are converted by ``anomalynav.ros.export``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anomalynav.errors import InputError

__all__ = ["GridGeometry", "PlannedPath", "TraversabilityMap"]


@dataclass(frozen=True)
class GridGeometry:
    """Where a regular grid of square cells lies in the world (module docstring).

    Attributes:
        origin: world (x, y) in metres of the lower-left corner of cell (0, 0).
        resolution: cell side, metres (> 0).
        shape: (rows, columns), both >= 1.
    """

    origin: tuple[float, float]
    resolution: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"grid resolution must be > 0, got {self.resolution!r}")
        if len(self.origin) != 2 or len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"grid needs origin (x, y) and shape (rows, columns) >= 1, got "
                             f"{self.origin!r}, {self.shape!r}")

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) in metres (matplotlib ``imshow`` order with origin lower)."""
        h, w = self.shape
        x0, y0 = float(self.origin[0]), float(self.origin[1])
        return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 2) world points -> rows (N,), columns (N,) and an inside-the-grid mask (N,).

        Points outside (also NaN or 1e308 ones) get a row or column just outside: -1 or H / W.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        h, w = self.shape
        with np.errstate(over="ignore", invalid="ignore"):
            f = np.floor((xy - np.asarray(self.origin, dtype=np.float64)) / self.resolution)
        f = np.clip(np.nan_to_num(f, nan=-1.0), -1, [w, h]).astype(np.int64)
        i, j = f[:, 0], f[:, 1]
        inside = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        return j, i, inside

    def centre_of(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World (x, y) of cell centres: (N, 2) float64 metres."""
        rows, cols = np.asarray(rows, dtype=np.float64), np.asarray(cols, dtype=np.float64)
        return np.stack([self.origin[0] + (cols + 0.5) * self.resolution,
                         self.origin[1] + (rows + 0.5) * self.resolution], axis=-1)


@dataclass(frozen=True, eq=False)
class TraversabilityMap:
    """A fused 2D traversability grid in the world (odometry) frame.

    Attributes:
        prob: (H, W) float32 P(traversable) per cell, NaN = unknown (never observed).
        count: (H, W) int32 number of frames that observed each cell.
        grid: where the cells lie (``GridGeometry``, shape (H, W)).
        frame_id: name of the world frame.
        meta: how the map was made (model, ramp, fusion parameters, sortie).
    """

    prob: np.ndarray
    count: np.ndarray
    grid: GridGeometry
    frame_id: str = "odom"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if np.shape(self.prob) != self.grid.shape or np.shape(self.count) != self.grid.shape:
            raise ValueError(f"map prob {np.shape(self.prob)} and count "
                             f"{np.shape(self.count)} must have the grid's shape "
                             f"{self.grid.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns)."""
        return self.grid.shape

    @property
    def resolution(self) -> float:
        """Cell side, metres."""
        return self.grid.resolution

    @property
    def origin(self) -> np.ndarray:
        """(2,) float64 world (x, y) of the lower-left corner of cell (0, 0)."""
        return np.asarray(self.grid.origin, dtype=np.float64)

    @property
    def known(self) -> np.ndarray:
        """(H, W) bool: observed at least once."""
        return self.count > 0

    def occupancy(self, free_p: float = 0.5, occupied_p: float = 0.5) -> np.ndarray:
        """(H, W) int8 trinary occupancy: 0 free (P >= free_p), 100 occupied
        (P < occupied_p), -1 unknown (unseen, or between the two thresholds)."""
        if not 0 < occupied_p <= free_p <= 1:
            raise InputError("need 0 < occupied_p <= free_p <= 1")
        p = self.prob
        known = self.known & np.isfinite(p)
        out = np.full(self.shape, -1, dtype=np.int8)
        out[known & (p >= free_p)] = 0
        out[known & (p < occupied_p)] = 100
        return out

    def cost_percent(self) -> np.ndarray:
        """(H, W) int8 round(100 (1 - P)) in 0..100, -1 unknown: nav_msgs/OccupancyGrid
        values and the nav2 raw map."""
        known = self.known & np.isfinite(self.prob)
        out = np.full(self.shape, -1, dtype=np.int8)
        out[known] = np.clip(np.rint(100.0 * (1.0 - self.prob[known])), 0, 100).astype(np.int8)
        return out


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A path through a grid.

    Attributes:
        xy: (N, 2) float64 world waypoints (cell centres, start cell first), metres.
        cells: (N, 2) int64 (row, column) of the waypoints in the planning grid.
        length: metres along the waypoints.
        cost: accumulated MCP cost (metres x cost per metre).
        params: how it was planned.
    """

    xy: np.ndarray
    cells: np.ndarray
    length: float
    cost: float
    params: dict[str, Any] = field(default_factory=dict)
