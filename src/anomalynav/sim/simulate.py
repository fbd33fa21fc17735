"""``simulate_sortie``: a robot walks a simulated world and records a sortie folder."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from anomalynav import __version__
from anomalynav.atomic import check_replaceable
from anomalynav.data.sortie import FORMAT_NAME as SORTIE_FORMAT
from anomalynav.data.sortie import Hazard, SortieWriter
from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json_object
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.render import render
from anomalynav.sim.robot import Robot, walk
from anomalynav.sim.sensor import D435, ZR300, CameraModel
from anomalynav.sim.world import build_world

WORLDS: dict[str, CameraModel] = {"base": ZR300, "site": D435, "valsite": D435}
#: Worlds walked in one fixed layout by default (world seed 0); the others vary with the seed.
FIXED_SITES = ("site", "valsite")
#: sortie.json's ``source`` of a simulated sortie (the only kind ``simulate`` replaces).
SIMULATOR_SOURCE = "anomalynav simulator"
#: Stream ids that keep each use of randomness independent of the others.
_PITCH, _WALK, _FRAME = 1, 2, 3


@dataclass(frozen=True)
class SimSettings:
    """What to simulate, checked once on construction (``InputError`` names the bad value).

    Attributes:
        world: ``base`` (park/forest/farm, ZR300-like 640x480 camera), ``site`` (search-
            and-rescue ground with every hazard class, D435-like 848x480 camera) or
            ``valsite`` (a harder rescue ground on ground materials the other worlds never
            use, D435-like camera; for validation sets, ``anomalynav.sim.validation``).
        condition: sun, twilight, rain, wet or fire; or a schedule of them separated by
            commas (``sun,twilight,rain``): the walk is split into equal spans of time,
            one per condition in order, so the light or the weather changes mid-walk
            (``anomalynav online`` is measured on such sorties). Puddles of a wet condition
            are water (a hazard) in the whole sortie's world truth and the robot never
            steps into them; only the frames of a wet span show them filled.
        frames: number of frames (1..100000), evenly timed over one walk of the route.
        seed: sortie seed (>= 0): camera pitch, gait phase, small path offset, all noise.
        resolution: (W, H) pixels, 16..4096 each; default per world. Intrinsics scale with it.
        pitch_deg: camera pitch down (deg, -30..80); default drawn from the seed in [12, 28].
        world_seed: the world (layout and route); default: 0 for ``site`` and ``valsite``
            (one site walked in every condition), ``seed`` for ``base`` (a new place per
            sortie).
        drift: odometry drift, 0..0.5 (about the share of the distance walked that becomes
            pose error); it moves the recorded poses and footholds alike.
        noise: False for exact depth (range limits only) and noise-free colour.
        mount: (x, y, z) metres of the camera in the body frame (x forward, z up); default
            the robot's (0.38, 0, 0.15), i.e. about 0.63 m above the ground.
    """

    world: str = "site"
    condition: str = "sun"
    frames: int = 100
    seed: int = 0
    resolution: tuple[int, int] | None = None
    pitch_deg: float | None = None
    world_seed: int | None = None
    drift: float = 0.0
    noise: bool = True
    mount: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.world not in WORLDS:
            raise InputError(f"unknown world {self.world!r}; choose one of {', '.join(WORLDS)}")
        for name in self.schedule:
            if name not in CONDITIONS:
                raise InputError(f"unknown condition {name!r}; choose one of "
                                 f"{', '.join(CONDITIONS)} (or a comma-separated schedule)")
        if isinstance(self.frames, int) and self.frames < len(self.schedule):
            raise InputError(f"a schedule of {len(self.schedule)} conditions needs at least "
                             f"as many frames, got {self.frames}")
        if not isinstance(self.frames, int | np.integer) or not 1 <= self.frames <= 100_000:
            raise InputError(f"frames must be an integer from 1 to 100000, got {self.frames!r}")
        for name, value in (("seed", self.seed), ("world seed", self.world_seed)):
            if value is not None and (not isinstance(value, int | np.integer) or value < 0):
                raise InputError(f"{name} must be a non-negative integer, got {value!r}")
        res = self.resolution
        if res is not None and not (len(res) == 2 and all(
                isinstance(v, int | np.integer) and 16 <= v <= 4096 for v in res)):
            raise InputError(f"resolution must be WxH with 16..4096 pixels each, got {res!r}")
        pitch = self.pitch_deg
        if pitch is not None and not (math.isfinite(pitch) and -30 <= pitch <= 80):
            raise InputError(f"pitch must be between -30 and 80 degrees, got {pitch!r}")
        if not (math.isfinite(self.drift) and 0 <= self.drift <= 0.5):
            raise InputError(f"drift must be between 0 and 0.5, got {self.drift!r}")
        mount = self.mount
        if mount is not None and not (
                isinstance(mount, tuple | list) and len(mount) == 3
                and all(isinstance(v, int | float) and math.isfinite(v) for v in mount)
                and abs(mount[0]) <= 1 and abs(mount[1]) <= 1 and -0.3 <= mount[2] <= 1):
            raise InputError(f"mount must be (x, y, z) metres with |x|, |y| <= 1 and z in "
                             f"-0.3..1, got {mount!r}")

    @property
    def schedule(self) -> tuple[str, ...]:
        """The conditions in walking order (one, unless ``condition`` is a schedule)."""
        return tuple(part.strip() for part in str(self.condition).split(","))

    def condition_at(self, i: int) -> str:
        """The condition of frame ``i``: its span of the schedule, equal spans in time."""
        n = len(self.schedule)
        return self.schedule[min(i * n // self.frames, n - 1)]

    @property
    def world_seed_used(self) -> int:
        """The world seed walked: ``world_seed``, else 0 for ``site`` and ``valsite`` and
        ``seed`` for ``base``."""
        if self.world_seed is not None:
            return int(self.world_seed)
        return int(0 if self.world in FIXED_SITES else self.seed)

    @property
    def camera(self) -> CameraModel:
        """The world's camera at ``resolution`` (its native size when None)."""
        cam = WORLDS[self.world]
        if self.resolution is None:
            return cam
        return cam.resized(int(self.resolution[0]), int(self.resolution[1]))


def _spans(settings: SimSettings) -> list[dict[str, object]]:
    """The schedule as sortie.json records it: each condition's first and last frame."""
    names = [settings.condition_at(i) for i in range(settings.frames)]
    spans: list[dict[str, object]] = []
    for i, name in enumerate(names):
        if not spans or names[i - 1] != name:
            spans.append({"condition": name, "first_frame": i, "last_frame": i})
        spans[-1]["last_frame"] = i
    return spans


def _check_simulated(out: Path) -> None:
    """Refuse to replace a sortie that was not simulated: a robot's log ingested there
    (``source`` other than the simulator's) may be all its owner has."""
    marker = out / "sortie.json"
    if marker.is_file():
        source = read_json_object(marker, what="sortie.json").get("source")
        if source != SIMULATOR_SOURCE:
            raise InputError(f"holds a sortie from {source!r}, not a simulated one; "
                             "refusing to replace it", out)


def simulate_sortie(out: Path, settings: SimSettings, *, progress: bool = True) -> Path:
    """Simulate one sortie and write it to ``out`` (atomically; replaces an old sortie).

    ``progress`` shows a progress bar. Returns ``out``; raises InputError for an ``out``
    that is not a sortie (bad settings are refused when ``SimSettings`` is built).
    """
    out = Path(out)
    check_replaceable(out, "sortie.json", SORTIE_FORMAT, "a sortie")
    _check_simulated(out)
    world, frames, seed = settings.world, settings.frames, settings.seed
    wseed = settings.world_seed_used
    w = build_world(world, wseed)
    wet = {name: CONDITIONS[name].puddles for name in settings.schedule}
    truths = {flag: w.truth_for(flag) for flag in set(wet.values())}
    truth = truths[max(truths)]  # puddles are hazards if any span fills them
    cam = settings.camera

    pitch_rng = np.random.default_rng([seed, _PITCH])
    pitch = (float(settings.pitch_deg) if settings.pitch_deg is not None
             else float(pitch_rng.uniform(12, 28)))
    mount = {} if settings.mount is None else {"mount": tuple(map(float, settings.mount))}
    robot = Robot(speed=float(pitch_rng.uniform(0.55, 0.65)),
                  gait_period=float(pitch_rng.uniform(0.65, 0.75)), pitch_deg=pitch, **mount)
    path = walk(truth, w.route, robot, frames, np.random.default_rng([seed, _WALK]),
                settings.drift)
    off = truth.hazard_at(path.true_foot_xyz[:, :2]) != Hazard.NONE
    if off.any():
        raise RuntimeError(f"{int(off.sum())} footholds off traversable ground "
                           f"({world} world {wseed})")

    spans = _spans(settings)
    meta = {"source": SIMULATOR_SOURCE, "world": world, "world_seed": wseed,
            "condition": ",".join(settings.schedule), "seed": int(seed),
            **({"conditions": spans} if len(spans) > 1 else {}),
            "robot": {**robot.as_dict(), "drift": settings.drift},
            "simulator": {"version": __version__, "noise": bool(settings.noise),
                          "sun_direction": CONDITIONS[settings.schedule[0]].sun_direction(
                              w.sun_azimuth).tolist(),
                          "duration_s": path.duration}}
    with SortieWriter(out, K=cam.K, width=cam.width, height=cam.height,
                      camera=cam.as_dict(), meta=meta) as writer:
        for i in tqdm(range(frames), desc=f"{world}/{settings.condition}",
                      disable=not progress, unit="frame"):
            name = settings.condition_at(i)
            cond_id = list(CONDITIONS).index(name)
            rng = np.random.default_rng([seed, _FRAME, cond_id, i])
            frame = render(w, truths[wet[name]], cam, path.true_T_world_camera[i],
                           CONDITIONS[name], rng, time=float(path.frame_stamps[i]),
                           noise=settings.noise)
            writer.add_frame(path.frame_stamps[i], frame.rgb, frame.depth,
                             path.T_world_camera[i], label=frame.label, hazard=frame.hazard)
        writer.set_footholds(path.foot_stamps, path.feet, path.foot_xyz)
        writer.set_world(truth)
    return out
