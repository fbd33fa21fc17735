"""``simulate_sortie``: a robot walks a simulated world and records a sortie folder."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from anomalynav import __version__
from anomalynav.atomic import check_replaceable
from anomalynav.data.sortie import FORMAT_NAME as SORTIE_FORMAT
from anomalynav.data.sortie import Hazard, SortieWriter
from anomalynav.errors import InputError
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.render import render
from anomalynav.sim.robot import Robot, walk
from anomalynav.sim.sensor import D435, ZR300, CameraModel
from anomalynav.sim.world import build_world

WORLDS: dict[str, CameraModel] = {"base": ZR300, "site": D435}
#: Stream ids that keep each use of randomness independent of the others.
_PITCH, _WALK, _FRAME = 1, 2, 3


def _check(world: str, condition: str, frames: int, seed: int,
           resolution: tuple[int, int] | None, pitch_deg: float | None, drift: float,
           world_seed: int | None) -> None:
    if world not in WORLDS:
        raise InputError(f"unknown world {world!r}; choose one of {', '.join(WORLDS)}")
    if condition not in CONDITIONS:
        raise InputError(f"unknown condition {condition!r}; choose one of "
                         f"{', '.join(CONDITIONS)}")
    if not isinstance(frames, int | np.integer) or not 1 <= frames <= 100_000:
        raise InputError(f"frames must be an integer from 1 to 100000, got {frames!r}")
    for name, value in (("seed", seed), ("world seed", world_seed)):
        if value is not None and (not isinstance(value, int | np.integer) or value < 0):
            raise InputError(f"{name} must be a non-negative integer, got {value!r}")
    if resolution is not None:
        ok = (len(resolution) == 2
              and all(isinstance(v, int | np.integer) and 16 <= v <= 4096 for v in resolution))
        if not ok:
            raise InputError(f"resolution must be WxH with 16..4096 pixels each, "
                             f"got {resolution!r}")
    if pitch_deg is not None and not (math.isfinite(pitch_deg) and -30 <= pitch_deg <= 80):
        raise InputError(f"pitch must be between -30 and 80 degrees, got {pitch_deg!r}")
    if not (math.isfinite(drift) and 0 <= drift <= 0.5):
        raise InputError(f"drift must be between 0 and 0.5, got {drift!r}")


def simulate_sortie(out: Path, *, world: str = "site", condition: str = "sun",
                    frames: int = 100, seed: int = 0, resolution: tuple[int, int] | None = None,
                    pitch_deg: float | None = None, progress: bool = True,
                    world_seed: int | None = None, drift: float = 0.0,
                    noise: bool = True) -> Path:
    """Simulate one sortie and write it to ``out`` (atomically; replaces an old sortie).

    Args:
        out: the sortie folder to write.
        world: ``base`` (park/forest/farm, ZR300-like 640x480 camera) or ``site`` (search-
            and-rescue ground with every hazard class, D435-like 848x480 camera).
        condition: sun, twilight, rain, wet or fire.
        frames: number of frames, evenly timed over one walk of the world's route.
        seed: sortie seed: camera pitch, gait phase, small path offset, all noise.
        resolution: (W, H) pixels; default per world. Intrinsics scale with it.
        pitch_deg: camera pitch down (deg); default drawn from the seed in [12, 28].
        progress: show a progress bar.
        world_seed: the world (layout and route); default: 0 for ``site`` (one site walked
            in every condition), ``seed`` for ``base`` (a new place per sortie).
        drift: odometry drift (about the share of the distance walked that becomes pose
            error); it moves the recorded poses and footholds alike.
        noise: False for exact depth (range limits only) and noise-free colour.
    Returns:
        ``out``. Raises InputError for bad arguments or an ``out`` that is not a sortie.
    """
    out = Path(out)
    _check(world, condition, frames, seed, resolution, pitch_deg, drift, world_seed)
    check_replaceable(out, "sortie.json", SORTIE_FORMAT, "a sortie")
    cond = CONDITIONS[condition]
    cond_id = list(CONDITIONS).index(condition)
    wseed = int(world_seed if world_seed is not None else (0 if world == "site" else seed))
    w = build_world(world, wseed)
    truth = w.truth_for(cond.puddles)
    cam = WORLDS[world]
    if resolution is not None:
        cam = cam.resized(int(resolution[0]), int(resolution[1]))

    pitch_rng = np.random.default_rng([seed, _PITCH])
    pitch = float(pitch_deg) if pitch_deg is not None else float(pitch_rng.uniform(12, 28))
    robot = Robot(speed=float(pitch_rng.uniform(0.55, 0.65)),
                  gait_period=float(pitch_rng.uniform(0.65, 0.75)), pitch_deg=pitch)
    path = walk(truth, w.route, robot, frames, np.random.default_rng([seed, _WALK]), drift)
    off = truth.hazard_at(path.true_foot_xyz[:, :2]) != Hazard.NONE
    if off.any():
        raise RuntimeError(f"{int(off.sum())} footholds off traversable ground "
                           f"({world} world {wseed})")

    meta = {"source": "anomalynav simulator", "world": world, "world_seed": wseed,
            "condition": condition, "seed": int(seed),
            "robot": {**robot.as_dict(), "drift": drift},
            "simulator": {"version": __version__, "noise": bool(noise),
                          "sun_direction": cond.sun_direction(w.sun_azimuth).tolist(),
                          "duration_s": path.duration}}
    with SortieWriter(out, K=cam.K, width=cam.width, height=cam.height,
                      camera=cam.as_dict(), meta=meta) as writer:
        for i in tqdm(range(frames), desc=f"{world}/{condition}", disable=not progress,
                      unit="frame"):
            rng = np.random.default_rng([seed, _FRAME, cond_id, i])
            frame = render(w, truth, cam, path.true_T_world_camera[i], cond, rng,
                           time=float(path.frame_stamps[i]), noise=noise)
            writer.add_frame(path.frame_stamps[i], frame.rgb, frame.depth,
                             path.T_world_camera[i], label=frame.label, hazard=frame.hazard)
        writer.set_footholds(path.foot_stamps, path.feet, path.foot_xyz)
        writer.set_world(truth)
    return out
