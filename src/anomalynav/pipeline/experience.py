"""The robot's own experience as map evidence: the ground it stood and stepped on.

Every foothold is the paper's own supervision signal (Sec. III-A), and the ground under the
robot's body along the path it walked held the robot. Both are traversable by construction,
so the map marks them known and traversable whatever a frame's pixels said. This also puts
the robot's own poses (its start included) inside the map: the camera never sees where the
robot stands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anomalynav.data.sortie import Sortie
from anomalynav.errors import InputError

__all__ = ["Experience", "experience_cells", "start_xy", "walked_cells"]

#: Points of the swept path handled at once (bounds the memory of the disc offsets).
_CHUNK = 4096
#: Most resampled points of the camera's path (a 1000 km walk at 0.1 m cells).
MAX_PATH_POINTS = 20_000_000


@dataclass(frozen=True)
class Experience:
    """Where the robot itself walked, as discs of known traversable cells.

    Attributes:
        foot_radius_m: radius around every foothold (x, y) whose cells are traversable.
        body_radius_m: radius around the ground point below the camera, swept along the
            camera's path between consecutive frames (the body passed over it).
    """

    foot_radius_m: float = 0.15
    body_radius_m: float = 0.25

    def __post_init__(self) -> None:
        for name in ("foot_radius_m", "body_radius_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)
                    and 0 <= value <= 2.0):
                raise InputError(f"{name} must be between 0 and 2 m, got {value!r}")


def start_xy(sortie: Sortie) -> tuple[float, float]:
    """World (x, y) in metres of the ground point below the camera at the sortie's first frame."""
    x, y = sortie.poses[0, :2, 3]
    return float(x), float(y)


def swept_path(xy: np.ndarray, step: float) -> np.ndarray:
    """The (N, 2) polyline ``xy`` resampled at most ``step`` metres apart (its points kept)."""
    if len(xy) < 2:
        return xy
    seg = np.diff(xy, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step)).astype(np.int64)
    parts = [xy[i] + seg[i] * (np.arange(n[i])[:, None] / n[i]) for i in range(len(seg))]
    return np.concatenate([*parts, xy[-1:]])


def _mark_discs(mask: np.ndarray, lo: np.ndarray, centres: np.ndarray, radius: float,
                res: float) -> None:
    """Set the cells of ``mask`` (rows, columns from cell ``lo``) whose centres lie within
    ``radius`` of one of the (N, 2) world points, and each point's own cell."""
    k = math.ceil(radius / res)
    axis = np.arange(-k, k + 1)
    off = np.stack(np.meshgrid(axis, axis), axis=-1).reshape(-1, 2)
    for start in range(0, len(centres), _CHUNK):
        c = centres[start:start + _CHUNK]
        cells = np.floor(c / res).astype(np.int64)[:, None, :] + off[None, :, :]
        gap = (cells + 0.5) * res - c[:, None, :]
        keep = (np.hypot(gap[..., 0], gap[..., 1]) <= radius) | (off == 0).all(axis=1)
        hit = cells[keep] - lo
        mask[hit[:, 1], hit[:, 0]] = True


def experience_cells(sortie: Sortie, res: float, experience: Experience,
                     max_cells: int) -> np.ndarray:
    """(M, 2) int64 cells (column, row; cell = floor(xy / res)) the robot walked on.

    Raises:
        InputError: the walk spans more than ``max_cells`` cells (a bad pose?).
    """
    feet = np.asarray(sortie.footholds.xyz, dtype=np.float64).reshape(-1, 3)[:, :2]
    path = np.asarray(sortie.poses[:, :2, 3], dtype=np.float64)
    return walked_cells(feet, path, res, experience, max_cells, sortie.root)


def walked_cells(feet: np.ndarray, path: np.ndarray, res: float, experience: Experience,
                 max_cells: int, source: Path | None = None) -> np.ndarray:
    """(M, 2) int64 cells within ``experience``'s radii of (F, 2) foothold xy and of the
    (N, 2) polyline ``path`` (the ground below the camera), world metres.

    Raises:
        InputError: the points span more than ``max_cells`` cells (a bad pose?); it names
            ``source``.
    """
    reach = max(experience.foot_radius_m, experience.body_radius_m) + res
    points = np.concatenate([feet, path])
    with np.errstate(over="ignore", invalid="ignore"):
        first = np.floor((points.min(axis=0) - reach) / res)
        last = np.floor((points.max(axis=0) + reach) / res)
        n = float(np.prod(last - first + 1))
    if not n <= max_cells:  # NaN and inf too
        raise InputError(f"at {res:g} m per cell the robot's walk spans {n:.3g} cells, more "
                         f"than the {max_cells:,} allowed: use a coarser resolution", source)
    lo, hi = first.astype(np.int64), last.astype(np.int64)
    w, h = (hi - lo + 1).tolist()
    length = float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0
    if length / (res / 2) > MAX_PATH_POINTS:
        raise InputError(f"the camera's path is {length / 1000:.3g} km long; at {res:g} m "
                         "cells that is too long to sweep (a bad pose?)", source)
    mask = np.zeros((h, w), dtype=bool)
    _mark_discs(mask, lo, feet, experience.foot_radius_m, res)
    _mark_discs(mask, lo, swept_path(path, res / 2), experience.body_radius_m, res)
    rows, cols = np.nonzero(mask)
    return np.stack([cols + lo[0], rows + lo[1]], axis=1)
