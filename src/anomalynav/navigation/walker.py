"""How the simulated robot follows a planned path for one frame interval.

The body moves along the path polyline at walking speed and faces where it goes; when the
path turns away by more than ``max_heading_error`` it first turns in place (a quadruped
can), so the camera, which looks forward, sees the ground before the body walks onto it.
It never steps where no frame has looked: at the body's next pose the cell under it and
the cells under its four hips (where the trot puts the feet down, ``sim.gait``) and their
neighbours (``foot_margin_cells``) must be observed, else it stops and says which cells
blocked it (the frontier waits for the next frame, or the loop marks the ground it cannot
see as impassable).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from anomalynav.data.grid import GridGeometry
from anomalynav.sim.robot import HIPS

__all__ = ["BodyState", "Motion", "Step", "along", "footing", "step_towards"]


@dataclass(frozen=True)
class Motion:
    """Walking limits.

    Attributes:
        speed: m/s along the path. turn_rate: rad/s in place or while walking.
        max_heading_error: rad; beyond it the robot turns in place before walking on.
        lookahead_m: the heading aims at the path point this far ahead.
        foot_margin_cells: the cells within this many cells of a foot's cell must be
            observed too: a foot on the last observed cell before a depth hole (water
            returns almost no depth) lands in the hole as often as not.
        substep_s: time step of the motion (and of the gait's body poses).
    """

    speed: float = 0.6
    turn_rate: float = 1.2
    max_heading_error: float = math.radians(35)
    lookahead_m: float = 0.6
    foot_margin_cells: int = 1
    substep_s: float = 0.1


@dataclass
class BodyState:
    """Where the body is: time (s), world (x, y) (m), heading (rad)."""

    t: float
    xy: np.ndarray
    yaw: float


def along(path: np.ndarray, xy: np.ndarray, dist: float) -> np.ndarray:
    """The point ``dist`` metres along the (N, 2) polyline from the point of it nearest to
    ``xy`` (its end if the polyline is shorter)."""
    if len(path) == 1:
        return path[0].copy()
    a, b = path[:-1], path[1:]
    seg = b - a
    length = np.hypot(seg[:, 0], seg[:, 1])
    u = np.clip(((xy - a) * seg).sum(axis=1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    foot = a + u[:, None] * seg
    k = int(np.argmin(np.hypot(*(foot - xy).T)))
    s = np.concatenate([[0.0], np.cumsum(length)])
    d = min(s[k] + u[k] * length[k] + dist, float(s[-1]))
    return np.array([np.interp(d, s, path[:, 0]), np.interp(d, s, path[:, 1])])


def footing(grid: GridGeometry, xy: np.ndarray, yaw: float, margin: int = 0
            ) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the cell under the body at (``xy``, ``yaw``) and of the cells
    within ``margin`` cells (chessboard) of those under its four hips, where the trot puts
    the feet down (clipped to the grid; body cell first)."""
    c, s = math.cos(yaw), math.sin(yaw)
    j, i, _ = grid.cell_of(np.vstack([xy, xy + HIPS @ np.array([[c, s], [-s, c]])]))
    d = np.arange(-margin, margin + 1)
    dj, di = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))
    rows = np.concatenate([j[:1], (j[1:, None] + dj).ravel()])
    cols = np.concatenate([i[:1], (i[1:, None] + di).ravel()])
    h, w = grid.shape
    return np.clip(rows, 0, h - 1).astype(np.intp), np.clip(cols, 0, w - 1).astype(np.intp)


class Step(NamedTuple):
    """One substep: the new body state, whether it moved (turning counts), and the
    unobserved cells that kept it from walking on (rows, cols; else None)."""

    body: BodyState
    moved: bool
    blocked_by: tuple[np.ndarray, np.ndarray] | None = None


def step_towards(body: BodyState, path: np.ndarray, known: np.ndarray, grid: GridGeometry,
                 motion: Motion) -> Step:
    """One substep of following ``path`` (N, 2) over the (H, W) bool ``known`` cells."""
    dt = motion.substep_s
    target = along(path, body.xy, motion.lookahead_m)
    gap = target - body.xy
    if np.hypot(*gap) < 1e-6:
        return Step(BodyState(body.t + dt, body.xy, body.yaw), False)
    error = math.remainder(math.atan2(gap[1], gap[0]) - body.yaw, math.tau)
    turn = float(np.clip(error, -motion.turn_rate * dt, motion.turn_rate * dt))
    if abs(error) > motion.max_heading_error:
        return Step(BodyState(body.t + dt, body.xy, body.yaw + turn), True)
    nxt = along(path, body.xy, motion.speed * dt)
    rows, cols = footing(grid, nxt, body.yaw + turn, motion.foot_margin_cells)
    unseen = ~known[rows, cols]
    if unseen.any() or not grid.cell_of(nxt[None])[2][0]:
        blocked = (rows[unseen], cols[unseen])
        if abs(turn) < 1e-3:
            return Step(BodyState(body.t + dt, body.xy, body.yaw), False, blocked)
        return Step(BodyState(body.t + dt, body.xy, body.yaw + turn), True, blocked)
    return Step(BodyState(body.t + dt, nxt, body.yaw + turn), True)
