"""Least-cost paths over a traversability map (scikit-image's MCP), and checks against truth.

Cost (``cost_grid``): per unit distance, ``1 + k (1 - P)`` for a known cell with
P(traversable) = P, so a path of length L over certain terrain costs L and uncertain cells
cost up to ``1 + k`` per metre (k = 4 by default: a detour up to 5x longer is preferred to
crossing P = 0). Impassable (infinite cost): cells with ``1 - P > max_anomaly`` (default
0.5, i.e. the detector's decision), unknown cells (unless ``allow_unknown``: then they cost
as P = ``unknown_p``), and, with ``inflate_m`` > 0, every cell within that distance of an
impassable *anomalous* cell (a margin for the robot's body). ``MCP_Geometric`` with
``sampling=(res, res)`` moves 8-connected between cell centres, diagonals weighted sqrt(2),
half of each step's length in each of the two cells, so cumulative costs are in metres x
cost units. A path is a ``anomalynav.data.grid.PlannedPath``; ``save_plan`` writes its files,
``anomalynav.data.artifacts.read_path_csv`` reads the path back.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from anomalynav.atomic import atomic_file
from anomalynav.data.artifacts import PLAN_FILES, check_plan_out, path_csv, plan_description
from anomalynav.data.grid import PlannedPath, TraversabilityMap
from anomalynav.data.sortie import WorldTruth
from anomalynav.errors import InputError
from anomalynav.viz.maps import map_figure

__all__ = ["check_inflation", "cost_grid", "hazard_cells_crossed", "inflate", "plan",
           "save_plan", "truth_shortest_path"]


def _polyline_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def cost_grid(tmap: TraversabilityMap, *, k: float = 4.0, max_anomaly: float = 0.5,
              allow_unknown: bool = False, unknown_p: float = 0.5, inflate_m: float = 0.0
              ) -> np.ndarray:
    """(H, W) float64 cost per metre of every cell, ``inf`` = impassable (module docstring)."""
    if not (math.isfinite(k) and k >= 0):
        raise InputError(f"k must be a non-negative number, got {k!r}")
    if not 0 <= max_anomaly <= 1:
        raise InputError(f"max_anomaly must be in [0, 1], got {max_anomaly!r}")
    if not 0 <= unknown_p <= 1:
        raise InputError(f"unknown_p must be in [0, 1], got {unknown_p!r}")
    check_inflation(tmap, inflate_m)
    known = tmap.known & np.isfinite(tmap.prob)
    p = np.where(known, tmap.prob, unknown_p).astype(np.float64)
    cost = 1.0 + k * (1.0 - p)
    anomalous = known & (1.0 - p > max_anomaly)
    if inflate_m > 0:
        anomalous = inflate(anomalous, inflate_m / tmap.resolution)
    cost[anomalous] = np.inf
    if not allow_unknown:
        cost[~known] = np.inf
    return cost


def check_inflation(tmap: TraversabilityMap, inflate_m: float) -> None:
    """Refuse a negative or non-finite margin, or one over half the map's larger side.

    A larger margin would block the whole map around any anomalous cell near its middle,
    so it is a mistake (a unit, a typo), not a robot's body.
    """
    if not (math.isfinite(inflate_m) and inflate_m >= 0):
        raise InputError(f"inflate_m must be a finite number of metres >= 0, got {inflate_m!r}")
    h, w = tmap.shape
    bound = max(h, w) * tmap.resolution / 2
    if inflate_m > bound:
        raise InputError(f"inflate_m {inflate_m:g} m is more than half the map's larger side "
                         f"(at most {bound:g} m for this {w * tmap.resolution:g} x "
                         f"{h * tmap.resolution:g} m map)")


def inflate(blocked: np.ndarray, radius_cells: float) -> np.ndarray:
    """``blocked`` grown by every cell whose centre lies within ``radius_cells`` of a blocked one.

    Exact Euclidean distance transform (O(cells) whatever the radius); a cell at distance
    exactly ``radius_cells`` (to 1e-9) is included.
    """
    if not blocked.any():
        return blocked.copy()
    dist = ndimage.distance_transform_edt(~blocked)
    r = radius_cells + 1e-9
    return dist * dist <= r * r + 1e-9


def _cell(tmap: TraversabilityMap, xy: Any, what: str) -> tuple[int, int]:
    try:
        arr = np.asarray(xy, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (2,) or not np.isfinite(arr).all():
        raise InputError(f"{what} must be a finite x, y pair, got {xy!r}")
    j, i, inside = tmap.grid.cell_of(arr[None])
    if not inside[0]:
        x0, x1, y0, y1 = tmap.grid.extent
        raise InputError(f"{what} ({arr[0]:.6g}, {arr[1]:.6g}) is outside the map "
                         f"(x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} m)")
    return int(j[0]), int(i[0])


def _describe(tmap: TraversabilityMap, cell: tuple[int, int], max_anomaly: float,
              inflate_m: float) -> str:
    """Why an impassable cell is impassable: unknown, anomalous, or only inflated."""
    if not tmap.known[cell]:
        return "unknown (never observed; allow_unknown=True to cross unknown cells)"
    p = float(tmap.prob[cell])
    if 1.0 - p > max_anomaly:
        return f"anomalous, P(traversable) = {p:.2f} < {1.0 - max_anomaly:.2f}"
    return f"within {inflate_m:g} m of an anomalous cell (its own P(traversable) = {p:.2f})"


def _mcp_path(cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
              resolution: float) -> tuple[np.ndarray, float]:
    from skimage.graph import MCP_Geometric

    mcp = MCP_Geometric(cost, fully_connected=True, sampling=(resolution, resolution))
    cumulative, _ = mcp.find_costs([start], [goal])
    total = float(cumulative[goal])
    if not math.isfinite(total):
        raise InputError("no path: the goal cannot be reached from the start through "
                         "passable cells")
    return np.asarray(mcp.traceback(goal), dtype=np.int64), total


def plan(tmap: TraversabilityMap, start_xy: Any, goal_xy: Any, *, allow_unknown: bool = False,
         max_anomaly: float = 0.5, k: float = 4.0, unknown_p: float = 0.5,
         inflate_m: float = 0.0) -> PlannedPath:
    """Least-cost path from ``start_xy`` to ``goal_xy`` (world metres) over ``tmap``.

    Args:
        tmap: the traversability map.
        start_xy, goal_xy: world (x, y) in metres, inside the map.
        allow_unknown: let the path cross unknown cells (at the cost of P = ``unknown_p``).
        max_anomaly: cells with 1 - P above this are impassable (default 0.5).
        k: weight of the anomaly probability in the cost per metre ``1 + k (1 - P)``.
        unknown_p: P assumed for unknown cells when ``allow_unknown``.
        inflate_m: impassable margin (metres) around anomalous cells.
    Returns:
        The path (cell centres, start cell first).
    Raises:
        InputError: start or goal outside the map or on an impassable cell, or no path.
    """
    cost = cost_grid(tmap, k=k, max_anomaly=max_anomaly, allow_unknown=allow_unknown,
                     unknown_p=unknown_p, inflate_m=inflate_m)
    start = _cell(tmap, start_xy, "start")
    goal = _cell(tmap, goal_xy, "goal")
    for what, c in (("start", start), ("goal", goal)):
        if not np.isfinite(cost[c]):
            raise InputError(f"the {what} cell is impassable: "
                             f"{_describe(tmap, c, max_anomaly, inflate_m)}")
    cells, total = _mcp_path(cost, start, goal, tmap.resolution)
    xy = tmap.grid.centre_of(cells[:, 0], cells[:, 1])
    params = {"k": k, "max_anomaly": max_anomaly, "allow_unknown": allow_unknown,
              "unknown_p": unknown_p, "inflate_m": inflate_m,
              "start_xy": [float(v) for v in np.ravel(start_xy)],
              "goal_xy": [float(v) for v in np.ravel(goal_xy)],
              "cost": "1 + k (1 - P) per metre; MCP_Geometric, 8-connected"}
    return PlannedPath(xy=xy, cells=cells, length=_polyline_length(xy), cost=total,
                       params=params)


# --------------------------------------------------------------------------------------------
# Ground-truth checks (simulated sorties)
# --------------------------------------------------------------------------------------------

def truth_shortest_path(truth: WorldTruth, start_xy: Any, goal_xy: Any) -> PlannedPath:
    """Shortest path over the ground truth's traversable cells (cost 1, hazards impassable).

    Cells are the truth's vertex cells (side ``truth.resolution``, centred on vertices).
    Raises InputError when start or goal is on a hazard or no safe path exists.
    """
    cost = np.where(truth.hazard == 0, 1.0, np.inf)
    pts = np.asarray([start_xy, goal_xy], dtype=np.float64)
    j, i = truth.index(pts)
    start, goal = (int(j[0]), int(i[0])), (int(j[1]), int(i[1]))
    for what, c in (("start", start), ("goal", goal)):
        if not np.isfinite(cost[c]):
            raise InputError(f"the {what} is on a ground-truth hazard")
    cells, total = _mcp_path(cost, start, goal, truth.resolution)
    xy = np.stack([truth.origin[0] + cells[:, 1] * truth.resolution,
                   truth.origin[1] + cells[:, 0] * truth.resolution], axis=1)
    return PlannedPath(xy=xy, cells=cells, length=_polyline_length(xy), cost=total,
                       params={"ground_truth": True})


def hazard_cells_crossed(xy: np.ndarray, truth: WorldTruth, step: float | None = None) -> int:
    """Distinct ground-truth hazard cells that the polyline ``xy`` (N, 2) passes through.

    The polyline is sampled every ``step`` metres (default a fifth of the truth's cell).
    """
    xy = np.asarray(xy, dtype=np.float64)
    step = truth.resolution / 5 if step is None else float(step)
    pts = [xy[:1]]
    for a, b in itertools.pairwise(xy):
        n = max(math.ceil(np.linalg.norm(b - a) / step), 1)
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        pts.append(a + t * (b - a))
    samples = np.concatenate(pts)
    j, i = truth.index(samples)
    bad = truth.hazard[j, i] != 0
    return len(set(zip(j[bad].tolist(), i[bad].tolist(), strict=True)))


# --------------------------------------------------------------------------------------------
# Plan files
# --------------------------------------------------------------------------------------------

def save_plan(path: PlannedPath, tmap: TraversabilityMap, out_dir: str | Path, *,
              hazard_truth: WorldTruth | None = None) -> Path:
    """Write ``path.csv`` (header ``x,y``: world metres), ``plan.json`` and ``plan.png``.

    Files are written atomically into ``out_dir`` (created if needed; other files there
    are left alone, so a plan can sit beside its map), all three made before any is
    written; plan files that are not an earlier plan's are refused. ``plan.png`` is
    ``map_figure`` of the map with the path (beside the ground-truth hazards if given).
    Read back with ``anomalynav.data.artifacts.read_path_csv``. Returns ``out_dir``.
    """
    out = Path(out_dir)
    check_plan_out(out)
    contents = {"path.csv": path_csv(path).encode("utf-8"),
                "plan.json": plan_description(path, tmap.frame_id).encode(),
                "plan.png": map_figure(tmap, hazard_truth=hazard_truth, path=path)}
    for name in PLAN_FILES:
        with atomic_file(out / name) as tmp:
            tmp.write_bytes(contents[name])
    return out
