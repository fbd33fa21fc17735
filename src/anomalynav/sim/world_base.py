"""The ``base`` world: park, forest and farmland with few hazards (the training places).

Each world seed gives a new place: a serpentine route through areas of park (short grass,
asphalt paths that stop where the route crosses a lawn, sand pits, trees), forest (dirt
trails, trees, bushes) and farm (ploughed dirt, gravel roads, fence posts, a shed, hay
bales).
"""

from __future__ import annotations

import numpy as np

from anomalynav.data.sortie import Hazard
from anomalynav.sim.canvas import Canvas, World
from anomalynav.sim.materials import Mat
from anomalynav.sim.noise import smooth_noise
from anomalynav.sim.objects import footprint, place

SIZE = (36.0, 28.0)
PARK, FOREST, FARM = 0, 1, 2
#: Half-width (m) of the paved paths along the route through parks.
PARK_PATH_M = 1.1
#: Share of the park route that crosses lawn instead of asphalt (about; a noise threshold).
LAWN_SHARE = 0.4


def _route(rng: np.random.Generator) -> np.ndarray:
    """Waypoints of a three-row serpentine with random bends."""
    rows = np.array([4.5, 14.0, 23.5]) + rng.uniform(-0.8, 0.8, 3)
    xs = np.linspace(4.0, 32.0, 5)
    pts = []
    for r, y in enumerate(rows):
        line = [(x, y + rng.uniform(-1.2, 1.2)) for x in xs]
        pts.extend(line if r % 2 == 0 else line[::-1])
        if r < 2:
            x_turn = 34.0 if r % 2 == 0 else 2.0
            pts.append((x_turn, (y + rows[r + 1]) / 2))
    return np.array(pts)


def _scatter_in(c: Canvas, biome: np.ndarray, which: int, kind: str, n: int,
                clearance: float) -> None:
    """Up to n attempts at placing ``kind`` at random free points of one biome."""
    rng = c.rng
    sx, sy = c.size
    for _ in range(n):
        size = footprint(kind, rng)
        x, y = rng.uniform(1, sx - 1), rng.uniform(1, sy - 1)
        if biome[int(y / c.res), int(x / c.res)] == which and c.free(x, y, size["r"],
                                                                        clearance=clearance):
            place(c, kind, x, y, rng.uniform(0, np.pi), size)


def _lawn_crossings(c: Canvas, biome: np.ndarray, seed: int) -> None:
    """Turn stretches of the park paths into lawn, so the robot also walks on grass.

    Without them no foothold of a base sortie lands on grass (the route is paved wherever
    it crosses a park), and a one-class model trained on those footholds calls every lawn
    anomalous: on the sun test pairs of ``bench_navigate`` 36 % of the observed grass cells
    were marked untraversable and a lawn closed the way to the goal. The stretches come
    from their own random stream, so the rest of each world is as it was.
    """
    lawn = smooth_noise((c.ny, c.nx), np.random.default_rng([seed, 13, 1]), 5.0 / c.res)
    paved = (biome == PARK) & (c.route_dist < PARK_PATH_M) & (c.material == Mat.ASPHALT)
    c.material[paved & (lawn > np.quantile(lawn, 1.0 - LAWN_SHARE))] = Mat.GRASS


def build_base(seed: int) -> World:
    """Build a base world for a world seed."""
    rng = np.random.default_rng([seed, 13])
    c = Canvas(SIZE, rng, ground=Mat.GRASS)
    c.set_route(_route(rng))
    b = c.noise(12.0)
    biome = np.where(b < -0.35, PARK, np.where(b > 0.35, FOREST, FARM))
    c.height[:] = 0.5 * c.noise(14.0) + 0.04 * c.noise(2.5) + 0.004 * c.noise(0.4)
    near = c.route_dist
    x = np.arange(c.nx) * c.res
    furrows = 0.02 * np.sin(2 * np.pi * x / 0.8)[None, :] * np.clip(near - 1.5, 0, 1)
    c.height += np.where(biome == FARM, furrows, 0.0).astype(np.float32)

    c.material[biome == PARK] = Mat.GRASS
    c.material[(biome == PARK) & (near < PARK_PATH_M)] = Mat.ASPHALT
    c.material[biome == FOREST] = Mat.DIRT
    c.material[(biome == FOREST) & (c.noise(3.0) > 1.0) & (near > 1.0)] = Mat.GRASS
    c.material[biome == FARM] = Mat.DIRT
    c.material[(biome == FARM) & (near < 1.4)] = Mat.GRAVEL
    c.material[(c.noise(5.0) > 1.6) & (biome != FOREST)] = Mat.SAND

    _scatter_in(c, biome, FOREST, "tree", 80, clearance=1.5)
    _scatter_in(c, biome, FOREST, "bush", 25, clearance=1.5)
    _scatter_in(c, biome, PARK, "tree", 15, clearance=2.0)
    _scatter_in(c, biome, PARK, "box", 3, clearance=2.0)
    _scatter_in(c, biome, FARM, "box", 6, clearance=2.0)
    _scatter_in(c, biome, FARM, "mud", 4, clearance=1.5)
    _scatter_in(c, biome, PARK, "puddle", 3, clearance=1.5)
    _scatter_in(c, biome, FARM, "wet_puddle", 4, clearance=1.5)
    # a fence along part of the route through farmland
    route = c.route
    tangent = np.gradient(route, axis=0)
    for k in range(0, len(route), int(2.5 / c.res)):
        j, i = np.rint(route[k, ::-1] / c.res).astype(int)
        if biome[j, i] != FARM:
            continue
        tx, ty = tangent[k] / np.linalg.norm(tangent[k])
        px, py = route[k] + 2.2 * np.array([-ty, tx])
        if c.free(px, py, 0.1):
            c.pole(px, py, 0.06, 1.2, Mat.WOOD)
    sx, sy = c.size
    for _ in range(20):
        x0, y0 = rng.uniform(3, sx - 3), rng.uniform(3, sy - 3)
        if biome[int(y0 / c.res), int(x0 / c.res)] == FARM and c.free(x0, y0, 3.0, clearance=2):
            c.block(x0, y0, 4.0, 3.0, rng.uniform(0, np.pi), 2.6, Hazard.WALL, Mat.WOOD)
            break
    _lawn_crossings(c, biome, seed)
    return c.finish("base", seed, sun_azimuth=float(rng.uniform(0, 2 * np.pi)))
