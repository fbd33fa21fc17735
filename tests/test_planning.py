"""The planner: cost, impassable cells, errors, files, and the issue's acceptance on a
simulated site sortie (0 hazard cells crossed, at most 1.3x the shortest safe path)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from anomalynav.data.artifacts import read_path_csv
from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.sortie import Sortie
from anomalynav.errors import InputError
from anomalynav.pipeline.mapping import FusionParams, fuse_observations
from anomalynav.pipeline.planning import (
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


def test_path_avoids_anomalous_and_unknown_cells() -> None:
    tmap = corridor_map()
    path = plan(tmap, (2.0, 2.0), (8.0, 2.0))
    rows, cols = path.cells[:, 0], path.cells[:, 1]
    assert (tmap.prob[rows, cols] > 0.5).all() and tmap.known[rows, cols].all()
    assert (path.xy[(path.xy[:, 0] > 4.8) & (path.xy[:, 0] < 5.2), 1] >= 4.5).all()
    # Through the gap: at least 2 x hypot(3, 3) m, far more than the straight 6 m.
    assert 2 * np.hypot(3.0, 2.5) - 0.3 < path.length < 2 * np.hypot(3.0, 3.0) + 1.0
    assert path.cost >= path.length * (1 + 4.0 * 0.1) - 1e-6
    np.testing.assert_allclose(path.xy[0], (2.05, 2.05))
    np.testing.assert_allclose(path.xy[-1], (8.05, 2.05))
    # Unknown cells are impassable unless allowed; then the straight line (y < 1) is open
    # only if the wall leaves it open, which it does not: the cost still routes via the gap.
    with pytest.raises(InputError, match="unknown"):
        plan(tmap, (2.0, 0.5), (8.0, 2.0))
    crossing = plan(tmap, (2.0, 0.5), (8.0, 0.5), allow_unknown=True)
    assert crossing.length < 6.5                        # straight through the unknown band


def test_cost_and_inflation() -> None:
    tmap = corridor_map()
    cost = cost_grid(tmap, k=4.0)
    assert cost[30, 10] == pytest.approx(1 + 4 * 0.1)
    assert np.isinf(cost[20, 50]) and np.isinf(cost[5, 5])
    assert np.isfinite(cost_grid(tmap, allow_unknown=True)[5, 5])
    inflated = cost_grid(tmap, inflate_m=0.3)
    assert np.isinf(inflated[20, 45]) and np.isfinite(inflated[20, 44])
    assert np.isinf(inflated[20, 54]) and np.isfinite(inflated[20, 55])
    with pytest.raises(InputError, match="max_anomaly"):
        cost_grid(tmap, max_anomaly=2.0)


def test_errors_are_input_errors() -> None:
    tmap = corridor_map()
    with pytest.raises(InputError, match="outside the map"):
        plan(tmap, (-1.0, 2.0), (8.0, 2.0))
    with pytest.raises(InputError, match="outside the map"):
        plan(tmap, (2.0, 2.0), (8.0, 60.0))
    with pytest.raises(InputError, match="impassable: anomalous, P"):
        plan(tmap, (5.0, 2.0), (8.0, 2.0))
    with pytest.raises(InputError, match=r"within 0.3 m of an anomalous cell \(its own P"):
        plan(tmap, (4.6, 2.0), (8.0, 2.0), inflate_m=0.3)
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
    path = plan(tmap, start, goal, inflate_m=0.1)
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
    cost = cost_grid(tmap, inflate_m=25.0)
    assert time.perf_counter() - t0 < 5.0
    dy = np.arange(-250, 251)
    lattice_points = int((2 * np.floor(np.sqrt(250.0**2 - dy**2) + 1e-9) + 1).sum())
    assert np.isinf(cost).sum() == lattice_points
    assert np.isinf(cost[300, 50]) and np.isfinite(cost[300, 49])


def test_inflation_is_bounded_by_the_map() -> None:
    tmap = corridor_map()                                  # 10 x 6 m
    assert np.isinf(cost_grid(tmap, inflate_m=5.0)).all()  # half the larger side: allowed
    with pytest.raises(InputError, match=r"more than half the map's larger side \(at most 5 m"):
        cost_grid(tmap, inflate_m=5.01)
    for bad in (float("nan"), float("inf"), -0.1):
        with pytest.raises(InputError, match="finite number of metres"):
            plan(tmap, (2.0, 2.0), (8.0, 2.0), inflate_m=bad)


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
    (["--max-anomaly", "2"], "max_anomaly"),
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
