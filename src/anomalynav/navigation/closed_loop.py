"""``anomalynav navigate``: the robot walks to a goal in the simulator, learning its map as it goes.

Loop, once per frame interval: render the camera's frame at the body's pose; score it
(the model's dense anomaly map, or the frame's ground-truth labels for an upper bound);
fuse it into the map (``FusionGrid``: only this frame's cells change, no recompute) with
the footholds and body path walked so far as known traversable ground; plan from the body
to the goal on the map as the robot's footprint sees it (``footprint_map``) with the cost
model of ``anomalynav.pipeline.planning``; walk the path for one interval
(``navigation.walker``: the trot places real footholds, ``sim.gait``). It stops at the goal,
when it has not moved for ``patience`` frames (stuck; while it finds no path it turns in
place to look around), or at the time limit. The folder it writes holds the sortie it
walked, the final map, the walked path and ``navigate.json`` (reached, length, footholds on
hazard cells by class, time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from anomalynav.data.artifacts import MAX_CELLS, ModelRecord
from anomalynav.data.grid import GridGeometry, PlannedPath, TraversabilityMap
from anomalynav.data.sortie import (
    HAZARD_NAMES,
    LABEL_TRAVERSABLE,
    LABEL_UNTRAVERSABLE,
    WorldTruth,
)
from anomalynav.errors import InputError
from anomalynav.models.inputs import checked_cell_step
from anomalynav.navigation.walker import BodyState, Motion, along, step_towards
from anomalynav.online.learner import OnlineLearner, OnlineSettings, Update
from anomalynav.pipeline.experience import Experience, walked_cells
from anomalynav.pipeline.mapping import FusionGrid, FusionParams, ScoreRamp
from anomalynav.pipeline.planning import CostModel, plan
from anomalynav.sim.canvas import World
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.gait import Gait, Touchdown
from anomalynav.sim.render import Rendered, render
from anomalynav.sim.robot import Robot, camera_pose
from anomalynav.sim.sensor import D435

__all__ = ["Loop", "LoopState", "NavigateSettings", "Observer", "OnlineObserver", "despeckle",
           "footprint_map", "hazard_footholds", "known_ground", "map_grid", "plan_record",
           "run_loop", "start_is_clear", "walked_path"]

#: Stream ids of the loop's randomness (as in ``sim.simulate``).
_PHASE, _FRAME = 2, 3


#: Longest time limit (simulated s): an hour's walk is 2 km in a 40 m world, and its sortie
#: (a frame a second, ~1.1 MB each) about 4 GB; without a bound a robot that never gets
#: stuck and never arrives would walk on until the disk is full.
MAX_TIME_LIMIT_S = 3600.0


@dataclass(frozen=True)
class NavigateSettings:
    """One closed-loop run, checked once on construction (``InputError`` names the value).

    Attributes:
        world_seed: the site world walked. condition: its condition (sun, twilight, ...).
        start_xy, goal_xy: world metres; default the ends of the world's route.
        seed: gait phase and sensor noise.
        frame_interval_s: seconds between frames (the robot walks speed x this per frame).
        time_limit_s: stop after this much simulated time; default 60 s + 3 x the straight
            distance at walking speed; at most ``MAX_TIME_LIMIT_S``.
        goal_tolerance_m: the goal is reached within this distance of the body.
        footprint_m: radius the feet can land in around the body (its hips are 0.40 m
            out): the planner sees each cell as the worst cell within this radius.
        costs: the planner's cost model (unknown ground costs ``unknown_cost`` per metre
            so the robot explores; it only steps on observed cells).
        patience: frames without moving before the robot counts as stuck.
        resolution: map cell side (m).
        start_clear_m: the ground within this radius of the start is known traversable
            (the robot was set down there; its camera never sees the ground under and just
            around it): the start must be that far from every hazard.
        cell_step: the model scores every n-th cell of its dense map along each axis
            (``Detector.score_image``): at 2 m a stride-8 cell is 4 cm, finer than the
            map's cells, and the flow head is most of a frame's cost.
        despeckle_cells: the planner sees the map through a median of this many cells
            across (``despeckle``; 1: off), so single-cell false anomalies do not close
            corridors; the terrain's steps are kept as they are.
        back_off_m: how far it walks back along its own path when the ground in front of
            its feet stays unobserved (the camera's blind zone) and it cannot go on.
        online: adapt a gauss model to the walk from its own footholds
            (``OnlineObserver``, ``anomalynav.online``); None: the model stays as trained.
        decisive_range_m: override ``FusionParams.decisive_range_m`` (pixels farther than
            this never condemn a cell); 0 lets every range condemn; None keeps the default.
    """

    world_seed: int = 0
    condition: str = "sun"
    start_xy: tuple[float, float] | None = None
    goal_xy: tuple[float, float] | None = None
    seed: int = 0
    frame_interval_s: float = 1.0
    time_limit_s: float | None = None
    goal_tolerance_m: float = 0.4
    footprint_m: float = 0.5
    costs: CostModel = field(default_factory=lambda: CostModel(unknown_cost=3.0))
    patience: int = 8
    resolution: float = 0.1
    start_clear_m: float = 1.2
    cell_step: int = 2
    back_off_m: float = 0.6
    despeckle_cells: int = 3
    online: OnlineSettings | None = None
    decisive_range_m: float | None = None

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise InputError(f"unknown condition {self.condition!r}; choose one of "
                             f"{', '.join(CONDITIONS)}")
        for what, v in (("world_seed", self.world_seed), ("seed", self.seed)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError(f"{what} must be a non-negative integer, got {v!r}")
        for name in ("frame_interval_s", "goal_tolerance_m", "resolution"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 < v <= 10):
                raise InputError(f"{name} must be in (0, 10], got {v!r}")
        for name in ("footprint_m", "start_clear_m", "back_off_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= 2):
                raise InputError(f"{name} must be in [0, 2] m, got {v!r}")
        t = self.time_limit_s
        if t is not None and not (isinstance(t, int | float) and math.isfinite(t)
                                  and 0 < t <= MAX_TIME_LIMIT_S):
            raise InputError(f"time_limit_s must be in (0, {MAX_TIME_LIMIT_S:g}] s, got {t!r}")
        checked_cell_step(self.cell_step)
        if not (isinstance(self.despeckle_cells, int) and self.despeckle_cells in (1, 3, 5)):
            raise InputError(f"despeckle_cells must be 1 (off), 3 or 5, got "
                             f"{self.despeckle_cells!r}")
        if not isinstance(self.patience, int) or self.patience < 1:
            raise InputError(f"patience must be a positive integer, got {self.patience!r}")
        if self.online is not None and not isinstance(self.online, OnlineSettings):
            raise InputError(f"online must be OnlineSettings or None, got {self.online!r}")
        d = self.decisive_range_m
        if d is not None and not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
            raise InputError(f"decisive_range_m must be None or >= 0 m, got {d!r}")

    def fusion_params(self, base: FusionParams) -> FusionParams:
        """``base`` (the model's fusion parameters) with this run's override applied."""
        if self.decisive_range_m is None:
            return base
        return replace(base, decisive_range_m=self.decisive_range_m or None)


class Observer:
    """Per-pixel log-odds of traversability of a rendered frame.

    With a detector: the ramp of its record applied to its dense scores (only the image
    rows that reach the fusion's range are scored). Without one: the frame's ground-truth
    labels at +-``max_obs_logit`` (the upper bound the benchmark compares with).
    """

    def __init__(self, detector: Any | None, record: ModelRecord | None,
                 params: FusionParams, cell_step: int = 1) -> None:
        self.detector, self.params, self.cell_step = detector, params, cell_step
        self.ramp = None if record is None else ScoreRamp.from_model(record)

    def learn(self, touchdowns: list[Touchdown]) -> None:
        """A model as trained learns nothing from the walk (``OnlineObserver`` does)."""

    def summary(self) -> None:
        """navigate.json's ``online`` record: none, the model did not adapt."""

    def save_model(self, folder: Path) -> None:
        """Nothing to save: the model is the run navigate was given."""

    def logit(self, frame: Rendered, K: np.ndarray, T_world_camera: np.ndarray,
              stamp: float) -> np.ndarray:
        """(H, W) float32 log-odds of P(traversable), NaN = unknown (``stamp`` unused)."""
        if self.detector is None or self.ramp is None:
            lg = np.full(frame.label.shape, np.nan, np.float32)
            lg[frame.label == LABEL_TRAVERSABLE] = self.params.max_obs_logit
            lg[frame.label == LABEL_UNTRAVERSABLE] = -self.params.max_obs_logit
            lg[~(frame.depth > 0)] = np.nan
            return lg
        stack, _ = self.detector.frame_input(frame.rgb, frame.depth, K, T_world_camera[:3, :3])
        valid = np.isfinite(frame.depth) & (frame.depth > 0)
        near = valid & (frame.depth <= self.params.max_range_m)
        rows = np.nonzero(near.any(axis=1))[0]
        out = np.full(frame.depth.shape, np.nan, np.float32)
        if len(rows) == 0:
            return out
        top = max(0, (int(rows[0]) - 16) // 4 * 4)  # keep the dense grid's 4 px stride
        if frame.depth.shape[0] - top >= 32:
            out[top:] = self.ramp.logit(self.detector.score_image(
                stack[:, top:], valid[top:], cell_step=self.cell_step))
        return out


class OnlineObserver:
    """Per-pixel log-odds from a model that adapts to the walk (``navigate --online``).

    The ``OnlineLearner`` scores each frame with its current Gaussian; before each frame it
    learns from the touchdowns placed since the last one (the frames it remembers that saw
    each foothold before it was stepped on), so the next frame is scored by a model that
    knows the ground under the robot's feet, in this world's light. The probability ramp
    follows the learner's threshold and held-out spread after every refit.
    """

    def __init__(self, learner: OnlineLearner, params: FusionParams) -> None:
        self.learner, self.params = learner, params
        self.updates: list[Update] = []
        self.learned = 0  # touchdowns already handed to the learner
        self.ramp = self._ramp()

    def _ramp(self) -> ScoreRamp:
        assert self.learner.threshold is not None
        return ScoreRamp.from_quantiles(self.learner.threshold,
                                        self.learner.score_quantiles())

    def learn(self, touchdowns: list[Touchdown]) -> None:
        """Learn from the touchdowns after the first ``learned`` (indices are foothold ids:
        every ``heldout_every``-th is held out for the threshold)."""
        new = touchdowns[self.learned:]
        if not new:
            return
        ids = np.arange(self.learned, len(touchdowns))
        self.learned = len(touchdowns)
        update = self.learner.learn(np.asarray([td[2] for td in new], np.float64),
                                    np.asarray([td[0] for td in new], np.float64), ids)
        if update is not None:
            self.updates.append(update)
            if update.refit:
                self.ramp = self._ramp()

    def logit(self, frame: Rendered, K: np.ndarray, T_world_camera: np.ndarray,
              stamp: float) -> np.ndarray:
        """(H, W) float32 log-odds of P(traversable), NaN = unknown; remembers the frame
        (``K`` is the learner's, given when it was built)."""
        scores = self.learner.score_frame(stamp, frame.rgb, frame.depth, T_world_camera)
        return self.ramp.logit(scores)

    def save_model(self, folder: Path) -> None:
        """The adapted model as it ended the walk, a run folder."""
        self.learner.detector().save(folder)

    def summary(self) -> dict[str, Any]:
        """navigate.json's ``online`` record: settings, updates, refits, thresholds."""
        return {"settings": self.learner.settings_json(), "updates": len(self.updates),
                "refits": sum(u.refit for u in self.updates),
                "rows": self.learner.pool.sizes(),
                "threshold": self.learner.threshold,
                "ramp": {"threshold": self.ramp.threshold, "scale": self.ramp.scale}}


def map_grid(truth: WorldTruth, resolution: float) -> GridGeometry:
    """The grid covering a simulated world, its origin on a multiple of ``resolution``."""
    ny, nx = truth.height.shape
    lo = np.floor((truth.origin - truth.resolution / 2) / resolution)
    hi = np.ceil((truth.origin + (np.array([nx, ny]) - 0.5) * truth.resolution) / resolution)
    w, h = (hi - lo).astype(int).tolist()
    return GridGeometry((float(lo[0] * resolution), float(lo[1] * resolution)), resolution,
                        (h, w))


def despeckle(tmap: TraversabilityMap, size: int, keep: np.ndarray) -> TraversabilityMap:
    """The map with each observed cell at the median P(traversable) of the observed cells in
    its ``size`` x ``size`` window, except the ``keep`` (H, W) bool cells (the terrain's
    steps), which stay as they are. A detector's false anomalies come as single cells
    scattered over free ground (in rain they block every corridor once the footprint takes
    the worst cell within 0.5 m); a real hazard is a blob of cells and survives, one cell
    thinner at its edge. ``size`` 1: the map unchanged."""
    if size <= 1:
        return tmap
    k = size // 2
    known = tmap.known & np.isfinite(tmap.prob)
    p = np.pad(np.where(known, tmap.prob, np.nan), k, constant_values=np.nan)
    rows, cols = np.nonzero(known & ~keep)
    # each such cell's window (size^2, M), NaN (unobserved) sorted last; its median is
    # that of its n observed values (n >= 1: the cell itself), as np.nanmedian gives it
    window = np.sort(np.stack([p[rows + dy, cols + dx] for dy in range(size)
                               for dx in range(size)]), axis=0)
    n = np.isfinite(window).sum(axis=0)
    at = np.arange(len(rows))
    med = (window[(n - 1) // 2, at] + window[n // 2, at]) / 2
    prob = np.asarray(tmap.prob, dtype=np.float32).copy()
    prob[rows, cols] = med
    return replace(tmap, prob=prob)


def footprint_map(tmap: TraversabilityMap, radius_m: float,
                  keep_xy: np.ndarray | None = None) -> TraversabilityMap:
    """The map as the body's centre sees it: each cell takes the lowest P(traversable) of
    the observed cells within ``radius_m`` (where the feet may land) and counts as observed
    if any of them is. Cells within ``radius_m`` of the (K, 2) points ``keep_xy`` (where
    the robot stands, its goal) keep their own value, so a false anomaly beside the robot
    never traps it and one beside the goal never makes it unreachable."""
    r = radius_m / tmap.resolution
    k = math.ceil(r)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    disc = xx * xx + yy * yy <= r * r + 1e-9
    known = tmap.known & np.isfinite(tmap.prob)
    worst = ndimage.minimum_filter(np.where(known, tmap.prob, 2.0), footprint=disc,
                                   mode="constant", cval=2.0)
    seen = ndimage.maximum_filter(known.astype(np.uint8), footprint=disc, mode="constant")
    prob = np.where(worst <= 1.0, worst, np.nan).astype(np.float32)
    count = np.where(seen > 0, np.maximum(tmap.count, 1), 0).astype(np.int32)
    if keep_xy is not None:
        rows, cols = np.indices(tmap.shape)
        centres = tmap.grid.centre_of(rows, cols)
        own = np.zeros(tmap.shape, bool)
        for xy in np.asarray(keep_xy, np.float64).reshape(-1, 2):
            own |= np.hypot(*(centres - xy).transpose(2, 0, 1)) <= radius_m
        prob[own], count[own] = tmap.prob[own], tmap.count[own]
    return TraversabilityMap(prob=prob, count=count, grid=tmap.grid, frame_id=tmap.frame_id,
                             meta=tmap.meta)


@dataclass
class LoopState:
    """What the loop has produced so far."""

    body: BodyState
    trajectory: list[tuple[float, float, float]]
    touchdowns: list[Touchdown] = field(default_factory=list)
    frames: int = 0
    replans: int = 0
    still: int = 0
    #: the last interval stopped at unobserved ground the path needed
    blocked: bool = False
    outcome: str = ""
    detail: str = ""
    path: np.ndarray | None = None
    #: one record per frame of what the robot decided (``plan_record``)
    plans: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class Loop:
    """The parts of one run: the world, the robot and its gait, the observer, the map being
    fused, the goal (world m) and the sortie writer that records the frames."""

    world: World
    truth: WorldTruth
    robot: Robot
    gait: Gait
    settings: NavigateSettings
    observer: Observer | OnlineObserver
    fusion: FusionGrid
    goal: np.ndarray
    writer: Any
    phase: float
    experience: Experience = field(default_factory=Experience)
    #: (H, W) bool: the clear ground around the start, known without a frame
    start_known: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    #: (H, W) bool: unobserved cells the robot was blocked by (impassable to the planner)
    unobservable: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))


def _sense(loop: Loop, state: LoopState) -> None:
    """Render the frame at the body's pose, record it and fuse it with the walk so far."""
    s, cam = loop.settings, D435
    cond = CONDITIONS[s.condition]
    T = camera_pose(loop.truth, loop.robot, state.body.xy, state.body.yaw, state.body.t,
                    loop.phase)
    rng = np.random.default_rng([s.seed, _FRAME, list(CONDITIONS).index(s.condition),
                                 state.frames])
    frame = render(loop.world, loop.truth, cam, T, cond, rng, time=state.body.t)
    loop.writer.add_frame(state.body.t, frame.rgb, frame.depth, T, label=frame.label,
                          hazard=frame.hazard)
    loop.observer.learn(state.touchdowns)  # the online model learns before it scores
    loop.fusion.add_frame(frame.depth, loop.observer.logit(frame, cam.K, T, state.body.t), T)
    state.frames += 1


def _mark_walked(loop: Loop, state: LoopState, since: int, feet_since: int) -> None:
    """Add the footholds and body path since the given indices as walked cells."""
    path = np.asarray([p[1:] for p in state.trajectory[max(since - 1, 0):]], np.float64)
    feet = np.asarray([td[2][:2] for td in state.touchdowns[feet_since:]],
                      np.float64).reshape(-1, 2)
    loop.fusion.add_walked(walked_cells(feet, path, loop.settings.resolution,
                                        loop.experience, MAX_CELLS))


def _replan(loop: Loop, state: LoopState, tmap: TraversabilityMap, blind: np.ndarray
            ) -> bool:
    """Plan from the body to the goal; False (the reason in ``detail``) when there is no
    path on the map as it is now. ``blind``: (H, W) bool cells the walker found unseen
    (``unobservable``, less ``known_ground``), impassable here.

    The footprint view keeps the goal's own cells (a false anomaly beside it must not make
    it unreachable); only when the robot's own cell is blocked in that view (a false
    anomaly within the footprint) is the ground around the robot kept too, to let it leave.
    Keeping it always would let a path squeeze through a gap next to the robot (a thin
    wall's), feet landing on the wall beside it.
    """
    fp = loop.settings.footprint_m
    tmap = despeckle(tmap, loop.settings.despeckle_cells, loop.fusion.steps())
    if blind.any():
        tmap = TraversabilityMap(prob=np.where(blind, 0.0, tmap.prob).astype(np.float32),
                                 count=np.where(blind, 1, tmap.count).astype(np.int32),
                                 grid=tmap.grid, frame_id=tmap.frame_id, meta=tmap.meta)
    for keep in (loop.goal[None], np.stack([state.body.xy, loop.goal])):
        view = footprint_map(tmap, fp, keep_xy=keep)
        try:
            state.path = plan(view, state.body.xy, loop.goal, loop.settings.costs).xy
        except InputError as e:
            problem = e.problem.removeprefix("no path: ")
            state.path, state.detail = None, f"no path: {problem}"
            if "start cell is impassable" not in e.problem:
                return False
            continue
        state.replans += 1
        state.detail = ""
        return True
    return False


def known_ground(loop: Loop) -> np.ndarray:
    """(H, W) bool: the cells a foot may take: seen by a frame, walked on (the robot stood
    there, whether or not a frame saw it: the camera never sees under the body), or the
    start's clear ground."""
    return (loop.fusion.count > 0) | loop.fusion.walked | loop.start_known


def _move_body(loop: Loop, state: LoopState, body: BodyState) -> None:
    """The body at its next substep pose: recorded, and the gait's new touchdowns."""
    state.body = body
    state.trajectory.append((body.t, *map(float, body.xy)))
    state.touchdowns.extend(loop.gait.move(body.t, body.xy, body.yaw))


def _look_around(loop: Loop, state: LoopState) -> None:
    """No path: turn in place by 45 degrees over one interval (stepping on the spot), so the
    next frames see new ground and the evidence can change; it counts as not moving."""
    t_end = state.body.t + loop.settings.frame_interval_s
    steps = max(round(loop.settings.frame_interval_s / Motion.substep_s), 1)
    since, feet_since = len(state.trajectory), len(state.touchdowns)
    for _ in range(steps):
        _move_body(loop, state, BodyState(min(state.body.t + Motion.substep_s, t_end),
                                          state.body.xy,
                                          state.body.yaw + math.radians(45) / steps))
    state.still += 1
    _mark_walked(loop, state, since, feet_since)


def _back_off(loop: Loop, state: LoopState, motion: Motion) -> None:
    """Blocked twice by ground no frame has seen: walk backwards along the walked path for
    one interval (at most ``back_off_m``), still facing ahead, so the camera sees the
    ground just in front of the feet and the path's start leaves the blind cells beside
    it; it counts as not moving."""
    pts = np.asarray([p[1:] for p in state.trajectory], np.float64)[::-1]
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
    back = pts[keep]
    t_end = state.body.t + loop.settings.frame_interval_s
    since, feet_since = len(state.trajectory), len(state.touchdowns)
    if len(back) > 1:
        goal = along(back, back[0], loop.settings.back_off_m)
        back = np.vstack([back[:np.searchsorted(
            np.cumsum(np.r_[0.0, np.hypot(*np.diff(back, axis=0).T)]),
            loop.settings.back_off_m)], goal])
    d = motion.speed * motion.substep_s
    while state.body.t < t_end - 1e-9:
        xy = along(back, state.body.xy, d) if len(back) > 1 else state.body.xy
        _move_body(loop, state, BodyState(min(state.body.t + motion.substep_s, t_end), xy,
                                          state.body.yaw))
    state.still += 1
    state.blocked = False
    _mark_walked(loop, state, since, feet_since)


def _walk_interval(loop: Loop, state: LoopState, motion: Motion) -> None:
    """Follow the current path for one frame interval, placing footholds.

    Only ``known_ground`` may take a foot; where the path asks for more, the unknown cells
    there are marked unobservable: they lie in the camera's blind zone in front of the
    feet, so no later frame will see them from here, and the planner treats them as
    impassable from now on.
    """
    assert state.path is not None
    t_end = state.body.t + loop.settings.frame_interval_s
    moved = False
    since, feet_since = len(state.trajectory), len(state.touchdowns)
    seen = known_ground(loop)
    state.blocked = False
    while state.body.t < t_end - 1e-9:
        step = step_towards(state.body, state.path, seen, loop.fusion.grid, motion)
        _move_body(loop, state, step.body)
        moved |= step.moved
        if step.blocked_by is not None:
            loop.unobservable[step.blocked_by] = True
            state.blocked = True
        if np.hypot(*(state.body.xy - loop.goal)) <= loop.settings.goal_tolerance_m:
            break
    state.still = 0 if moved else state.still + 1
    _mark_walked(loop, state, since, feet_since)


def run_loop(loop: Loop, state: LoopState, limit_s: float, bar: Any = None) -> LoopState:
    """Sense, fuse, plan and walk until the goal, stuck, or ``limit_s`` of simulated time."""
    motion = Motion(speed=loop.robot.speed)
    while True:
        _sense(loop, state)
        tmap = loop.fusion.to_map()
        if np.hypot(*(state.body.xy - loop.goal)) <= loop.settings.goal_tolerance_m:
            state.outcome = "reached"
            return state
        if state.body.t >= limit_s:
            state.outcome, state.detail = "time limit", f"{limit_s:.0f} s"
            return state
        if state.still >= loop.settings.patience:
            state.outcome = "stuck"
            state.detail = state.detail or f"did not move for {state.still} frames"
            return state
        blind = loop.unobservable & ~known_ground(loop)  # impassable to the planner
        planned = _replan(loop, state, tmap, blind)
        action = ("look around" if not planned else
                  "back off" if state.blocked and state.still > 0 else "walk")
        state.plans.append(plan_record(state, action, int(blind.sum())))
        if action == "walk":
            _walk_interval(loop, state, motion)
        elif action == "back off":
            _back_off(loop, state, motion)
        else:
            _look_around(loop, state)
        if bar is not None:
            bar.update()


def plan_record(state: LoopState, action: str, blind_cells: int = 0,
                spacing_m: float = 0.25) -> dict[str, Any]:
    """One line of ``plans.jsonl``: the frame, time (s), body pose (world m, rad), what the
    robot did next (walk, back off, look around), why it found no path, whether the last
    interval's walk stopped at ground no frame had seen (``blocked``), how many such cells
    the planner now avoids (``blind_cells``), and the planned path (world m) thinned to a
    point every ``spacing_m``, so a run's decisions can be replayed on its final map
    without running it again."""
    path = None
    if state.path is not None and len(state.path):
        xy = np.asarray(state.path, np.float64)
        s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
        keep = np.unique(np.r_[np.searchsorted(s, np.arange(0.0, s[-1], spacing_m)),
                               len(xy) - 1])
        path = xy[keep].round(2).tolist()
    return {"frame": state.frames - 1, "t": round(state.body.t, 2),
            "xy": np.round(state.body.xy, 3).tolist(), "yaw": round(state.body.yaw, 3),
            "action": action, "detail": state.detail, "blocked": state.blocked,
            "blind_cells": int(blind_cells), "path": path}


def start_is_clear(truth: WorldTruth, xy: np.ndarray, radius_m: float) -> bool:
    """No ground-truth hazard vertex lies within ``radius_m`` of ``xy`` (world m)."""
    r = truth.resolution
    k = math.ceil(radius_m / r) + 1
    j, i = truth.index(np.asarray(xy, np.float64)[None])
    rows = np.clip(np.arange(j[0] - k, j[0] + k + 1), 0, truth.hazard.shape[0] - 1)
    cols = np.clip(np.arange(i[0] - k, i[0] + k + 1), 0, truth.hazard.shape[1] - 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    vx = truth.origin[0] + cc * r
    vy = truth.origin[1] + rr * r
    near = np.hypot(vx - xy[0], vy - xy[1]) <= radius_m
    return bool((truth.hazard[rr[near], cc[near]] == 0).all())


def hazard_footholds(touchdowns: list[Touchdown], truth: WorldTruth) -> dict[str, int]:
    """Footholds on ground-truth hazard cells, by class name (only classes that occur)."""
    if not touchdowns:
        return {}
    xy = np.asarray([td[2][:2] for td in touchdowns], np.float64)
    classes = truth.hazard_at(xy)
    out: dict[str, int] = {}
    for c in classes[classes != 0].tolist():
        name = HAZARD_NAMES.get(int(c), f"class {c}")
        out[name] = out.get(name, 0) + 1
    return out


def walked_path(state: LoopState, grid: GridGeometry) -> PlannedPath:
    """The body's trajectory as a path (for figures and path.csv)."""
    xy = np.asarray([p[1:] for p in state.trajectory], np.float64)
    j, i, _ = grid.cell_of(xy)
    length = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
    return PlannedPath(xy=xy, cells=np.stack([j, i], axis=1), length=length, cost=math.nan,
                       params={"walked": True})
