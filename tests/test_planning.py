"""The planner: cost, impassable cells, errors, files, and the issue's acceptance on a
simulated site sortie (0 hazard cells crossed, at most 1.3x the shortest safe path)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from anomalynav.data.artifacts import read_path_csv
from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.sortie import Sortie
from anomalynav.errors import InputError
from anomalynav.pipeline.mapping import FusionParams, fuse_observations
from anomalynav.pipeline.planning import (
    CostModel,
    cost_grid,
    hazard_cells_crossed,
    plan,
    save_plan,
    truth_shortest_path,
)


def corridor_map() -> TraversabilityMap:
    """10 x 6 m at 0.1 m: traversable, with an anomalous wall across x = 5 m except a gap
    at y in [4.5, 5.5) and an unknown band at y < 1 m."""
    prob = np.full((60, 100), 0.9, np.float32)
    count = np.ones((60, 100), np.int32)
    prob[:45, 48:52] = 0.05
    prob[55:, 48:52] = 0.05
    prob[:10] = np.nan
    count[:10] = 0
    return TraversabilityMap(prob=prob, count=count,
                             grid=GridGeometry((0.0, 0.0), 0.1, (60, 100)))


def small_map(prob: np.ndarray, meta: dict | None = None) -> TraversabilityMap:
    """A map at 1 m per cell (row 0 at the bottom) from P(traversable); NaN = unknown."""
    prob = np.asarray(prob, np.float32)
    count = np.where(np.isnan(prob), 0, 1).astype(np.int32)
    return TraversabilityMap(prob=prob, count=count, grid=GridGeometry((0.0, 0.0), 1.0,
                                                                       prob.shape),
                             meta=meta or {})


def centre(row: int, col: int) -> tuple[float, float]:
    """World (x, y) of a cell centre of ``small_map``."""
    return col + 0.5, row + 0.5


def test_path_avoids_anomalous_and_unknown_cells() -> None:
    tmap = corridor_map()
    path = plan(tmap, (2.0, 2.0), (8.0, 2.0))
    rows, cols = path.cells[:, 0], path.cells[:, 1]
    assert (tmap.prob[rows, cols] > 0.5).all() and tmap.known[rows, cols].all()
    assert (path.xy[(path.xy[:, 0] > 4.8) & (path.xy[:, 0] < 5.2), 1] >= 4.5).all()
    # Through the gap: at least 2 x hypot(3, 3) m, far more than the straight 6 m.
    assert 2 * np.hypot(3.0, 2.5) - 0.3 < path.length < 2 * np.hypot(3.0, 3.0) + 1.0
    assert path.cost == pytest.approx(path.length)     # P = 0.9 >= free_p: 1 per metre
    np.testing.assert_allclose(path.xy[0], (2.05, 2.05))
    np.testing.assert_allclose(path.xy[-1], (8.05, 2.05))
    with pytest.raises(InputError, match="impassable: unknown"):
        plan(tmap, (2.0, 0.5), (8.0, 2.0))
    crossing = plan(tmap, (2.0, 0.5), (8.0, 0.5), CostModel(unknown_cost=1.0))
    assert crossing.length < 6.5                        # straight through the unknown band


@pytest.mark.parametrize("k, crosses", [(2.0, False), (1.0, True)])
def test_uncertain_cell_is_avoided_only_when_the_detour_is_cheaper(k: float,
                                                                   crosses: bool) -> None:
    """S M G over a row of sure cells, 1 m cells. M has P = 0.625, half-way between
    lethal_p 0.5 and free_p 0.75, so it costs c = 1 + k / 2 per metre. Straight S-M-G:
    1 m at (1 + c) / 2 twice = 1 + c; the detour S-(1,1)-G: two diagonals of sqrt(2) m at
    cost 1 = 2 sqrt(2) = 2.83. k = 2: c = 2, straight 3 > 2.83, detour; k = 1: c = 1.5,
    straight 2.5 < 2.83, crossed."""
    tmap = small_map([[0.9, 0.625, 0.9], [0.9, 0.9, 0.9]])
    costs = CostModel(lethal_p=0.5, free_p=0.75, k=k)
    c = 1 + k / 2
    assert cost_grid(tmap, costs)[0, 1] == c
    path = plan(tmap, centre(0, 0), centre(0, 2), costs)
    if crosses:
        assert path.cells.tolist() == [[0, 0], [0, 1], [0, 2]]
        assert path.cost == pytest.approx(1 + c)
    else:
        assert path.cells.tolist() == [[0, 0], [1, 1], [0, 2]]
        assert path.cost == pytest.approx(2 * np.sqrt(2))


def test_cost_rises_linearly_between_free_p_and_lethal_p() -> None:
    tmap = small_map([[0.9, 0.8, 0.75, 0.625, 0.5, 0.4990, np.nan]])
    cost = cost_grid(tmap, CostModel(lethal_p=0.5, free_p=0.75, k=8.0))
    np.testing.assert_allclose(cost[0, :5], [1.0, 1.0, 1.0, 5.0, 9.0], rtol=1e-6)
    assert np.isinf(cost[0, 5:]).all()                 # lethal; unknown by default
    assert cost_grid(tmap, CostModel(unknown_cost=2.5))[0, 6] == 2.5
    same = cost_grid(tmap, CostModel(lethal_p=0.5, free_p=0.5, k=8.0))
    np.testing.assert_array_equal(same[0, :5], 1.0)    # no uncertain band


def test_lethal_cells_are_never_crossed() -> None:
    """A one-cell wall at P = 0.49 across the map, its only gap at P = 0.5 (cost 1 + k,
    k = 1000): the path takes the gap at any price; with lethal_p 0.4 (and k = 1) the wall
    is merely uncertain, and the path goes straight through it."""
    prob = np.full((7, 9), 0.9)
    prob[:, 4] = 0.49
    prob[6, 4] = 0.5
    tmap = small_map(prob)
    path = plan(tmap, centre(0, 0), centre(0, 8), CostModel(k=1000.0))
    assert (tmap.prob[path.cells[:, 0], path.cells[:, 1]] >= 0.5).all()
    assert [6, 4] in path.cells.tolist()
    straight = plan(tmap, centre(0, 0), centre(0, 8), CostModel(lethal_p=0.4, k=1.0))
    assert (straight.cells[:, 0] == 0).all()


def test_lethal_p_means_what_its_help_says(tmp_path: Path) -> None:
    """Issue 17: the old --max-anomaly help read the wrong way round. --lethal-p's help says
    cells whose P(traversable) is *below* the value are lethal: through the CLI, a wall at
    P = 0.5 is crossed straight with --lethal-p 0.5 (not below it) and never with 0.51,
    so a higher value is the stricter one."""
    import typer

    from anomalynav.apps.cli import app, main
    from anomalynav.pipeline.mapping import save_map

    option = next(o for o in typer.main.get_command(app).commands["plan"].params
                  if o.name == "lethal_p")
    assert option.help.startswith("Known cells whose P(traversable) is below this are lethal")
    prob = np.full((7, 9), 0.9)
    prob[:, 4] = 0.5
    prob[6, 4] = 0.9  # the only way round
    tmap = small_map(prob)
    save_map(tmap, tmp_path / "map")
    rows = {}
    for value in ("0.5", "0.51"):
        out = tmp_path / f"plan{value}"
        assert main(["plan", str(tmp_path / "map"), "--start", "0.5,0.5", "--goal", "8.5,0.5",
                     "--lethal-p", value, "--free-p", "0.9", "--k", "1", "--out",
                     str(out)]) == 0
        xy = read_path_csv(out / "path.csv")
        rows[value] = np.floor(xy[np.abs(xy[:, 0] - 4.5) < 0.5, 1]).astype(int)
    assert (rows["0.5"] == 0).all()       # straight through the wall: not lethal
    assert (rows["0.51"] == 6).all()      # below 0.51: lethal, round by the top row


def unknown_wall_map() -> TraversabilityMap:
    """7 x 11 cells of 1 m, sure ground, column 5 unknown except in the top row."""
    prob = np.full((7, 11), 0.9)
    prob[:6, 5] = np.nan
    return small_map(prob)


def test_unknown_cells_are_impassable_by_default_and_cost_unknown_cost() -> None:
    """From (0, 1) to (0, 9): straight over 8 cells, one of them unknown, costs 7 + u;
    around through the top row 2 (4 sqrt 2 + 2) = 15.31."""
    tmap = unknown_wall_map()
    start, goal = centre(0, 1), centre(0, 9)
    detour = 2 * (4 * np.sqrt(2) + 2)
    default = plan(tmap, start, goal)
    assert tmap.known[default.cells[:, 0], default.cells[:, 1]].all()
    assert default.cost == pytest.approx(detour)
    crossing = plan(tmap, start, goal, CostModel(unknown_cost=3.0))
    assert (crossing.cells[:, 0] == 0).all() and crossing.cost == pytest.approx(7 + 3)
    dear = plan(tmap, start, goal, CostModel(unknown_cost=10.0))   # 17 > 15.31
    assert dear.cost == pytest.approx(detour)
    assert tmap.known[dear.cells[:, 0], dear.cells[:, 1]].all()
    with pytest.raises(InputError, match="goal cell is impassable: unknown"):
        plan(tmap, start, centre(0, 5))
    assert plan(tmap, start, centre(0, 5), CostModel(unknown_cost=1.0)).cost == 4.0


def test_cost_and_inflation() -> None:
    tmap = corridor_map()
    cost = cost_grid(tmap, CostModel(free_p=1.0, k=4.0))
    assert cost[30, 10] == pytest.approx(1 + 4 * (1 - 0.9) / 0.5, rel=1e-6)
    assert np.isinf(cost[20, 50]) and np.isinf(cost[5, 5])
    assert np.isfinite(cost_grid(tmap, CostModel(unknown_cost=3.0))[5, 5])
    inflated = cost_grid(tmap, CostModel(inflate_m=0.3))
    assert np.isinf(inflated[20, 45]) and np.isfinite(inflated[20, 44])
    assert np.isinf(inflated[20, 54]) and np.isfinite(inflated[20, 55])


def lethal_distance(tmap: TraversabilityMap, xy: np.ndarray, lethal_p: float = 0.5
                    ) -> np.ndarray:
    """(N,) distance from each point to the nearest lethal cell's centre."""
    jj, ii = np.nonzero(tmap.known & (np.nan_to_num(tmap.prob, nan=1.0) < lethal_p))
    lethal = tmap.grid.centre_of(jj, ii)
    return np.sqrt(((xy[:, None, :] - lethal[None]) ** 2).sum(-1)).min(axis=1)


@pytest.mark.parametrize("inflate_m", [0.1, 0.1 * np.sqrt(2), 0.3, 0.45])
def test_inflated_path_keeps_its_distance_from_lethal_cells(inflate_m: float) -> None:
    tmap = corridor_map()
    path = plan(tmap, (2.0, 2.0), (8.0, 2.0), CostModel(inflate_m=inflate_m))
    assert (lethal_distance(tmap, path.xy) > inflate_m + 1e-9).all()
    plain = plan(tmap, (2.0, 2.0), (8.0, 2.0))
    assert lethal_distance(tmap, plain.xy).min() <= inflate_m   # it mattered


def test_escape_lets_a_start_in_the_margin_leave() -> None:
    """Start 0.2 m from the wall with a 0.3 m margin: with escape the path leaves through
    the start's own 0.3 m disk (cost 1 + k there), then keeps the margin; without, the
    start is refused."""
    tmap = corridor_map()
    start, goal = (4.65, 2.05), (8.05, 2.05)             # cell (20, 46); wall from col 48
    costs = CostModel(inflate_m=0.3)
    cost = cost_grid(tmap, costs, start_cell=(20, 46))
    assert cost[20, 46] == 1 + 20.0                      # the start cell itself is open
    assert cost[20, 43] == 1.0 and np.isinf(cost[20, 45 + 4])
    assert np.isinf(cost[23, 47])                        # in the margin, 0.32 m from start
    path = plan(tmap, start, goal, costs)
    from_start = np.linalg.norm(path.xy - np.asarray(start), axis=1)
    outside = lethal_distance(tmap, path.xy) > 0.3 + 1e-9
    assert (outside | (from_start <= 0.3 + 1e-9)).all()
    assert outside[-1] and not outside[0]
    assert (path.xy[(path.xy[:, 0] > 4.8) & (path.xy[:, 0] < 5.2), 1] >= 4.5).all()
    with pytest.raises(InputError, match=r"start cell is impassable: within 0.3 m of an "
                                         r"anomalous cell .*escape=True"):
        plan(tmap, start, goal, CostModel(inflate_m=0.3, escape=False))
    with pytest.raises(InputError, match=r"goal cell is impassable: within 0\.3 m"):
        plan(tmap, goal, start, costs)                   # escape is for the start only
    with pytest.raises(InputError, match="start cell is impassable: anomalous, P"):
        plan(tmap, (4.85, 2.05), goal, costs)            # escape never opens a lethal cell


def test_thresholds_default_to_the_maps_decision_rule() -> None:
    prob = [[0.9, 0.45, 0.35, 0.25]]
    ruled = small_map(prob, {"decision": {"untraversable_below": 0.3,
                                          "traversable_from": 0.6}})
    cost = cost_grid(ruled, CostModel(k=6.0))
    np.testing.assert_allclose(cost[0, :3], [1.0, 1 + 6 * 0.5, 1 + 6 * 25 / 30], rtol=1e-6)
    assert np.isinf(cost[0, 3])
    path = plan(ruled, centre(0, 0), centre(0, 2))
    where = 'map meta["decision"]'
    assert path.params["lethal_p"] == 0.3 and path.params["free_p"] == 0.6
    assert path.params["lethal_p_from"] == f'{where}["untraversable_below"]'
    assert path.params["free_p_from"] == f'{where}["traversable_from"]'
    plain = CostModel().thresholds(small_map(prob))
    assert (plain["lethal_p"], plain["free_p"]) == (0.5, 0.8)
    assert plain["lethal_p_from"] == plain["free_p_from"] == "default"
    given = CostModel(lethal_p=0.4, free_p=0.7).thresholds(ruled)
    assert (given["lethal_p"], given["free_p"], given["free_p_from"]) == (0.4, 0.7, "given")
    high = CostModel().thresholds(small_map(prob, {"decision": {"untraversable_below": 0.9}}))
    assert high["free_p"] == 0.9 and "raised to lethal_p" in high["free_p_from"]
    with pytest.raises(InputError, match=r"free_p 0\.6 must not be below lethal_p 0\.9"):
        CostModel(free_p=0.6).thresholds(small_map(prob, {"decision":
                                                          {"untraversable_below": 0.9}}))
    with pytest.raises(InputError, match=r'\["traversable_from"\] must be a finite number'):
        CostModel().thresholds(small_map(prob, {"decision": {"traversable_from": "high"}}))


@pytest.mark.parametrize("kwargs, message", [
    ({"lethal_p": 1.5}, "lethal_p must be a finite number in [0, 1], got 1.5"),
    ({"lethal_p": float("nan")}, "lethal_p must be a finite number in [0, 1], got nan"),
    ({"free_p": -0.1}, "free_p must be a finite number in [0, 1], got -0.1"),
    ({"lethal_p": 0.6, "free_p": 0.5}, "free_p 0.5 must not be below lethal_p 0.6"),
    ({"k": -1.0}, "k must be a finite number >= 0, got -1.0"),
    ({"k": float("inf")}, "k must be a finite number >= 0, got inf"),
    ({"k": "20"}, "k must be a finite number >= 0, got '20'"),
    ({"unknown_cost": 0.5}, "unknown_cost must be a finite number >= 1, got 0.5"),
    ({"unknown_cost": float("inf")}, "unknown_cost must be a finite number >= 1, got inf"),
    ({"inflate_m": -0.1}, "inflate_m must be a finite number of metres >= 0, got -0.1"),
    ({"escape": "no"}, "escape must be True or False, got 'no'"),
])
def test_bad_cost_model_values_are_input_errors(kwargs: dict, message: str) -> None:
    with pytest.raises(InputError) as err:
        CostModel(**kwargs)
    assert str(err.value) == message


def test_errors_are_input_errors() -> None:
    tmap = corridor_map()
    with pytest.raises(InputError, match="outside the map"):
        plan(tmap, (-1.0, 2.0), (8.0, 2.0))
    with pytest.raises(InputError, match="outside the map"):
        plan(tmap, (2.0, 2.0), (8.0, 60.0))
    with pytest.raises(InputError, match="impassable: anomalous, P"):
        plan(tmap, (5.0, 2.0), (8.0, 2.0))
    with pytest.raises(InputError, match=r"within 0.3 m of an anomalous cell \(its own P"):
        plan(tmap, (8.0, 2.0), (4.6, 2.0), CostModel(inflate_m=0.3))
    closed = TraversabilityMap(prob=tmap.prob.copy(), count=tmap.count, grid=tmap.grid)
    closed.prob[:, 48:52] = 0.05
    with pytest.raises(InputError, match="no path"):
        plan(closed, (2.0, 2.0), (8.0, 2.0))


def test_save_plan_files(tmp_path: Path) -> None:
    tmap = corridor_map()
    path = plan(tmap, (2.0, 2.0), (8.0, 2.0))
    out = save_plan(path, tmap, tmp_path / "plan")
    np.testing.assert_allclose(read_path_csv(out / "path.csv"), path.xy)
    assert (out / "plan.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "plan.json").is_file()


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Sortie:
    from anomalynav.data.sortie import read_sortie
    from anomalynav.sim import SimSettings, simulate_sortie

    root = simulate_sortie(tmp_path_factory.mktemp("site") / "sun",
                           SimSettings(world="site", frames=60, seed=0, resolution=(212, 120)),
                           progress=False)
    return read_sortie(root)


def truth_derived_map(sortie: Sortie) -> TraversabilityMap:
    """Fuse the frames' ground-truth labels (log-odds +-4) as if they were a detector's."""
    def observations() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for i in range(len(sortie)):
            f = sortie.frame(i)
            lg = np.where(f.label == 1, 4.0, np.where(f.label == 2, -4.0, np.nan))
            yield f.depth, lg.astype(np.float32), f.T_world_camera
    return fuse_observations(observations(), sortie.K, resolution=0.1, params=FusionParams())


@pytest.mark.parametrize("a, b", [(5, 15), (20, 30), (40, 50)])
def test_site_path_is_safe_and_short(site: Sortie, a: int, b: int) -> None:
    """Acceptance (issue 5): between two points of the robot's own (safe) route, the path
    planned on a fused map crosses 0 ground-truth hazard cells and is at most 1.3 times as
    long as the shortest safe path on the ground-truth map (both by MCP)."""
    tmap = site_map(site)
    truth = site.world
    start, goal = site.poses[a, :2, 3], site.poses[b, :2, 3]
    best = truth_shortest_path(truth, start, goal)
    path = plan(tmap, start, goal, CostModel(inflate_m=0.1))
    assert hazard_cells_crossed(path.xy, truth) == 0
    assert path.length <= 1.3 * best.length, (path.length, best.length)
    assert best.length > 8.0                              # a real stretch of the site


_MAPS: dict[int, TraversabilityMap] = {}


def site_map(sortie: Sortie) -> TraversabilityMap:
    key = id(sortie)
    if key not in _MAPS:
        _MAPS[key] = truth_derived_map(sortie)
    return _MAPS[key]


def test_hazard_crossing_counter_sees_hazards(site: Sortie) -> None:
    """The checker must be able to fail: a straight line through the site hits hazards."""
    truth = site.world
    jj, ii = np.nonzero(truth.hazard == 1)                 # a wall cell
    wall = truth.origin + np.array([ii[len(ii) // 2], jj[len(jj) // 2]]) * truth.resolution
    step = np.array([2.0, 0.0])
    line = np.array([wall - step, wall + step])
    assert hazard_cells_crossed(line, truth) > 0


def disk_dilation(blocked: np.ndarray, radius_cells: float) -> np.ndarray:
    """The definition inflation had before the distance transform: a dilation by the disk
    of integer offsets (dx, dy) with dx^2 + dy^2 <= r^2 (to 1e-9)."""
    from scipy import ndimage

    r = radius_cells + 1e-9
    n = int(np.floor(r))
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
    return ndimage.binary_dilation(blocked, structure=(xx**2 + yy**2) <= r * r + 1e-9)


@pytest.mark.parametrize("inflate_m", [0.05, 0.1, 0.1 * np.sqrt(2), 0.15, 0.2, 0.1 * np.sqrt(5),
                                       0.3, 0.5, 0.75])
def test_inflation_keeps_its_definition(inflate_m: float) -> None:
    """The distance transform blocks exactly the cells the disk dilation blocked,
    including cells at exactly inflate_m (e.g. the diagonal neighbour at 0.1 sqrt 2)."""
    from anomalynav.pipeline.planning import inflate

    rng = np.random.default_rng(1)
    blocked = rng.uniform(size=(40, 50)) < 0.03
    np.testing.assert_array_equal(inflate(blocked, inflate_m / 0.1),
                                  disk_dilation(blocked, inflate_m / 0.1))
    assert not inflate(np.zeros((4, 5), bool), 2.0).any()


def test_large_inflation_is_linear_in_cells() -> None:
    """--inflate 25 on a 60 x 60 m map: the disk erosion needed 9e10 operations (and
    --inflate 1000 a 20001^2 structure: MemoryError); the distance transform is O(cells)."""
    import time

    prob = np.full((600, 600), 0.9, np.float32)
    prob[300, 300] = 0.05
    tmap = TraversabilityMap(prob=prob, count=np.ones((600, 600), np.int32),
                             grid=GridGeometry((0.0, 0.0), 0.1, (600, 600)))
    t0 = time.perf_counter()
    cost = cost_grid(tmap, CostModel(inflate_m=25.0))
    assert time.perf_counter() - t0 < 5.0
    dy = np.arange(-250, 251)
    lattice_points = int((2 * np.floor(np.sqrt(250.0**2 - dy**2) + 1e-9) + 1).sum())
    assert np.isinf(cost).sum() == lattice_points
    assert np.isinf(cost[300, 50]) and np.isfinite(cost[300, 49])


def test_inflation_is_bounded_by_the_map() -> None:
    tmap = corridor_map()                                  # 10 x 6 m
    assert np.isinf(cost_grid(tmap, CostModel(inflate_m=5.0))).all()  # half the larger side
    with pytest.raises(InputError, match=r"more than half the map's larger side \(at most 5 m"):
        cost_grid(tmap, CostModel(inflate_m=5.01))
    with pytest.raises(InputError, match=r"more than half the map's larger side"):
        plan(tmap, (2.0, 2.0), (8.0, 2.0), CostModel(inflate_m=5.01))
    for bad in (float("nan"), float("inf"), -0.1):
        with pytest.raises(InputError, match="finite number of metres"):
            CostModel(inflate_m=bad)


def test_plan_refuses_bad_start_and_goal_values() -> None:
    tmap = corridor_map()
    for bad in ((np.nan, 2.0), (np.inf, 2.0), (2.0,), "a,b", None):
        with pytest.raises(InputError, match="start must be a finite x, y pair"):
            plan(tmap, bad, (8.0, 2.0))


def test_save_plan_replaces_only_a_plan(tmp_path: Path) -> None:
    tmap = corridor_map()
    path = plan(tmap, (2.0, 2.0), (8.0, 2.0))
    out = save_plan(path, tmap, tmp_path / "plan")
    save_plan(path, tmap, out)                             # an earlier plan: replaced
    beside = tmp_path / "notes"
    beside.mkdir()
    (beside / "notes.txt").write_text("keep")
    save_plan(path, tmap, beside)                          # other files are left alone
    assert (beside / "notes.txt").read_text() == "keep"
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "path.csv").write_text("my own data\n")
    with pytest.raises(InputError, match="not an earlier plan's; refusing") as err:
        save_plan(path, tmap, foreign)
    assert err.value.path == foreign
    assert (foreign / "path.csv").read_text() == "my own data\n"
    assert sorted(p.name for p in foreign.iterdir()) == ["path.csv"]


def cli_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI expecting bad input: exit 2 and one stderr line, returned."""
    from anomalynav.apps.cli import main

    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("extra, message", [
    (["--inflate", "1000"], "half the map's larger side"),
    (["--inflate", "30"], "half the map's larger side"),
    (["--inflate", "nan"], "finite number of metres"),
    (["--inflate", "inf"], "finite number of metres"),
    (["--start", "nan,2"], "start must be a finite"),
    (["--goal", "8,inf"], "goal must be a finite"),
    (["--start", "2"], "not X,Y"),
    (["--start", "-5,2"], "outside the map"),
    (["--start", "-1e308,0"], "start (-1e+308, 0) is outside the map"),
    (["--goal", "1e308,-1e308"], "outside the map"),
    (["--start", "5,2"], "impassable"),
    (["--lethal-p", "2"], "lethal_p must be a finite number in [0, 1], got 2.0"),
    (["--lethal-p", "nan"], "lethal_p must be a finite number in [0, 1], got nan"),
    (["--free-p", "0.3"], "free_p 0.3 must not be below lethal_p 0.5 (default)"),
    (["--k", "-1"], "k must be a finite number >= 0, got -1.0"),
    (["--unknown-cost", "0.5"], "unknown_cost must be a finite number >= 1, got 0.5"),
    (["--unknown-cost", "2", "--allow-unknown"], "give --unknown-cost or --allow-unknown"),
    (["--start", "4.65,2.05", "--inflate", "0.3", "--no-escape"], "escape=True lets a start"),
])
@pytest.mark.filterwarnings("error")  # a RuntimeWarning would be a second stderr line
def test_plan_command_names_the_map(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    extra: list[str], message: str) -> None:
    from anomalynav.pipeline.mapping import save_map

    m = save_map(corridor_map(), tmp_path / "map")
    argv = ["plan", str(m), "--start", "2,2", "--goal", "8,2", "--out", str(tmp_path / "p"),
            *extra]
    err = cli_error(argv, capsys)
    assert f"{m}: " in err and message in err, err
    assert not (tmp_path / "p").exists()


def test_plan_command_no_path_names_the_map(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from anomalynav.pipeline.mapping import save_map

    closed = corridor_map()
    closed.prob[:, 48:52] = 0.05
    m = save_map(closed, tmp_path / "map")
    err = cli_error(["plan", str(m), "--start", "2,2", "--goal", "8,2", "--out",
                     str(tmp_path / "p")], capsys)
    assert f"{m}: no path" in err


def test_plan_command_records_the_cost_model(tmp_path: Path) -> None:
    import json

    from anomalynav.apps.cli import main
    from anomalynav.pipeline.mapping import save_map

    m = save_map(corridor_map(), tmp_path / "map")
    base = ["plan", str(m), "--start", "4.65,2.05", "--goal", "8,0.5"]
    assert main([*base, "--out", str(tmp_path / "p"), "--lethal-p", "0.4", "--free-p",
                 "0.95", "--k", "5", "--unknown-cost", "2", "--inflate", "0.3"]) == 0
    params = json.loads((tmp_path / "p" / "plan.json").read_text())["params"]
    assert {k: params[k] for k in ("lethal_p", "lethal_p_from", "free_p", "free_p_from", "k",
                                   "unknown_cost", "inflate_m", "escape")} == {
        "lethal_p": 0.4, "lethal_p_from": "given", "free_p": 0.95, "free_p_from": "given",
        "k": 5.0, "unknown_cost": 2.0, "inflate_m": 0.3, "escape": True}
    assert params["start_xy"] == [4.65, 2.05] and params["goal_xy"] == [8.0, 0.5]
    assert main([*base, "--out", str(tmp_path / "q"), "--allow-unknown"]) == 0
    params = json.loads((tmp_path / "q" / "plan.json").read_text())["params"]
    assert params["unknown_cost"] == 3.0 and params["lethal_p_from"] == "default"
    assert (params["k"], params["inflate_m"], params["free_p"]) == (20.0, 0.0, 0.8)


def test_ground_leaning_traversable_never_costs_more_than_unknown_ground() -> None:
    """P >= 0.5 (the fusion's prior) is capped at unknown_cost when the unknown is passable:
    a glimpsed corridor must not be dearer than the unseen ground beside it."""
    tmap = small_map([[0.9, 0.7, 0.55, 0.5, 0.45, np.nan]])
    costs = CostModel(lethal_p=0.35, free_p=0.8, k=20.0)
    linear = 1 + 20 * (0.8 - np.array([0.9, 0.7, 0.55, 0.5, 0.45])).clip(0) / 0.45
    np.testing.assert_allclose(cost_grid(tmap, costs)[0, :5], linear, rtol=1e-6)
    capped = cost_grid(tmap, replace(costs, unknown_cost=3.0))
    np.testing.assert_allclose(capped[0], [1.0, 3.0, 3.0, 3.0, linear[4], 3.0], rtol=1e-6)
    assert linear[4] > 3.0  # below the prior the evidence says anomaly: no cap
