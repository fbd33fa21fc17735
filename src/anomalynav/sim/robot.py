"""A quadruped walking the world's route with a trot, and the camera on its mount.

The body follows the route at constant speed, its height, pitch and roll set by the terrain
under its four feet. Feet touch down in diagonal pairs (LF+RH, then RF+LH) every half gait
period, each placed under its hip's mid-stance position (a Raibert-like rule), at the height
of the ground there. The camera is mounted at the front of the body, looking forward and
pitched down. Optional drift corrupts the poses (camera and footholds alike) as visual
odometry would: the error grows with the distance walked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from anomalynav.camera import R_LINK_OPTICAL
from anomalynav.data.sortie import WorldTruth

FEET = ("LF", "RF", "LH", "RH")
#: Nominal foot positions under the hips in the body frame (x forward, y left), metres.
HIPS = np.array([(0.34, 0.22), (0.34, -0.22), (-0.34, 0.22), (-0.34, -0.22)])
TROT_PAIRS = ((0, 3), (1, 2))  # LF+RH, RF+LH


@dataclass(frozen=True)
class Robot:
    """Quadruped and camera mount (ANYmal-like sizes).

    Attributes:
        speed: m/s along the route; gait_period: s per trot cycle; duty: stance share.
        body_height: m of the body frame above the mean ground under the feet.
        mount: (x, y, z) m of the camera in the body frame; pitch_deg: camera pitch down.
    """

    speed: float = 0.6
    gait_period: float = 0.7
    duty: float = 0.6
    body_height: float = 0.48
    mount: tuple[float, float, float] = (0.38, 0.0, 0.15)
    pitch_deg: float = 20.0

    def as_dict(self) -> dict[str, object]:
        """JSON-ready description (sortie.json "robot")."""
        return {"name": "quadruped (ANYmal-like)", "gait": "trot", "speed_m_s": self.speed,
                "gait_period_s": self.gait_period, "duty_factor": self.duty,
                "body_height_m": self.body_height, "feet": list(FEET),
                "hips_m": HIPS.tolist(), "camera_mount_m": list(self.mount),
                "camera_pitch_deg": self.pitch_deg}


@dataclass(frozen=True, eq=False)
class Walk:
    """The result of walking a route.

    Attributes:
        duration: s. frame_stamps: (N,) s. T_world_camera: (N, 4, 4) float64 camera poses
        as the (drifting) odometry reports them; true_T_world_camera: the same without drift.
        foot_stamps: (M,) s of touchdown; feet: (M,) names; foot_xyz: (M, 3) world metres.
        true_foot_xyz: (M, 3) footholds without drift (equal to foot_xyz when drift is 0).
    """

    duration: float
    frame_stamps: np.ndarray
    T_world_camera: np.ndarray
    true_T_world_camera: np.ndarray
    foot_stamps: np.ndarray
    feet: np.ndarray
    foot_xyz: np.ndarray
    true_foot_xyz: np.ndarray


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


class _Track:
    """Planar body track along a dense route: position and heading at arclength s."""

    def __init__(self, route: np.ndarray, lateral: np.ndarray) -> None:
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        tangent = np.gradient(route, s, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        xy = route + lateral[:, None] * normal
        step = float(np.median(seg))
        heading = np.unwrap(np.arctan2(*np.gradient(xy, axis=0)[:, ::-1].T))
        self.heading = gaussian_filter1d(heading, 0.3 / step, mode="nearest")
        self.s = s
        self.xy = xy
        self.length = float(s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) positions and (K,) headings (rad) at arclengths s (clamped)."""
        s = np.clip(s, 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])],
                      axis=1)
        return xy, np.interp(s, self.s, self.heading)


def _odometry_error(track: _Track, amount: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Error of a drifting odometry along the track, as a world transform per arclength.

    Integrates the true body-frame increments with a scale error, a sideways bias and a yaw
    bias plus random walk, all proportional to ``amount`` (about the share of the distance
    walked that becomes position error). Returns (K,) arclengths, (K,) yaw errors (rad) and
    (K, 3) translations such that p_est = Rz(yaw_err) p_true + t.
    """
    s, xy, yaw = track.s, track.xy, track.heading
    if amount <= 0.0:
        return s, np.zeros(len(s)), np.zeros((len(s), 3))
    ds = np.diff(s)
    dp = np.diff(xy, axis=0)
    c, sn = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    fwd = (c * dp[:, 0] + sn * dp[:, 1]) * (1.0 + amount * rng.normal())
    left = -sn * dp[:, 0] + c * dp[:, 1] + amount * 0.5 * rng.normal() * ds
    dyaw = (np.diff(yaw) + amount * rng.normal(0.0, 0.02) * ds
            + amount * 0.02 * rng.standard_normal(len(ds)) * np.sqrt(ds))
    yaw_est = yaw[0] + np.concatenate([[0.0], np.cumsum(dyaw)])
    ce, se = np.cos(yaw_est[:-1]), np.sin(yaw_est[:-1])
    steps = np.stack([ce * fwd - se * left, se * fwd + ce * left], axis=1)
    est = xy[0] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    err = yaw_est - yaw
    ce, se = np.cos(err), np.sin(err)
    rotated = np.stack([ce * xy[:, 0] - se * xy[:, 1], se * xy[:, 0] + ce * xy[:, 1]], axis=1)
    z = amount * 0.2 * rng.normal() * s
    return s, err, np.column_stack([est - rotated, z])


def _body_at(track: _Track, robot: Robot, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) body positions (world m) and (K,) headings (rad) at times t (s)."""
    return track.at(np.asarray(t, dtype=np.float64) * robot.speed)


def _touchdowns(track: _Track, robot: Robot, duration: float
                ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Trot touchdowns: diagonal pairs every half period, each under its hip at mid-stance.

    Returns (M,) stamps (s), M foot names and (M, 2) float64 world xy (m).
    """
    period = robot.gait_period
    stamps, feet, xyz = [], [], []
    n_cycles = int(np.ceil(duration / period)) + 1
    for k in range(n_cycles):
        for half, pair in enumerate(TROT_PAIRS):
            t_td = (k + 0.5 * half) * period
            if t_td > duration:
                continue
            xy, yaw = _body_at(track, robot,
                               np.array([min(t_td + robot.duty * period / 2, duration)]))
            for f in pair:
                c, s = np.cos(yaw[0]), np.sin(yaw[0])
                p = xy[0] + np.array([c * HIPS[f, 0] - s * HIPS[f, 1],
                                      s * HIPS[f, 0] + c * HIPS[f, 1]])
                stamps.append(t_td)
                feet.append(FEET[f])
                xyz.append((p[0], p[1]))
    return np.array(stamps), feet, np.array(xyz)


def camera_pose(truth: WorldTruth, robot: Robot, xy: np.ndarray, yaw: float, t: float,
                phase: float) -> np.ndarray:
    """(4, 4) float64 true optical-frame camera pose of the body at world ``xy`` (2,) m,
    heading ``yaw`` (rad), time ``t`` (s).

    The body rests on the ground under its four hips (pitch and roll from their heights) and
    sways with the gait, whose phase (rad) is ``phase``.
    """
    mount = np.eye(4)
    mount[:3, :3] = _rot_y(np.radians(robot.pitch_deg)) @ R_LINK_OPTICAL
    mount[:3, 3] = robot.mount
    c, s = np.cos(yaw), np.sin(yaw)
    feet_xy = np.asarray(xy, dtype=np.float64) + HIPS @ np.array([[c, s], [-s, c]])
    fh = truth.height_at(feet_xy)
    pitch = np.arctan2((fh[2] + fh[3]) - (fh[0] + fh[1]), 2 * (HIPS[0, 0] - HIPS[2, 0]))
    roll = np.arctan2((fh[0] + fh[2]) - (fh[1] + fh[3]), 2 * (HIPS[0, 1] - HIPS[1, 1]))
    gait = 2 * np.pi * t / robot.gait_period + phase
    T_wb = np.eye(4)
    T_wb[:3, :3] = (_rot_z(yaw) @ _rot_y(pitch + np.radians(0.6) * np.sin(2 * gait))
                    @ _rot_x(roll + np.radians(1.2) * np.sin(gait)))
    T_wb[:3, 3] = (xy[0], xy[1], fh.mean() + robot.body_height + 0.012 * np.cos(2 * gait))
    return T_wb @ mount


def _camera_poses(truth: WorldTruth, track: _Track, robot: Robot, frame_stamps: np.ndarray,
                  phase: float) -> np.ndarray:
    """(N, 4, 4) float64 true camera poses at (N,) frame times (s) along the track."""
    xy, yaw = _body_at(track, robot, frame_stamps)
    return np.stack([camera_pose(truth, robot, xy[n], float(yaw[n]), float(frame_stamps[n]),
                                 phase) for n in range(len(frame_stamps))])


class _Drift:
    """A drifting odometry's error as a function of time: yaw (rad) and translation (m)."""

    def __init__(self, track: _Track, robot: Robot, amount: float,
                 rng: np.random.Generator) -> None:
        self.s, self.yaw, self.t = _odometry_error(track, amount, rng)
        self.speed = robot.speed
        self.length = track.length

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K,) yaw errors and (K, 3) translation errors at (K,) times t (s)."""
        s_t = np.clip(t * self.speed, 0.0, self.length)
        return (np.interp(s_t, self.s, self.yaw),
                np.stack([np.interp(s_t, self.s, self.t[:, k]) for k in range(3)], axis=1))

    def poses(self, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N, 4, 4) poses as the odometry reports the true (N, 4, 4) ``poses`` at stamps."""
        e_yaw, e_t = self.at(stamps)
        out = np.empty_like(poses)
        for n in range(len(poses)):
            D = np.eye(4)
            D[:3, :3] = _rot_z(e_yaw[n])
            D[:3, 3] = e_t[n]
            out[n] = D @ poses[n]
        return out

    def points(self, stamps: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """(M, 3) world points as the odometry reports the true (M, 3) ``xyz`` at stamps."""
        e_yaw, e_t = self.at(stamps)
        ce, se = np.cos(e_yaw), np.sin(e_yaw)
        out = xyz.copy()
        out[:, 0] = ce * xyz[:, 0] - se * xyz[:, 1] + e_t[:, 0]
        out[:, 1] = se * xyz[:, 0] + ce * xyz[:, 1] + e_t[:, 1]
        out[:, 2] = xyz[:, 2] + e_t[:, 2]
        return out


def walk(truth: WorldTruth, route: np.ndarray, robot: Robot, frames: int,
         rng: np.random.Generator, drift: float = 0.0) -> Walk:
    """Walk the route once: N evenly timed camera poses and all touchdowns.

    The sortie's rng sets a small lateral offset from the route (<= 0.15 m) and the gait
    phase; the route itself belongs to the world. With ``drift`` > 0 the same odometry error
    moves the reported camera poses and footholds.
    """
    n_route = len(route)
    lat_amp, lat_wave, lat_phase = rng.uniform(0, 0.15), rng.uniform(6, 14), rng.uniform(0, 6.3)
    s_route = np.arange(n_route) * np.linalg.norm(route[1] - route[0])
    track = _Track(route, lat_amp * np.sin(2 * np.pi * s_route / lat_wave + lat_phase))
    duration = track.length / robot.speed
    foot_stamps, feet, foot_xy = _touchdowns(track, robot, duration)
    foot_true = np.column_stack([foot_xy, truth.height_at(foot_xy)])
    frame_stamps = (np.arange(frames) + 0.5) * duration / max(frames, 1)
    true_poses = _camera_poses(truth, track, robot, frame_stamps, rng.uniform(0, 2 * np.pi))
    poses, foot_est = true_poses.copy(), foot_true.copy()
    if drift > 0.0:
        odometry = _Drift(track, robot, drift, rng)
        poses = odometry.poses(frame_stamps, true_poses)
        foot_est = odometry.points(foot_stamps, foot_true)
    return Walk(duration=duration, frame_stamps=frame_stamps, T_world_camera=poses,
                true_T_world_camera=true_poses, foot_stamps=foot_stamps, feet=np.array(feet),
                foot_xyz=foot_est, true_foot_xyz=foot_true)
