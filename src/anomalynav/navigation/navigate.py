"""The navigate folder: run the closed loop (``closed_loop``) and write what it walked.

Folder: ``sortie/`` (the frames, footholds and world truth of the walk, a sortie folder),
``map/`` (the final map, an ``anomalynav map`` folder), ``path.csv`` (the body's walked
path, header ``x,y``), ``plans.jsonl`` (per frame: the pose, what the robot did next and
the path it planned, ``closed_loop.plan_record``), ``navigate.png`` (map, truth, walked
and shortest safe path), ``navigate.json`` (outcome, lengths, footholds on hazard cells by
class, times) and, when the model learnt while walking (``--online``), ``model/``: the
adapted gauss run.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav import __version__
from anomalynav.atomic import atomic_dir, check_apart, check_replaceable
from anomalynav.data.artifacts import MAX_CELLS, path_csv
from anomalynav.data.grid import PlannedPath
from anomalynav.data.sortie import SortieWriter
from anomalynav.errors import InputError
from anomalynav.navigation.closed_loop import (
    Loop,
    LoopState,
    NavigateSettings,
    Observer,
    OnlineObserver,
    hazard_footholds,
    map_grid,
    run_loop,
    start_is_clear,
    walked_path,
)
from anomalynav.navigation.walker import BodyState
from anomalynav.online.learner import OnlineLearner, check_online_model
from anomalynav.pipeline.experience import Experience, walked_cells
from anomalynav.pipeline.mapping import (
    FusionGrid,
    FusionParams,
    map_errors,
    model_range,
    save_map,
)
from anomalynav.pipeline.planning import truth_shortest_path
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.gait import Gait
from anomalynav.sim.robot import Robot
from anomalynav.sim.sensor import D435
from anomalynav.sim.world import build_world
from anomalynav.viz.maps import map_figure

__all__ = ["NAVIGATE_FORMAT", "navigate"]

NAVIGATE_FORMAT = "anomalynav.navigate"


def _ends(world: Any, settings: NavigateSettings) -> tuple[np.ndarray, np.ndarray]:
    """Start and goal (world m): the settings', else the ends of the world's route; both
    must lie on ground-truth traversable ground inside the world."""
    truth = world.truth
    ends = []
    for end, xy, default in (("start", settings.start_xy, world.route[0]),
                             ("goal", settings.goal_xy, world.route[-1])):
        what = f"the route's {end}" if xy is None else f"{end}_xy"  # the field given
        p = np.asarray(default if xy is None else xy, dtype=np.float64)
        x0, x1, y0, y1 = map_grid(truth, settings.resolution).extent
        if not (x0 + 1 <= p[0] <= x1 - 1 and y0 + 1 <= p[1] <= y1 - 1):
            raise InputError(f"{what} ({p[0]:g}, {p[1]:g}) is not inside the world "
                             f"(x {x0 + 1:g}..{x1 - 1:g}, y {y0 + 1:g}..{y1 - 1:g} m)")
        if truth.hazard_at(p[None])[0] != 0:
            raise InputError(f"{what} ({p[0]:g}, {p[1]:g}) is on a hazard")
        if end == "start" and not start_is_clear(truth, p, settings.start_clear_m):
            raise InputError(f"{what} ({p[0]:g}, {p[1]:g}) has a hazard within "
                             f"{settings.start_clear_m:g} m: the robot must start on clear "
                             "ground (its camera cannot see the ground under and just "
                             "around it)")
        ends.append(p)
    return ends[0], ends[1]


def _start(loop: Loop, start: np.ndarray) -> LoopState:
    """The robot standing at ``start``, facing the goal, its four feet down."""
    gap = loop.goal - start
    body = BodyState(t=0.0, xy=start.copy(), yaw=math.atan2(gap[1], gap[0]))
    state = LoopState(body=body, trajectory=[(0.0, float(start[0]), float(start[1]))])
    state.touchdowns.extend(loop.gait.move(0.0, start, body.yaw))
    clear = Experience(foot_radius_m=0.0, body_radius_m=loop.settings.start_clear_m)
    loop.fusion.add_walked(walked_cells(np.zeros((0, 2)), start[None],
                                        loop.settings.resolution, clear, MAX_CELLS))
    loop.start_known = loop.fusion.walked.copy()
    loop.unobservable = np.zeros(loop.fusion.grid.shape, bool)
    return state


def _shortest(loop: Loop, start: np.ndarray) -> PlannedPath | None:
    """The shortest hazard-free path from start to goal on the true grid, if there is one."""
    try:
        return truth_shortest_path(loop.truth, start, loop.goal)
    except InputError:
        return None


def _result(loop: Loop, state: LoopState, walked: PlannedPath, truth_path: PlannedPath | None,
            wall_s: float, run: str | None) -> dict[str, Any]:
    """navigate.json's content."""
    start = walked.xy[0]
    shortest = None if truth_path is None else truth_path.length
    hazards = hazard_footholds(state.touchdowns, loop.truth)
    s = loop.settings
    return {
        "format": NAVIGATE_FORMAT, "version": __version__,
        "reached": state.outcome == "reached", "outcome": state.outcome,
        "detail": state.detail,
        "start_xy": start.round(3).tolist(), "goal_xy": loop.goal.round(3).tolist(),
        "final_xy": np.round(state.body.xy, 3).tolist(),
        "distance_to_goal_m": float(np.hypot(*(state.body.xy - loop.goal))),
        "path_length_m": walked.length, "shortest_safe_m": shortest,
        "length_ratio": walked.length / shortest if shortest else None,
        "footholds": len(state.touchdowns),
        "hazard_footholds": sum(hazards.values()), "hazard_footholds_by_class": hazards,
        "sim_time_s": state.body.t, "frames": state.frames, "replans": state.replans,
        "wall_s": wall_s, "model": run or "ground-truth labels",
        "online": loop.observer.summary(),
        "settings": {**asdict(replace(s, costs=None)), "costs": asdict(s.costs)},
    }


def _open_loop(run: Any, settings: NavigateSettings, writer: Any) -> tuple[Loop, np.ndarray]:
    """The loop's parts for a detector (or None: ground-truth labels)."""
    from anomalynav.pipeline.infer import model_record

    world = build_world("site", settings.world_seed)
    truth = world.truth_for(CONDITIONS[settings.condition].puddles)
    record = None if run is None else model_record(run[0], run[1])
    params = settings.fusion_params(FusionParams() if record is None
                                    else model_range(record)[0])
    robot = Robot()
    start, goal = _ends(world, settings)
    rng = np.random.default_rng([settings.seed, 2])
    observer: Observer | OnlineObserver
    if settings.online is not None and run is not None:  # checked by ``navigate``
        observer = OnlineObserver(OnlineLearner(run[0], D435.K, D435.width, D435.height,
                                                settings.online), params)
    else:
        observer = Observer(None if run is None else run[0], record, params,
                            settings.cell_step)
    loop = Loop(world=world, truth=truth, robot=robot, gait=Gait(robot, truth),
                settings=settings, observer=observer,
                fusion=FusionGrid(map_grid(truth, settings.resolution), D435.K, params),
                goal=goal, writer=writer, phase=float(rng.uniform(0, 2 * np.pi)))
    return loop, start


#: The settings ``navigate`` uses when given none.
DEFAULT_SETTINGS = NavigateSettings()


def navigate(run: str | Path | None, out: str | Path,
             settings: NavigateSettings = DEFAULT_SETTINGS, *, device: str | None = None,
             progress: bool = True) -> dict[str, Any]:
    """Walk from start to goal in a simulated site world and write the navigate folder.

    Args:
        run: a trained model's folder or an exported .onnx file (``load_model``; ONNX
            models score as exported, ``export-model --cell-step``, whatever
            ``cell_step``); None fuses the frames'
            ground-truth labels instead (the upper bound of what a perfect detector gives).
        out: the folder to write (replaced if it is an earlier navigate folder).
        settings: world, condition, start and goal, timing, footprint, costs.
        device: torch device for the model (``--device``); default CPU.
        progress: a tqdm bar over the frames.
    Returns:
        The content of navigate.json.
    """
    from tqdm import tqdm

    from anomalynav.deploy.runtime import load_model

    out = Path(out)
    check_replaceable(out, "navigate.json", NAVIGATE_FORMAT, "a navigate folder")
    if run is not None:
        check_apart(out, run, "model", inside_ok=True)
    det = None if run is None else (load_model(run, device=device), str(run))
    if settings.online is not None:
        if det is None:
            raise InputError("online learning needs a model to start from, not the "
                             "ground-truth labels")
        check_online_model(det[0])
    t0 = time.perf_counter()
    with atomic_dir(out) as tmp:
        cam = D435
        meta = {"source": "anomalynav navigate", "world": "site",
                "world_seed": settings.world_seed, "condition": settings.condition,
                "seed": settings.seed, "robot": Robot().as_dict()}
        with SortieWriter(tmp / "sortie", K=cam.K, width=cam.width, height=cam.height,
                          camera=cam.as_dict(), meta=meta) as writer:
            loop, start = _open_loop(det, settings, writer)
            limit = settings.time_limit_s or (
                60.0 + 3.0 * float(np.hypot(*(loop.goal - start))) / loop.robot.speed)
            state = _start(loop, start)
            steps = limit / settings.frame_interval_s  # what the limit allows; a tiny
            most = math.ceil(steps - 1e-9) if steps <= 1e9 else None  # interval: no total
            with tqdm(desc="navigate", unit="frame", total=most, disable=not progress) as bar:
                run_loop(loop, state, limit, bar)
            tds = state.touchdowns
            writer.set_footholds([td[0] for td in tds], [td[1] for td in tds],
                                 np.asarray([td[2] for td in tds], np.float64).reshape(-1, 3))
            writer.set_world(loop.truth)
        walked, shortest = walked_path(state, loop.fusion.grid), _shortest(loop, start)
        result = _result(loop, state, walked, shortest, round(time.perf_counter() - t0, 2),
                         None if det is None else det[1])
        _write(loop, state, tmp, out, result, (walked, shortest))
    return result


def _write(loop: Loop, state: LoopState, tmp: Path, out: Path, result: dict[str, Any],
           paths: tuple[PlannedPath, PlannedPath | None]) -> None:
    """The map, path, plans, figure and navigate.json into the folder being written;
    ``paths``: the walked one and the shortest safe one on the true grid."""
    walked, shortest = paths
    tmap = loop.fusion.to_map()
    errors = map_errors(tmap, loop.truth)
    tmap = replace(tmap, meta={**tmap.meta, "sortie": str((out / "sortie").resolve()),
                               "start_xy": result["start_xy"], "errors": errors})
    result["map_errors"] = {k: errors[k] for k in ("observed_cells", "free_untraversable",
                                                   "hazard_traversable")}
    save_map(tmap, tmp / "map")
    loop.observer.save_model(tmp / "model")  # with --online: the model as it ended the walk
    (tmp / "path.csv").write_text(path_csv(walked), encoding="utf-8")
    (tmp / "plans.jsonl").write_text("".join(json.dumps(p) + "\n" for p in state.plans),
                                     encoding="utf-8")
    title = (f"{result['outcome']}: {walked.length:.1f} m walked, "
             f"{result['hazard_footholds']} footholds on hazards")
    (tmp / "navigate.png").write_bytes(map_figure(tmap, hazard_truth=loop.truth, path=walked,
                                                  truth_path=shortest, title=title,
                                                  path_label="walked"))
    (tmp / "navigate.json").write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
