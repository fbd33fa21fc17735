"""Objects the world builders place: their random sizes and how each is stamped."""

from __future__ import annotations

import numpy as np

from anomalynav.data.sortie import Hazard
from anomalynav.sim.canvas import Canvas
from anomalynav.sim.materials import Mat


def footprint(kind: str, rng: np.random.Generator) -> dict[str, float]:
    """Random size parameters of a roadside object, with its footprint radius ``r``."""
    if kind == "rubble":
        return {"r": rng.uniform(0.8, 1.5)}
    if kind == "box":
        a, b = rng.uniform(0.5, 1.2, 2)
        return {"r": float(np.hypot(a, b)) / 2, "a": a, "b": b, "h": rng.uniform(0.4, 1.0)}
    if kind == "steps":
        n = int(rng.integers(3, 5))
        width = rng.uniform(1.2, 2.0)
        return {"r": float(np.hypot((n + 2) * 0.3, width)) / 2, "n": n, "width": width,
                "rise": rng.uniform(0.15, 0.2)}
    if kind == "pole":
        return {"r": 0.3, "radius": rng.uniform(0.05, 0.08), "h": rng.uniform(2.5, 4.0)}
    if kind == "tree":
        return {"r": 0.6, "radius": rng.uniform(0.12, 0.22), "h": rng.uniform(3.0, 5.0)}
    if kind == "bush":
        return {"r": rng.uniform(0.5, 1.1), "h": rng.uniform(0.6, 1.4)}
    if kind in ("puddle", "wet_puddle", "mud"):
        return {"r": rng.uniform(0.5, 1.2)}
    if kind == "wall":
        return {"r": rng.uniform(1.0, 2.0), "t": rng.uniform(0.2, 0.3), "h": rng.uniform(1.0, 2.2)}
    if kind == "curb":
        return {"r": rng.uniform(0.8, 1.5)}
    if kind == "mound":
        return {"r": rng.uniform(2.0, 2.6), "h": rng.uniform(1.2, 1.7)}
    raise ValueError(kind)


def place(c: Canvas, kind: str, x: float, y: float, heading: float,
          size: dict[str, float]) -> None:
    """Stamp one object of ``kind`` centred at (x, y); ``heading``: route direction there."""
    rng = c.rng
    if kind == "rubble":
        c.rubble(x, y, size["r"])
    elif kind == "box":
        angle = heading + rng.uniform(-0.5, 0.5)
        c.block(x, y, size["a"], size["b"], angle, size["h"], Hazard.RUBBLE, Mat.WOOD)
        if rng.random() < 0.4:
            c.block(x, y, size["a"] * 0.6, size["b"] * 0.6, angle + 0.3, size["h"] * 0.8,
                    Hazard.RUBBLE, Mat.WOOD)
    elif kind == "steps":
        c.steps(x, y, heading + rng.choice([0.0, np.pi / 2, np.pi]), int(size["n"]),
                size["rise"], 0.3, size["width"])
    elif kind == "pole":
        c.pole(x, y, size["radius"], size["h"], Mat.METAL)
    elif kind == "tree":
        c.pole(x, y, size["radius"], size["h"], Mat.BARK)
    elif kind == "bush":
        c.vegetation(x, y, size["r"], size["h"])
    elif kind == "puddle":
        c.flat_patch(x, y, size["r"], Hazard.WATER, Mat.WATER, level=True)
    elif kind == "wet_puddle":
        c.flat_patch(x, y, size["r"], Hazard.WATER, Mat.WATER, level=True, wet_only=True)
    elif kind == "mud":
        c.flat_patch(x, y, size["r"], Hazard.MUD, Mat.MUD)
    elif kind in ("wall", "curb"):
        d = size["r"] * np.array([np.cos(heading), np.sin(heading)])
        p0, p1 = (x - d[0], y - d[1]), (x + d[0], y + d[1])
        if kind == "wall":
            c.wall(p0, p1, size["t"], size["h"],
                   Mat.BRICK if rng.random() < 0.5 else Mat.CONCRETE)
        else:
            c.wall(p0, p1, 0.25, 0.15, Mat.CONCRETE, Hazard.STEP)
    elif kind == "mound":
        c.mound(x, y, size["r"], size["h"])
    else:
        raise ValueError(kind)
