"""Closed-loop navigation: the gait, the walker, the footprint map and one short walk."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.sortie import WorldTruth, read_sortie
from anomalynav.errors import InputError
from anomalynav.navigation.closed_loop import (
    NavigateSettings,
    despeckle,
    footprint_map,
    known_ground,
    map_grid,
    start_is_clear,
)
from anomalynav.navigation.walker import BodyState, Motion, along, footing, step_towards
from anomalynav.sim.gait import Gait
from anomalynav.sim.robot import HIPS, Robot


def _flat_truth(n: int = 60, res: float = 0.1) -> WorldTruth:
    z = np.zeros((n, n), np.float32)
    return WorldTruth(height=z, hazard=np.zeros((n, n), np.uint8),
                      material=np.zeros((n, n), np.uint8), resolution=res,
                      origin=np.zeros(2))


def test_gait_places_diagonal_pairs_under_the_hips_at_mid_stance() -> None:
    robot = Robot(gait_period=0.8, duty=0.5)
    gait = Gait(robot, _flat_truth())
    feet = []
    for k in range(41):  # 2 s walking along +x at 0.5 m/s
        t = 0.05 * k
        feet += gait.move(t, np.array([1.0 + 0.5 * t, 2.0]), 0.0)
    # touchdowns every 0.4 s, placed once the mid-stance pose (0.2 s later) is known
    stamps = sorted({round(f[0], 6) for f in feet})
    assert stamps == pytest.approx([0.0, 0.4, 0.8, 1.2, 1.6])
    assert [f[1] for f in feet[:4]] == ["LF", "RH", "RF", "LH"]
    lf = feet[0][2]
    assert lf[0] == pytest.approx(1.0 + 0.5 * 0.2 + HIPS[0, 0])
    assert lf[1] == pytest.approx(2.0 + HIPS[0, 1])
    with pytest.raises(ValueError, match="increasing time"):
        gait.move(1.0, np.array([0.0, 0.0]), 0.0)


def test_gait_turning_in_place_moves_the_feet_around_the_body() -> None:
    gait = Gait(Robot(gait_period=0.8, duty=0.5), _flat_truth())
    feet = []
    for k in range(21):
        feet += gait.move(0.05 * k, np.array([3.0, 3.0]), math.pi / 2)
    lf = next(f for f in feet if f[1] == "LF")[2]
    assert lf[0] == pytest.approx(3.0 - HIPS[0, 1])
    assert lf[1] == pytest.approx(3.0 + HIPS[0, 0])


def test_along_projects_onto_the_polyline_and_walks_its_length() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert along(path, np.array([0.5, 0.2]), 0.3) == pytest.approx([0.8, 0.0])
    assert along(path, np.array([0.9, 0.0]), 0.5) == pytest.approx([1.0, 0.4])
    assert along(path, np.array([0.0, 0.0]), 10.0) == pytest.approx([1.0, 1.0])


def test_walker_turns_in_place_then_walks_and_waits_at_the_unknown() -> None:
    grid = GridGeometry((0.0, 0.0), 0.1, (50, 50))
    known = np.zeros(grid.shape, bool)
    known[:, :30] = True  # x < 3 m observed
    path = np.array([[1.0, 1.0], [1.0, 4.0]])  # straight up (+y) ...
    body = BodyState(0.0, np.array([1.0, 1.0]), 0.0)  # ... while facing +x
    m = Motion()
    body, moved, blocked = step_towards(body, path, known, grid, m)
    assert moved and blocked is None and body.xy == pytest.approx([1.0, 1.0])  # turned
    assert body.yaw == pytest.approx(m.turn_rate * m.substep_s)
    for _ in range(30):
        body = step_towards(body, path, known, grid, m).body
    assert body.xy[1] > 1.5 and body.xy[0] == pytest.approx(1.0)
    # towards unobserved ground (x >= 3 m) it stops where a front hip would leave the seen
    path = np.array([body.xy, [4.5, body.xy[1]]])
    body.yaw = 0.0
    for _ in range(60):
        step = step_towards(body, path, known, grid, m)
        body = step.body
    edge = 3.0 - 0.1 * m.foot_margin_cells - 0.34  # a front hip's cell and its margin seen
    assert edge - m.speed * m.substep_s < body.xy[0] <= edge + 1e-9
    assert not step.moved and step.blocked_by is not None
    rows, cols = step.blocked_by  # beside the two front feet, just beyond the seen ground
    assert len(cols) == 2 * (2 * m.foot_margin_cells + 1) and (cols == 30).all()
    assert not known[rows, cols].any()


def test_ground_the_robot_walked_on_is_known_to_the_walker() -> None:
    """Cells the robot stood on are known ground even where no frame saw them (the camera
    never sees under the body; in rain depth holes leave such cells): a walk back over them
    is not blocked. Counting only the frames' cells made the robot stop at its own tracks
    and back off forever (a rain run walked 5.9 m in 95 frames)."""
    from types import SimpleNamespace

    from anomalynav.pipeline.mapping import FusionGrid
    from anomalynav.sim.sensor import D435

    grid = GridGeometry((0.0, 0.0), 0.1, (40, 40))
    fusion = FusionGrid(grid, D435.K)
    fusion.add_walked(np.array([[i, j] for i in range(5, 35) for j in range(15, 25)]))
    start = np.zeros(grid.shape, bool)
    start[:3, :3] = True
    loop = SimpleNamespace(fusion=fusion, start_known=start)
    known = known_ground(loop)  # type: ignore[arg-type]
    assert (fusion.count == 0).all()
    assert known.sum() == 30 * 10 + 9 and known[:3, :3].all() and known[15:25, 5:35].all()
    path = np.array([[1.0, 2.0], [3.0, 2.0]])
    body = BodyState(0.0, np.array([1.0, 2.0]), 0.0)
    for _ in range(25):
        step = step_towards(body, path, known, grid, Motion())
        assert step.blocked_by is None
        body = step.body
    assert body.xy == pytest.approx([2.5, 2.0])


def test_footing_is_the_body_and_hip_cells_at_the_pose() -> None:
    grid = GridGeometry((0.0, 0.0), 0.1, (50, 50))
    rows, cols = footing(grid, np.array([2.05, 2.05]), math.pi / 2)  # facing +y
    assert (rows[0], cols[0]) == (20, 20)
    # hips at (+-0.34 forward, +-0.22 left): facing +y, forward is +y and left is -x
    assert sorted(zip(rows[1:].tolist(), cols[1:].tolist(), strict=True)) == [
        (17, 18), (17, 22), (23, 18), (23, 22)]
    rows, cols = footing(grid, np.array([2.05, 2.05]), math.pi / 2, margin=1)
    assert len(rows) == 1 + 4 * 9 and (rows[1:10].min(), rows[1:10].max()) == (22, 24)


def test_footprint_map_takes_the_worst_cell_within_the_radius() -> None:
    grid = GridGeometry((0.0, 0.0), 0.1, (21, 21))
    prob = np.full(grid.shape, 0.9, np.float32)
    prob[10, 10] = 0.05
    count = np.ones(grid.shape, np.int32)
    prob[0, :], count[0, :] = np.nan, 0
    tmap = TraversabilityMap(prob=prob, count=count, grid=grid)
    view = footprint_map(tmap, 0.3)
    rows, cols = np.indices(grid.shape)
    near = np.hypot(rows - 10, cols - 10) <= 3
    assert (view.prob[near] == pytest.approx(0.05))
    assert np.all(view.prob[~near & (rows > 3)] == pytest.approx(0.9))
    assert (view.count[0, :] > 0).all()  # a known neighbour makes an unknown cell seen
    kept = footprint_map(tmap, 0.3, keep_xy=np.array([1.05, 1.05]))
    assert kept.prob[10, 10] == pytest.approx(0.05)
    assert kept.prob[10, 11] == pytest.approx(0.9)  # where the robot stands: its own P


def test_start_clearance_and_the_world_grid() -> None:
    truth = _flat_truth()
    truth.hazard[30, 30] = 2  # vertex at (3.0, 3.0)
    assert not start_is_clear(truth, np.array([3.5, 3.0]), 0.6)
    assert start_is_clear(truth, np.array([3.7, 3.0]), 0.6)
    grid = map_grid(truth, 0.1)
    x0, x1, y0, y1 = grid.extent
    assert x0 <= -0.05 and x1 >= 5.95 and y0 <= -0.05 and y1 >= 5.95
    assert grid.origin[0] / 0.1 == pytest.approx(round(grid.origin[0] / 0.1))


@pytest.mark.parametrize("kw", [{"condition": "snow"}, {"world_seed": -1},
                                {"frame_interval_s": 0}, {"footprint_m": 3.0},
                                {"time_limit_s": float("nan")}, {"patience": 0},
                                {"decisive_range_m": -1.0}])
def test_bad_settings_are_refused(kw: dict) -> None:
    with pytest.raises(InputError):
        NavigateSettings(**kw)


def test_the_decisive_range_override_replaces_the_models_and_zero_switches_it_off() -> None:
    from anomalynav.pipeline.mapping import FusionParams

    base = FusionParams(decisive_range_m=2.0)
    assert NavigateSettings().fusion_params(base) is base
    assert NavigateSettings(decisive_range_m=3.0).fusion_params(base).decisive_range_m == 3.0
    assert NavigateSettings(decisive_range_m=0).fusion_params(base).decisive_range_m is None


def test_navigate_short_walk_on_truth_labels(tmp_path) -> None:
    """A 3 m walk on the site world: reaches the goal, never on a hazard, writes it all."""
    from anomalynav.data.artifacts import load_map, read_path_csv
    from anomalynav.navigation.navigate import navigate

    settings = NavigateSettings(start_xy=(14.84, 7.25), goal_xy=(17.8, 7.3), seed=1)
    out = tmp_path / "nav"
    result = navigate(None, out, settings, progress=False)
    assert result["reached"] and result["outcome"] == "reached"
    assert result["hazard_footholds"] == 0
    straight = math.hypot(17.8 - 14.84, 7.3 - 7.25)
    assert straight - settings.goal_tolerance_m - 0.01 < result["path_length_m"]
    assert result["path_length_m"] < 1.3 * result["shortest_safe_m"]
    on_disk = json.loads((out / "navigate.json").read_text())
    errors = on_disk["map_errors"]
    assert errors["observed_cells"] > 100 and errors["hazard_traversable"] in (None, 0.0)
    assert on_disk["frames"] == result["frames"] >= 5
    sortie = read_sortie(out / "sortie")
    assert len(sortie) == result["frames"]
    assert len(sortie.footholds) == result["footholds"] > 8
    walked = read_path_csv(out / "path.csv")
    assert walked[0] == pytest.approx([14.84, 7.25])
    assert np.hypot(*(walked[-1] - [17.8, 7.3])) <= settings.goal_tolerance_m
    tmap = load_map(out / "map")
    j, i, inside = tmap.grid.cell_of(walked)
    assert inside.all() and (tmap.prob[j, i] > 0.5).all()
    plans = [json.loads(line) for line in (out / "plans.jsonl").read_text().splitlines()]
    assert [p["frame"] for p in plans] == list(range(result["frames"] - 1))
    assert plans[0]["xy"] == pytest.approx([14.84, 7.25]) and plans[0]["t"] == 0.0
    assert not plans[0]["blocked"] and plans[0]["blind_cells"] == 0  # nothing walked yet
    assert all(isinstance(p["blocked"], bool) and p["blind_cells"] >= 0 for p in plans)
    walking = [p for p in plans if p["action"] == "walk"]
    assert walking and all(np.hypot(*np.subtract(p["path"][-1], [17.8, 7.3])) < 0.11
                           for p in walking)  # each plan ends at the goal's cell
    assert (out / "navigate.png").stat().st_size > 10_000
    with pytest.raises(InputError, match="hazard"):
        navigate(None, tmp_path / "bad", NavigateSettings(start_xy=(21.5, 12.0)),
                 progress=False)


def test_navigate_online_adapts_a_gauss_run_from_its_own_footholds(tmp_path) -> None:
    """``--online``: the learner learns from the walk's touchdowns, the map's ramp follows
    its threshold, and the adapted run is written to model/ (the base is not touched)."""
    from frames import random_model, wrap

    from anomalynav.apps.cli import main
    from anomalynav.models.detector import Detector

    base = wrap(random_model("gauss"), "gauss", threshold=30.0)
    with torch.no_grad():
        base.model_.gauss.mean.fill_(0.2)
    run = base.save(tmp_path / "gauss")
    out = tmp_path / "nav"
    assert main(["navigate", str(run), "--out", str(out), "--online", "--start", "14.84,7.25",
                 "--goal", "17.8,7.3", "--time-limit", "4", "--seed", "1",
                 "--no-progress"]) == 0
    online = json.loads((out / "navigate.json").read_text())["online"]
    assert online["updates"] >= 1 and online["refits"] >= 1
    assert online["ramp"]["threshold"] == pytest.approx(online["threshold"])
    assert online["rows"]["recent"] > 0
    adapted = Detector.load(out / "model")
    assert adapted.method_.name == "gauss"
    assert adapted.threshold_ == pytest.approx(online["threshold"])
    assert not np.allclose(adapted.model_.gauss.mean.numpy(), 0.2)  # it learnt
    assert np.allclose(Detector.load(run).model_.gauss.mean.numpy(), 0.2)


def test_navigate_online_refuses_what_it_cannot_adapt(tmp_path, capsys) -> None:
    from frames import random_model, wrap

    from anomalynav.apps.cli import main

    nvp = wrap(random_model("nvp"), "nvp-fixed").save(tmp_path / "nvp")
    for args, message in (([str(nvp)], "adapts gauss"), (["--truth-labels"], "needs a model")):
        assert main(["navigate", *args, "--online", "--out", str(tmp_path / "nav"),
                     "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err and "Traceback" not in err
        assert not (tmp_path / "nav").exists()


@pytest.mark.parametrize("args, message", [
    (["--truth-labels", "RUN"], "not both"),
    ([], "not both"),
    (["--truth-labels", "--start", "21.5,12"], "--start (21.5, 12) is on a hazard"),
    (["--truth-labels", "--goal", "-5,-5"], "--goal (-5, -5) is not inside the world"),
    (["--truth-labels", "--start", "nan,nan"], "--start (nan, nan) is not inside the world"),
    (["--truth-labels", "--time-limit", "1e308"], "--time-limit must be in (0, 3600] s"),
    (["--truth-labels", "--time-limit", "0"], "--time-limit must be in (0, 3600] s"),
    (["--truth-labels", "--goal", "x,y"], "not X,Y"),
    (["--truth-labels", "--condition", "snow"], "unknown condition"),
    (["--truth-labels", "--seed", "-1"], "--seed must be a non-negative integer"),
    (["--truth-labels", "--world-seed", "-1"], "--world-seed must be a non-negative integer"),
    (["--truth-labels", "--frame-interval", "0"], "--frame-interval must be in (0, 10]"),
    (["--truth-labels", "--footprint", "5"], "--footprint must be in [0, 2] m"),
])
def test_cli_navigate_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message
                                                       ) -> None:
    from anomalynav.apps.cli import main

    args = [str(tmp_path) if a == "RUN" else a for a in args]
    assert main(["navigate", *args, "--out", str(tmp_path / "nav"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "nav").exists()


def test_despeckle_removes_single_cells_and_keeps_blobs_and_steps() -> None:
    grid = GridGeometry((0.0, 0.0), 0.1, (20, 20))
    prob = np.full(grid.shape, 0.9, np.float32)
    count = np.ones(grid.shape, np.int32)
    prob[3, 3] = 0.05  # a lone false anomaly
    prob[10:14, 10:14] = 0.05  # a hazard four cells across
    prob[17, 3] = 0.05  # a lone cell the terrain's height marks as a step
    prob[0, :], count[0, :] = np.nan, 0  # unobserved
    keep = np.zeros(grid.shape, bool)
    keep[17, 3] = True
    out = despeckle(TraversabilityMap(prob=prob, count=count, grid=grid), 3, keep)
    assert out.prob[3, 3] == pytest.approx(0.9)
    blob = out.prob[10:14, 10:14]  # a blob stays but for its corners
    assert (np.isclose(blob, 0.05).sum(), np.isclose(blob[::3, ::3], 0.9).all()) == (12, True)
    assert out.prob[17, 3] == pytest.approx(0.05)
    assert np.isnan(out.prob[0]).all()
    same = despeckle(TraversabilityMap(prob=prob, count=count, grid=grid), 1, keep)
    np.testing.assert_array_equal(same.prob, prob)


def test_despeckle_is_the_median_of_each_windows_observed_cells() -> None:
    """On a random map with unobserved cells (windows of 1-9 observed cells, even counts
    too): each observed cell not kept is np.nanmedian of its 3x3 window's observed cells."""
    rng = np.random.default_rng(7)
    grid = GridGeometry((0.0, 0.0), 0.1, (30, 40))
    prob = rng.random(grid.shape).astype(np.float32)
    count = (rng.random(grid.shape) < 0.6).astype(np.int32)
    prob[count == 0] = np.nan
    keep = rng.random(grid.shape) < 0.1
    out = despeckle(TraversabilityMap(prob=prob, count=count, grid=grid), 3, keep).prob
    padded = np.pad(prob, 1, constant_values=np.nan)
    for r, c in zip(*np.nonzero(count > 0), strict=True):
        want = prob[r, c] if keep[r, c] else np.nanmedian(padded[r:r + 3, c:c + 3])
        assert out[r, c] == np.float32(want), (r, c)
    assert np.isnan(out[count == 0]).all()
