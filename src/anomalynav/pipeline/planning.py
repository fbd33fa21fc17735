"""Least-cost paths over a traversability map (scikit-image's MCP), and checks against truth.

Cost model (``CostModel``, ``cost_grid``): the cost per metre of a known cell with
P(traversable) = P is

- ``inf`` (lethal, impassable) where ``P < lethal_p``;
- ``1 + k (free_p - P) / (free_p - lethal_p)`` where ``lethal_p <= P < free_p``: rising
  linearly from 1 at ``free_p`` to ``1 + k`` at ``lethal_p``, so uncertain cells are crossed
  only when a detour costs more (k = 20: up to 21 m over sure ground are taken rather than
  1 m just above ``lethal_p``);
- ``1`` where ``P >= free_p`` (a path over sure terrain costs its length);
- at most ``unknown_cost`` where ``P >= 0.5`` (the fusion's prior), when unknown cells are
  passable: ground whose evidence leans traversable never costs more than ground never
  seen. Without this a few far glimpses (P 0.55-0.7) made a corridor dearer than the unknown
  beside it, and in ``navigate`` the robot turned away from ground it had just seen towards
  ground it had not, again and again (validation world 10, twilight: 82 m walked for a
  25 m path, the time limit).

``lethal_p`` and ``free_p`` default to the map's own decision rule (``tmap.meta["decision"]``:
``untraversable_below``, ``traversable_from``), else 0.5 and 0.8; a defaulted ``free_p`` is
raised to ``lethal_p`` if below it. Unknown (never observed) cells cost ``unknown_cost`` per
metre, impassable when it is None. With ``inflate_m`` > 0 (the robot's footprint radius)
every cell whose centre lies within ``inflate_m`` of a lethal cell's centre is impassable
too; with ``escape`` the cells impassable only by that margin and within ``inflate_m`` of the
start cost ``1 + k`` (or their own cost, if higher) instead, so a robot standing near an
anomaly can leave. ``MCP_Geometric`` with ``sampling=(res, res)`` moves 8-connected between
cell centres, diagonals weighted sqrt(2), half of each step's length in each of the two
cells, so cumulative costs are in metres x cost units. A path is an
``anomalynav.data.grid.PlannedPath`` (``params`` records the resolved model); ``save_plan``
writes its files, ``anomalynav.data.artifacts.read_path_csv`` reads the path back.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import numbers
from dataclasses import dataclass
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

__all__ = ["CostModel", "check_inflation", "cost_grid", "hazard_cells_crossed", "inflate",
           "plan", "save_plan", "truth_shortest_path"]

#: The fusion's prior P(traversable) (log-odds 0): a cell at or above it has more evidence
#: for ground than against, so it never costs more than a cell never observed.
PRIOR_P = 0.5
#: Thresholds used when neither the CostModel nor the map's decision rule gives them.
DEFAULT_LETHAL_P = 0.5
DEFAULT_FREE_P = 0.8


def _polyline_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def _number(value: Any, name: str, low: float, high: float = math.inf, unit: str = "") -> float:
    """``value`` as a float in [low, high], or an InputError naming it."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if not (math.isfinite(v) and low <= v <= high):
        span = f"in [{low:g}, {high:g}]" if math.isfinite(high) else f">= {low:g}"
        raise InputError(f"{name} must be a finite number{unit} {span}, got {value!r}")
    return v


@dataclass(frozen=True)
class CostModel:
    """How P(traversable) becomes a cost per metre (module docstring); checked when built.

    Attributes:
        lethal_p: known cells with P < lethal_p are lethal (impassable). None: the map's
            ``meta["decision"]["untraversable_below"]`` if present, else 0.5.
        free_p: cells with P >= free_p cost 1 per metre, the minimum. None: the map's
            ``meta["decision"]["traversable_from"]`` if present, else 0.8 (raised to
            lethal_p if below it).
        k: between lethal_p and free_p the cost per metre rises linearly from 1 (at free_p)
            to 1 + k (at lethal_p).
        unknown_cost: cost per metre of unknown (never observed) cells, >= 1 (never cheaper
            than sure terrain), and the most an observed cell with P >= 0.5 costs; None:
            impassable.
        inflate_m: the robot's footprint radius (metres): cells whose centre lies within it
            of a lethal cell are impassable too.
        escape: cells impassable only by that margin and within inflate_m of the start cost
            1 + k instead, so a start near an anomaly can leave it.
    """

    lethal_p: float | None = None
    free_p: float | None = None
    k: float = 20.0
    unknown_cost: float | None = None
    inflate_m: float = 0.0
    escape: bool = True

    def __post_init__(self) -> None:
        checked = {"k": _number(self.k, "k", 0.0),
                   "inflate_m": _number(self.inflate_m, "inflate_m", 0.0, unit=" of metres")}
        for name, low, high in (("lethal_p", 0.0, 1.0), ("free_p", 0.0, 1.0),
                                ("unknown_cost", 1.0, math.inf)):
            value = getattr(self, name)
            checked[name] = None if value is None else _number(value, name, low, high)
        if not isinstance(self.escape, bool):
            raise InputError(f"escape must be True or False, got {self.escape!r}")
        lethal, free = checked["lethal_p"], checked["free_p"]
        if lethal is not None and free is not None and free < lethal:
            raise InputError(f"free_p {free:g} must not be below lethal_p {lethal:g}")
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def thresholds(self, tmap: TraversabilityMap) -> dict[str, Any]:
        """The resolved model for ``tmap``: lethal_p, free_p (each with ``*_from``, where it
        came from), k, unknown_cost, inflate_m and escape, as ``plan.json`` records it."""
        lethal, lethal_from = _threshold(self.lethal_p, tmap, "untraversable_below",
                                         DEFAULT_LETHAL_P)
        free, free_from = _threshold(self.free_p, tmap, "traversable_from", DEFAULT_FREE_P)
        if free < lethal:
            if self.free_p is not None:
                raise InputError(f"free_p {free:g} must not be below lethal_p {lethal:g} "
                                 f"({lethal_from})")
            free, free_from = lethal, f"{free_from}, raised to lethal_p"
        return {"lethal_p": lethal, "lethal_p_from": lethal_from, "free_p": free,
                "free_p_from": free_from, "k": self.k, "unknown_cost": self.unknown_cost,
                "inflate_m": self.inflate_m, "escape": self.escape}


def _threshold(given: float | None, tmap: TraversabilityMap, key: str, default: float
               ) -> tuple[float, str]:
    """A threshold and its origin: the CostModel's, the map's decision rule, or the default."""
    if given is not None:
        return given, "given"
    rule = tmap.meta.get("decision")
    if isinstance(rule, dict) and rule.get(key) is not None:
        where = f'map meta["decision"]["{key}"]'
        return _number(rule[key], where, 0.0, 1.0), where
    return default, "default"


def cost_grid(tmap: TraversabilityMap, costs: CostModel = CostModel(),
              start_cell: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float64 cost per metre of every cell, ``inf`` = impassable (module docstring).

    ``start_cell`` (row, column): with ``costs.escape``, the cells impassable only by the
    inflation margin and within ``inflate_m`` of it cost ``1 + k`` (or their own, if higher).
    """
    t = costs.thresholds(tmap)
    check_inflation(tmap, costs.inflate_m)
    known = tmap.known & np.isfinite(tmap.prob)
    p = np.where(known, tmap.prob, 1.0).astype(np.float64)
    lethal_p, free_p = t["lethal_p"], t["free_p"]
    span = free_p - lethal_p
    rise = np.clip((free_p - p) / span, 0.0, 1.0) if span > 0 else np.zeros_like(p)
    own = 1.0 + costs.k * rise
    unknown = math.inf if costs.unknown_cost is None else costs.unknown_cost
    leaning = known & (p >= PRIOR_P)
    own[leaning] = np.minimum(own[leaning], unknown)
    own[~known] = unknown
    lethal = known & (p < lethal_p)
    own[lethal] = np.inf
    cost = own.copy()
    if costs.inflate_m > 0:
        margin = inflate(lethal, costs.inflate_m / tmap.resolution) & ~lethal
        cost[margin] = np.inf
        if costs.escape and start_cell is not None:
            near = margin & _near(tmap.shape, start_cell, costs.inflate_m / tmap.resolution)
            cost[near] = np.maximum(own[near], 1.0 + costs.k)
    return cost


def _near(shape: tuple[int, int], cell: tuple[int, int], radius_cells: float) -> np.ndarray:
    """(H, W) bool: cells whose centre lies within ``radius_cells`` of ``cell``'s (to 1e-9,
    as ``inflate``)."""
    h, w = shape
    j, i = cell
    if not (0 <= j < h and 0 <= i < w):
        raise InputError(f"start cell {cell!r} is outside the {h} x {w} grid")
    r = radius_cells + 1e-9
    n = math.floor(r)
    rows = slice(max(j - n, 0), min(j + n + 1, h))
    cols = slice(max(i - n, 0), min(i + n + 1, w))
    dj, di = np.ogrid[rows.start - j:rows.stop - j, cols.start - i:cols.stop - i]
    out = np.zeros(shape, dtype=bool)
    out[rows, cols] = dj * dj + di * di <= r * r + 1e-9
    return out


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


def _describe(tmap: TraversabilityMap, cell: tuple[int, int], t: dict[str, Any],
              what: str) -> str:
    """Why an impassable cell is impassable: unknown, lethal, or only inflated."""
    if not (tmap.known[cell] and math.isfinite(float(tmap.prob[cell]))):
        return ("unknown (never observed; a finite unknown_cost, or plan --unknown-cost / "
                "--allow-unknown, lets paths cross unknown cells)")
    p = float(tmap.prob[cell])
    if p < t["lethal_p"]:
        return f"anomalous, P(traversable) = {p:.3g} < lethal_p {t['lethal_p']:.3g}"
    hint = ("; escape=True lets a start within the margin leave it"
            if what == "start" and not t["escape"] else "")
    return (f"within {t['inflate_m']:g} m of an anomalous cell (its own P(traversable) = "
            f"{p:.3g}){hint}")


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


def plan(tmap: TraversabilityMap, start_xy: Any, goal_xy: Any,
         costs: CostModel = CostModel()) -> PlannedPath:
    """Least-cost path from ``start_xy`` to ``goal_xy`` (world metres) over ``tmap``.

    Args:
        tmap: the traversability map.
        start_xy, goal_xy: world (x, y) in metres, inside the map.
        costs: the cost model (module docstring); its thresholds default to the map's
            decision rule.
    Returns:
        The path (cell centres, start cell first); ``params`` records the resolved model
        (``CostModel.thresholds``), start, goal and the cost formula.
    Raises:
        InputError: a bad threshold in the map, start or goal outside the map or on an
        impassable cell, or no path.
    """
    t = costs.thresholds(tmap)
    start = _cell(tmap, start_xy, "start")
    goal = _cell(tmap, goal_xy, "goal")
    cost = cost_grid(tmap, costs, start_cell=start)
    for what, c in (("start", start), ("goal", goal)):
        if not np.isfinite(cost[c]):
            raise InputError(f"the {what} cell is impassable: {_describe(tmap, c, t, what)}")
    cells, total = _mcp_path(cost, start, goal, tmap.resolution)
    xy = tmap.grid.centre_of(cells[:, 0], cells[:, 1])
    params = {**t, "start_xy": [float(v) for v in np.ravel(start_xy)],
              "goal_xy": [float(v) for v in np.ravel(goal_xy)],
              "cost": "per metre: inf where P < lethal_p, 1 + k (free_p - P) / (free_p - "
                      "lethal_p) below free_p, 1 from free_p, unknown_cost where unknown and "
                      "at most that from P 0.5; MCP_Geometric, 8-connected"}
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
    are left alone, so a plan can sit beside its map), all three written to temporaries
    before any is renamed into place (a failure leaves the earlier plan whole); plan files
    that are not an earlier plan's are refused. ``plan.png`` is
    ``map_figure`` of the map with the path (beside the ground-truth hazards if given).
    Read back with ``anomalynav.data.artifacts.read_path_csv``. Returns ``out_dir``.
    """
    out = Path(out_dir)
    check_plan_out(out)
    contents = {"path.csv": path_csv(path).encode("utf-8"),
                "plan.json": plan_description(path, tmap.frame_id).encode(),
                "plan.png": map_figure(tmap, hazard_truth=hazard_truth, path=path)}
    with contextlib.ExitStack() as stack:  # all three written before any is renamed
        for name in PLAN_FILES:
            stack.enter_context(atomic_file(out / name)).write_bytes(contents[name])
    return out
