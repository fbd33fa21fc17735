"""Footholds of a trot placed as the body moves (the closed loop of ``anomalynav navigate``).

The same rule as ``robot.walk`` uses for a route walked at once: feet touch down in
diagonal pairs (LF+RH, then RF+LH) every half gait period, each under its hip at the body's
mid-stance pose. Here the body's poses arrive one at a time, so each touchdown is placed as
soon as its mid-stance pose is known; turning in place moves the feet around the body.
"""

from __future__ import annotations

import numpy as np

from anomalynav.data.sortie import WorldTruth
from anomalynav.sim.robot import FEET, HIPS, TROT_PAIRS, Robot

__all__ = ["Gait", "Touchdown"]

#: One touchdown: stamp (s), foot name, world (x, y, z) in metres.
Touchdown = tuple[float, str, tuple[float, float, float]]


class Gait:
    """Touchdowns of a trotting robot whose body poses (t, x, y, yaw) are fed in time order."""

    def __init__(self, robot: Robot, truth: WorldTruth) -> None:
        self.robot, self.truth = robot, truth
        self._t: list[float] = []
        self._pose: list[tuple[float, float, float]] = []
        self._next = 0  # index of the next touchdown

    def move(self, t: float, xy: np.ndarray, yaw: float) -> list[Touchdown]:
        """Record the body at time ``t`` (s), world ``xy`` (m), heading ``yaw`` (rad);
        returns the touchdowns whose mid-stance pose is now known."""
        if self._t and t <= self._t[-1]:
            raise ValueError("body poses must come in increasing time")
        if self._pose:
            yaw = self._pose[-1][2] + float(np.angle(np.exp(1j * (yaw - self._pose[-1][2]))))
        self._t.append(float(t))
        self._pose.append((float(xy[0]), float(xy[1]), float(yaw)))
        half = self.robot.gait_period / 2
        lag = self.robot.duty * self.robot.gait_period / 2
        out: list[Touchdown] = []
        while self._next * half + lag <= t:
            out.extend(self._touchdown(self._next * half, self._next * half + lag,
                                       TROT_PAIRS[self._next % 2]))
            self._next += 1
        return out

    def _touchdown(self, stamp: float, mid: float, pair: tuple[int, int]) -> list[Touchdown]:
        ts = np.asarray(self._t)
        pose = np.asarray(self._pose)
        x, y, yaw = (float(np.interp(mid, ts, pose[:, k])) for k in range(3))
        c, s = np.cos(yaw), np.sin(yaw)
        out: list[Touchdown] = []
        for f in pair:
            px = x + c * HIPS[f, 0] - s * HIPS[f, 1]
            py = y + s * HIPS[f, 0] + c * HIPS[f, 1]
            z = float(self.truth.height_at(np.array([[px, py]]))[0])
            out.append((stamp, FEET[f], (px, py, z)))
        return out
