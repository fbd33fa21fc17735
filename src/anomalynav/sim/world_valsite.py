"""The ``valsite`` world: a rescue ground like ``site``, made hard for validating detectors.

Every hazard class is there, as on ``site``, but the traversable ground is only made of
materials no training world uses (``VAL_GROUND``: photographic regolith, meadow, leaf
litter, a concrete floor and loam), and the hazards are the hard cases of real data:
mud and dark water on dark loam, shrubs on meadow, curbs, steps, boxes and debris only
0.08-0.35 m high, low mounds whose steep flanks wear the ground's own texture, and short
walls and buildings whose shadows fall across the ground.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from anomalynav.data.sortie import Hazard
from anomalynav.sim.canvas import Canvas, World
from anomalynav.sim.materials import Mat
from anomalynav.sim.objects import footprint, place
from anomalynav.sim.world_site import Objects, buildings, roadside, scatter

SIZE = (40.0, 32.0)
ROUTE = np.array([(4.0, 5.0), (11.0, 4.5), (18.0, 7.5), (26.0, 5.5), (34.0, 8.0),
                  (35.0, 14.5), (28.0, 15.5), (20.0, 13.5), (11.0, 15.0), (6.0, 20.5),
                  (11.0, 26.5), (20.0, 24.5), (28.0, 27.0), (35.5, 24.0)])
FIRE = (23.0, 10.0)
#: Materials of the traversable ground (none of them is used by the ``base`` or ``site``
#: worlds).
VAL_GROUND = (Mat.REGOLITH, Mat.MEADOW, Mat.LITTER, Mat.FLOOR, Mat.LOAM)
#: Objects placed beside the route, in turn: mostly the hard kinds.
ROADSIDE = ("low_curb", "mud", "low_box", "shrub", "dark_puddle", "low_steps", "short_wall",
            "debris", "low_mound", "pole", "wet_puddle", "mud", "tree", "low_curb", "shrub",
            "low_box", "dark_puddle", "short_wall", "debris", "steps", "low_steps", "mud")
#: Objects scattered over the rest of the site.
SCATTER = ("low_curb", "low_box", "debris", "shrub", "mud", "dark_puddle", "low_mound",
           "short_wall", "wall", "pole", "tree", "rubble", "box", "low_steps")
_STANDARD = {"wall", "pole", "tree", "rubble", "box", "steps", "wet_puddle"}


def hard_footprint(kind: str, rng: np.random.Generator) -> dict[str, float]:
    """Random size parameters of a valsite object, with its footprint radius ``r``."""
    if kind in _STANDARD:
        return footprint(kind, rng)
    if kind == "low_curb":
        return {"r": rng.uniform(0.7, 1.6), "h": rng.uniform(0.10, 0.20),
                "t": rng.uniform(0.2, 0.35)}
    if kind == "low_steps":
        n = int(rng.integers(1, 3))
        run, width = rng.uniform(0.3, 0.45), rng.uniform(1.0, 2.0)
        return {"r": float(np.hypot((n + 2) * run, width)) / 2, "n": n, "run": run,
                "width": width, "rise": rng.uniform(0.10, 0.20)}
    if kind == "low_box":
        a, b = rng.uniform(0.3, 0.9, 2)
        return {"r": float(np.hypot(a, b)) / 2, "a": a, "b": b, "h": rng.uniform(0.15, 0.35)}
    if kind == "debris":
        return {"r": rng.uniform(0.6, 1.1)}
    if kind == "low_mound":
        return {"r": rng.uniform(1.3, 2.2), "h": rng.uniform(0.3, 0.7),
                "slope": rng.uniform(30.0, 45.0)}
    if kind in ("mud", "dark_puddle"):
        return {"r": rng.uniform(0.5, 1.2)}
    if kind == "shrub":
        return {"r": rng.uniform(0.4, 0.9), "h": rng.uniform(0.3, 0.8)}
    if kind == "short_wall":
        return {"r": rng.uniform(0.5, 0.9), "t": rng.uniform(0.15, 0.3),
                "h": rng.uniform(1.5, 2.6)}
    raise ValueError(kind)


def _ground_at(c: Canvas, x: float, y: float) -> Mat:
    """The ground material at world (x, y)."""
    j, i = min(max(round(y / c.res), 0), c.ny - 1), min(max(round(x / c.res), 0), c.nx - 1)
    return Mat(int(c.material[j, i]))


def _ring(c: Canvas, x: float, y: float, r: float, material: Mat) -> None:
    """Cover the hazard-free ground within r of (x, y) with ``material``."""
    w, X, Y = c.window(x, y, r)
    mask = (np.hypot(X, Y) <= r) & (c.hazard[w] == Hazard.NONE) & ~c.wet_puddles[w]
    c.material[w][mask] = material


def _place_low(c: Canvas, kind: str, x: float, y: float, heading: float,
               size: dict[str, Any]) -> None:
    """Stamp one of the low geometric kinds (curb, steps, box, debris, mound)."""
    rng = c.rng
    ground = _ground_at(c, x, y)
    if kind == "low_curb":
        d = size["r"] * np.array([np.cos(heading), np.sin(heading)])
        mat = [Mat.CONCRETE, Mat.FLOOR, ground][int(rng.integers(3))]
        c.wall((x - d[0], y - d[1]), (x + d[0], y + d[1]), size["t"], size["h"], mat,
               Hazard.STEP)
    elif kind == "low_steps":
        c.steps(x, y, heading + rng.choice([0.0, np.pi / 2, np.pi]), int(size["n"]),
                size["rise"], size["run"], size["width"],
                material=Mat.FLOOR if rng.random() < 0.6 else Mat.CONCRETE)
    elif kind == "low_box":
        mat = [Mat.WOOD, Mat.FLOOR, Mat.CONCRETE, Mat.LITTER][int(rng.integers(4))]
        c.block(x, y, size["a"], size["b"], heading + rng.uniform(-0.6, 0.6), size["h"],
                Hazard.RUBBLE, mat)
    elif kind == "debris":
        for _ in range(int(rng.integers(3, 7))):
            a, d = rng.uniform(0, 2 * np.pi), rng.uniform(0, size["r"] * 0.7)
            mat = [Mat.CONCRETE, Mat.BRICK, Mat.FLOOR, ground][int(rng.integers(4))]
            c.block(x + d * np.cos(a), y + d * np.sin(a), rng.uniform(0.2, 0.5),
                    rng.uniform(0.15, 0.4), rng.uniform(0, np.pi), rng.uniform(0.08, 0.2),
                    Hazard.RUBBLE, mat)
    elif kind == "low_mound":
        c.mound(x, y, size["r"], size["h"], slope_deg=size["slope"], material=ground)


def hard_place(c: Canvas, kind: str, x: float, y: float, heading: float,
               size: dict[str, Any]) -> None:
    """Stamp one valsite object of ``kind`` at (x, y); ``heading``: route direction there."""
    if kind in _STANDARD:
        place(c, kind, x, y, heading, size)
    elif kind == "mud":
        _ring(c, x, y, size["r"] + 0.7, Mat.LOAM)
        c.flat_patch(x, y, size["r"], Hazard.MUD, Mat.SLURRY)
    elif kind == "dark_puddle":
        _ring(c, x, y, size["r"] + 0.7, Mat.LOAM)
        c.flat_patch(x, y, size["r"], Hazard.WATER, Mat.WATER, level=True)
    elif kind == "shrub":
        if c.rng.random() < 0.6:
            _ring(c, x, y, size["r"] + 0.8, Mat.MEADOW)
        c.vegetation(x, y, size["r"], size["h"], material=Mat.SHRUB)
    elif kind == "short_wall":
        d = size["r"] * np.array([np.cos(heading), np.sin(heading)])
        c.wall((x - d[0], y - d[1]), (x + d[0], y + d[1]), size["t"], size["h"],
               Mat.BRICK if c.rng.random() < 0.5 else Mat.CONCRETE)
    else:
        _place_low(c, kind, x, y, heading, size)


#: The validation world's object kinds: lower and ground-coloured (``hard_place``).
VALSITE_OBJECTS: Objects = (hard_footprint, hard_place)


def _brick_or_concrete(rng: np.random.Generator) -> Mat:
    return Mat.BRICK if rng.random() < 0.5 else Mat.CONCRETE


def _ground(c: Canvas) -> None:
    """Lay the validation ground: regolith with loam, meadow and litter areas, a floor road."""
    c.material[c.noise(5.0) > 0.25] = Mat.LOAM
    c.material[c.noise(7.0) > 0.55] = Mat.MEADOW
    c.material[c.noise(4.0) > 1.0] = Mat.LITTER
    x, y = np.arange(c.nx) * c.res, np.arange(c.ny) * c.res
    road = np.abs(y[:, None] - 19.5 - 0.8 * np.sin(x / 6.0)[None, :]) < 1.4
    c.material[road] = Mat.FLOOR


def build_valsite(seed: int) -> World:
    """Build the valsite world for a world seed (RuntimeError if it misses a hazard class or
    its traversable ground uses a material outside ``VAL_GROUND``)."""
    rng = np.random.default_rng([seed, 17])
    c = Canvas(SIZE, rng, ground=Mat.REGOLITH)
    c.set_route(ROUTE + rng.normal(0.0, 0.5, ROUTE.shape))
    c.height[:] = 0.3 * c.noise(9.0) + 0.05 * c.noise(1.5) + 0.005 * c.noise(0.3)
    _ground(c)
    fx, fy = FIRE
    for dx, dy in ((0, 0), (0.5, 0.4), (-0.5, -0.4), (0.8, 0.0), (0.0, 1.0)):
        if c.free(fx + dx, fy + dy, 1.0, clearance=1.2):
            _ring(c, fx + dx, fy + dy, 2.0, Mat.LOAM)
            c.flat_patch(fx + dx, fy + dy, rng.uniform(0.9, 1.2), Hazard.FIRE, Mat.ASH)
            break
    buildings(c, 30, clearance=1.3, pad=Mat.FLOOR, wall=_brick_or_concrete)
    roadside(c, ROADSIDE, spacing=(0.9, 1.8), reach=2.5, objects=VALSITE_OBJECTS,
             start_m=3.0, margin=0.15)
    scatter(c, SCATTER, 700, clearance=1.1, objects=VALSITE_OBJECTS)
    # anything traversable not laid as validation ground (wet-puddle hollows) is loam
    stray = (c.hazard == Hazard.NONE) & ~np.isin(c.material, np.array(VAL_GROUND, np.uint8))
    c.material[stray] = Mat.LOAM
    world = c.finish("valsite", seed, sun_azimuth=float(rng.uniform(0, 2 * np.pi)))
    truth = world.truth
    missing = set(Hazard) - {Hazard.NO_RETURN} - set(np.unique(truth.hazard).tolist())
    if missing:
        raise RuntimeError(f"valsite world {seed} lacks hazard classes {sorted(missing)}")
    ground = set(np.unique(truth.material[truth.hazard == Hazard.NONE]).tolist())
    if not ground <= {int(m) for m in VAL_GROUND}:
        raise RuntimeError(f"valsite world {seed} has ground materials {sorted(ground)}")
    return world
