"""The ``site`` world: a search-and-rescue training ground with every hazard class.

One general route (the same for a given world seed) winds through rubble, walls, buildings,
steps, an embankment, poles and trees, bushes, puddles, mud and a fire pit; every condition
walks it again.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from anomalynav.data.sortie import Hazard
from anomalynav.sim.canvas import CLEARANCE, Canvas, World
from anomalynav.sim.materials import Mat
from anomalynav.sim.objects import footprint, place

SIZE = (40.0, 32.0)
ROUTE = np.array([(4.5, 6.0), (12.0, 6.5), (19.0, 9.0), (27.0, 7.0), (33.0, 10.5),
                  (32.5, 16.5), (24.0, 17.0), (16.0, 15.5), (9.0, 18.0), (8.0, 24.0),
                  (16.0, 26.0), (25.0, 24.5), (34.5, 25.5)])
FIRE = (21.5, 12.0)
#: Objects placed beside the route, in turn, so that each appears several times in view.
ROADSIDE = ("rubble", "box", "steps", "pole", "bush", "puddle", "wall", "mud", "tree",
            "wet_puddle", "curb", "mound", "rubble", "box", "bush", "wet_puddle")


#: How a world sizes and stamps its object kinds: footprint(kind, rng) -> size, and
#: place(canvas, kind, x, y, heading, size).
Objects = tuple[Callable[[str, np.random.Generator], dict[str, float]], Callable[..., None]]
SITE_OBJECTS: Objects = (footprint, place)


def roadside(c: Canvas, kinds: tuple[str, ...], spacing: tuple[float, float],
             reach: float, *, objects: Objects = SITE_OBJECTS, start_m: float = 4.0,
             margin: float = 0.3) -> None:
    """Place objects of ``kinds`` in turn beside the route, from ``start_m`` metres along
    it, ``reach`` metres out at most and ``margin`` metres clear of the route's clearance
    and of other hazards."""
    size_of, stamp = objects
    rng = c.rng
    route = c.route
    tangent = np.gradient(route, axis=0)
    s_idx = int(start_m / c.res)
    k = 0
    while s_idx < len(route) - int(2.0 / c.res):
        kind = kinds[k % len(kinds)]
        size = size_of(kind, rng)
        tx, ty = tangent[s_idx] / np.linalg.norm(tangent[s_idx])
        heading = float(np.arctan2(ty, tx))
        side = rng.choice([-1.0, 1.0])
        for attempt in range(8):
            d = rng.uniform(CLEARANCE + size["r"] + margin, CLEARANCE + size["r"] + reach)
            sgn = side if attempt % 2 == 0 else -side
            x, y = route[s_idx] + sgn * d * np.array([-ty, tx])
            if c.free(x, y, size["r"], gap=margin):
                stamp(c, kind, x, y, heading, size)
                k += 1
                break
        s_idx += int(rng.uniform(*spacing) / c.res)


def scatter(c: Canvas, kinds: tuple[str, ...], n: int, clearance: float, *,
            objects: Objects = SITE_OBJECTS) -> None:
    """Up to n attempts at placing random objects of ``kinds`` anywhere free."""
    size_of, stamp = objects
    rng = c.rng
    sx, sy = c.size
    for _ in range(n):
        kind = str(rng.choice(kinds))
        size = size_of(kind, rng)
        x, y = rng.uniform(1, sx - 1), rng.uniform(1, sy - 1)
        if c.free(x, y, size["r"], clearance=clearance):
            stamp(c, kind, x, y, rng.uniform(0, np.pi), size)


def buildings(c: Canvas, n: int, *, clearance: float = 1.5, pad: Mat = Mat.CONCRETE,
              wall: Callable[[np.random.Generator], Mat] = lambda rng: Mat.BRICK) -> None:
    """Up to n attempts at a building on a ``pad`` of floor, ``clearance`` metres off the
    route; ``wall(rng)`` picks each one's material."""
    rng = c.rng
    sx, sy = c.size
    for _ in range(n):
        length, width = rng.uniform(3.0, 6.0), rng.uniform(2.5, 4.5)
        x, y = rng.uniform(2, sx - 2), rng.uniform(2, sy - 2)
        r = float(np.hypot(length, width)) / 2
        if c.free(x, y, r, clearance=clearance):
            angle = rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.15, 0.15)
            pad_w, px, py = c.window(x, y, r + 0.8)
            c.material[pad_w][c.rect_mask(px, py, length + 1.6, width + 1.6, angle)] = pad
            c.block(x, y, length, width, angle, rng.uniform(2.5, 4.0), Hazard.WALL, wall(rng))


def build_site(seed: int) -> World:
    """Build the site world for a world seed."""
    rng = np.random.default_rng([seed, 11])
    c = Canvas(SIZE, rng, ground=Mat.GRAVEL)
    c.set_route(ROUTE + rng.normal(0.0, 0.5, ROUTE.shape))
    c.height[:] = 0.35 * c.noise(10.0) + 0.04 * c.noise(2.0) + 0.004 * c.noise(0.35)
    # ground materials: gravel with dirt, grass and sand areas and an asphalt road
    c.material[c.noise(4.0) > 0.4] = Mat.DIRT
    c.material[(c.noise(7.0) > 0.9) & (c.route_dist > 2.0)] = Mat.GRASS
    x, y = np.arange(c.nx) * c.res, np.arange(c.ny) * c.res
    road = np.abs(y[:, None] - 21.0 - 0.6 * np.sin(x / 5.0)[None, :]) < 1.6
    c.material[road] = Mat.ASPHALT
    sand_w, sxx, syy = c.window(14.0, 11.5, 2.5)
    c.material[sand_w][np.hypot(sxx, syy) < 2.2] = Mat.SAND

    fx, fy = FIRE
    for dx, dy in ((0, 0), (0.5, 0.4), (-0.5, -0.4), (0.8, 0.0)):
        if c.free(fx + dx, fy + dy, 1.0, clearance=1.2):
            c.flat_patch(fx + dx, fy + dy, rng.uniform(1.0, 1.2), Hazard.FIRE, Mat.ASH)
            break
    buildings(c, 40)
    roadside(c, ROADSIDE, spacing=(1.2, 2.2), reach=3.0)
    scatter(c, ("rubble", "box", "bush", "tree", "pole", "wall", "mud", "puddle"), 600,
            clearance=1.2)
    world = c.finish("site", seed, sun_azimuth=float(rng.uniform(0, 2 * np.pi)))
    missing = set(Hazard) - {Hazard.NO_RETURN} - set(np.unique(world.truth.hazard).tolist())
    if missing:
        raise RuntimeError(f"site world {seed} lacks hazard classes {sorted(missing)}")
    return world
