"""Test bags: ROS1, ROS2 and MCAP logs written from a simulated sortie with the rosbags
writers, and the ingest configuration that reads them back (shared by the ROS and bad-input
tests)."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from anomalynav import camera
from anomalynav.data.sortie import Sortie
from anomalynav.ros import messages
from anomalynav.ros.bag import BagWriter
from anomalynav.ros.messages import Transform

NS = 1_000_000_000
CAM = "camera_color_optical_frame"
FEET = ("LF", "RF", "LH", "RH")
GAP_FRAME = 3
# The camera link on the body: 0.3 m ahead, 0.2 m up, pitched 15 deg down (REP 103).
T_BASE_LINK = np.eye(4)
T_BASE_LINK[:3, :3] = Rotation.from_euler("y", 15, degrees=True).as_matrix()
T_BASE_LINK[:3, 3] = (0.3, 0.0, 0.2)
T_LINK_OPTICAL = np.eye(4)
T_LINK_OPTICAL[:3, :3] = camera.R_LINK_OPTICAL
T_BASE_CAM = T_BASE_LINK @ T_LINK_OPTICAL


@dataclass(frozen=True)
class Spec:
    """How to write a test bag."""

    fmt: str = "ros2"
    colour: str = "rgb8"  # rgb8 | bgr8_padded | png | an unknown encoding name
    depth: str = "16UC1"  # 16UC1 | 32FC1 | compressedDepth
    poses: str = "tf"  # tf | odom
    feet: str = "points"  # points | bool | wrench
    gap_frame: int | None = GAP_FRAME
    unpaired: bool = True
    depth_offset_ns: int = 1_000_000  # depth stamp = colour stamp + 1 ms
    foot_radius: float = 0.0
    epoch_ns: int = 0  # added to every stamp: epoch-scale stamps must survive exactly
    standing: bool = False  # contacts: each foot is down at the first contact sample
    #: CameraInfo of a distorting lens: "rectified" (the raw K and D, P = the sortie's K:
    #: the images are image_rect), "no_projection" (the same with P all zero) or None.
    lens: str | None = None
    depth_frame: str = CAM  # the depth messages' frame id (another: depth not registered)
    backstep_s: float = 0.0  # > 0: a last colour image stamped this far behind the others
    chatter: bool = False  # contacts flicker for 2 ms at every touchdown and lift-off


def stamp_ns(s: float) -> int:
    return round(float(s) * NS)


def transform(parent: str, child: str, stamp: int, T: np.ndarray) -> Transform:
    return Transform(parent, child, stamp, T[:3, 3].copy(),
                     Rotation.from_matrix(T[:3, :3]).as_quat())


def _body_pose(T_wc: np.ndarray, tau: float) -> np.ndarray:
    """T_odom_base at tau seconds from a frame: constant velocity (odom frame) and constant
    yaw rate (body frame), so linear + slerp interpolation recovers the frame's pose."""
    T = T_wc @ camera.invert(T_BASE_CAM)
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, 0.5 * tau]).as_matrix()
    out[:3, 3] = T[:3, 3] + np.array([0.6, 0.1, 0.02]) * tau
    return out


def _padded_bgr8(ts: object, stamp: int, rgb: np.ndarray) -> object:
    h, w, _ = rgb.shape
    step = w * 3 + 8
    buf = np.full((h, step), 0xAB, np.uint8)
    buf[:, : w * 3] = rgb[..., ::-1].reshape(h, w * 3)
    return ts.types[messages.IMAGE](header=messages.header(ts, stamp, CAM), height=h, width=w,
                                  encoding="bgr8", is_bigendian=0, step=step,
                                  data=buf.reshape(-1))


def _colour_msg(ts: object, spec: Spec, stamp: int, rgb: np.ndarray) -> object:
    if spec.colour == "rgb8":
        return messages.image_msg(ts, stamp, CAM, rgb, "rgb8")
    if spec.colour == "bgr8_padded":
        return _padded_bgr8(ts, stamp, rgb)
    if spec.colour == "png":
        return messages.compressed_image_msg(ts, stamp, CAM, rgb, fmt="png")
    msg = messages.image_msg(ts, stamp, CAM, rgb, "rgb8")
    msg.encoding = spec.colour
    return msg


def _depth_msg(ts: object, spec: Spec, stamp: int, mm: np.ndarray) -> object:
    if spec.depth == "16UC1":
        return messages.image_msg(ts, stamp, spec.depth_frame, mm, "16UC1")
    if spec.depth == "32FC1":
        m = (mm.astype(np.float64) / 1000).astype(np.float32)
        invalid = np.flatnonzero(mm.reshape(-1) == 0)
        m.reshape(-1)[invalid[::2]] = np.nan
        m.reshape(-1)[invalid[1::2]] = np.inf
        return messages.image_msg(ts, stamp, CAM, m, "32FC1")
    # compressed_depth_image_transport: 12-byte ConfigHeader then a 16-bit PNG
    ok, png = cv2.imencode(".png", mm)
    assert ok
    data = np.frombuffer(struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes(), np.uint8)
    return ts.types[messages.COMPRESSED_IMAGE](header=messages.header(ts, stamp, CAM),
                                             format="16UC1; compressedDepth png", data=data)


def _camera_info(ts: object, spec: Spec, stamp: int, sortie: Sortie) -> object:
    if spec.lens is None:
        return messages.camera_info_msg(ts, stamp, CAM, sortie.K, sortie.width, sortie.height)
    raw = sortie.K + np.array([[30.0, 0, 6.0], [0, 28.0, -4.0], [0, 0, 0]])
    P = (np.hstack([sortie.K, np.zeros((3, 1))]) if spec.lens == "rectified"
         else np.zeros((3, 4)))
    return messages.camera_info_msg(ts, stamp, CAM, raw, sortie.width, sortie.height,
                                    D=np.array([-0.3, 0.1, 0.001, -0.002, 0.0]), P=P)


def write_bag(path: Path, sortie: Sortie, spec: Spec) -> Path:
    """A bag of the sortie: images, depth, CameraInfo, TF (or odometry) and footholds."""
    with BagWriter(path, spec.fmt) as bag:
        ts = bag.ts
        t0 = stamp_ns(sortie.stamps[0]) + spec.epoch_ns
        static = [transform("base_link", "camera_link", t0, T_BASE_LINK),
                  transform("camera_link", CAM, t0, T_LINK_OPTICAL)]
        bag.write("/tf_static", 0, messages.tf_msg(ts, static))
        for i in range(len(sortie)):
            f = sortie.frame(i)
            stamp = stamp_ns(f.stamp) + spec.epoch_ns
            mm = np.rint(f.depth.astype(np.float64) * 1000).astype(np.uint16)
            bag.write("/camera/color/camera_info", stamp, _camera_info(ts, spec, stamp, sortie))
            bag.write("/camera/color/image_raw", stamp, _colour_msg(ts, spec, stamp, f.rgb))
            ds = stamp + spec.depth_offset_ns
            bag.write("/camera/depth/image_raw", ds, _depth_msg(ts, spec, ds, mm))
            taus = (-0.3, 0.3) if i == spec.gap_frame else (-0.007, 0.013)
            for tau in taus:
                s = stamp + stamp_ns(tau)
                T = _body_pose(f.T_world_camera, tau)
                if spec.poses == "tf":
                    bag.write("/tf", s, messages.tf_msg(ts, [transform("odom", "base_link", s, T)]))
                else:
                    odom = transform("odom", "base_link", s, T)
                    bag.write("/odom", s, messages.odometry_msg(ts, odom))
            if spec.unpaired and i == 0:  # a colour without depth, a depth without colour
                s = stamp + NS // 2
                bag.write("/camera/color/image_raw", s, _colour_msg(ts, spec, s, f.rgb))
            if spec.unpaired and i == 1:
                s = stamp + NS // 2
                bag.write("/camera/depth/image_raw", s, _depth_msg(ts, spec, s, mm))
        if spec.backstep_s:
            s = stamp + NS // 100
            back = stamp - stamp_ns(spec.backstep_s)
            bag.write("/camera/color/image_raw", s, _colour_msg(ts, spec, back, f.rgb))
        _write_feet(bag, sortie, spec)
    return path


def _write_contact(bag: BagWriter, spec: Spec, foot: str, stamp: int, down: bool,
                   edge: bool = True) -> None:
    """One contact sample of ``foot``: Bool, or a WrenchStamped of 121 N (down) or 0 N;
    at an ``edge`` (touchdown, lift-off) with ``chatter`` followed by the opposite at
    +1 ms and the same again at +2 ms."""
    topic = f"/contact/{foot}"
    flicker = ([(0, down), (1, not down), (2, down)] if spec.chatter and edge
               else [(0, down)])
    for dt_ms, state in flicker:
        t = stamp + dt_ms * 1_000_000
        if spec.feet == "bool":
            bag.write(topic, t, messages.bool_msg(bag.ts, state))
        else:
            force = np.array([5.0, 0.0, 120.0]) if state else np.zeros(3)
            bag.write(topic, t, messages.wrench_stamped_msg(bag.ts, t, foot, force))


def _write_feet(bag: BagWriter, sortie: Sortie, spec: Spec) -> None:
    """Footholds as PointStamped, or foot frames in TF plus contact samples: the foot is
    lifted (or, ``standing``, down with its frame in TF, then lifted) before each foot's
    first touchdown, and lifts half-way to its next."""
    ts, fh = bag.ts, sortie.footholds
    for foot in FEET:
        sel = np.flatnonzero(fh.foot == foot)
        stamps = [stamp_ns(s) + spec.epoch_ns for s in fh.stamp[sel]]
        for k, (s, p) in enumerate(zip(stamps, fh.xyz[sel], strict=True)):
            if spec.feet == "points":
                bag.write(f"/footholds/{foot}", s,
                          messages.point_stamped_msg(ts, s, "odom", p))
                continue
            T = np.eye(4)
            T[:3, 3] = p + np.array([0.0, 0.0, spec.foot_radius])
            if k == 0 and spec.standing:
                start = s - NS // 10
                foot_tf = transform("odom", f"{foot}_FOOT", start, T)
                bag.write("/tf", start, messages.tf_msg(ts, [foot_tf]))
                _write_contact(bag, spec, foot, start, True)
            if k == 0:
                _write_contact(bag, spec, foot, s - NS // 20, False, edge=False)
            bag.write("/tf", s, messages.tf_msg(ts, [transform("odom", f"{foot}_FOOT", s, T)]))
            _write_contact(bag, spec, foot, s, True)
            lift = (s + stamps[k + 1]) // 2 if k + 1 < len(stamps) else s + NS // 10
            _write_contact(bag, spec, foot, lift, False)


def write_config(path: Path, spec: Spec, **overrides: object) -> Path:
    cfg: dict[str, object] = {
        "colour": {"topic": "/camera/color/image_raw"},
        "depth": {"topic": "/camera/depth/image_raw"},
        "camera_info": {"topic": "/camera/color/camera_info"},
        "odom_frame": "odom", "camera_frame": CAM, "pair_tolerance": 0.005,
        "robot": {"name": "test"},
    }
    if spec.poses == "tf":
        cfg["poses"] = {"source": "tf", "max_gap": 0.1}
    else:
        cfg["poses"] = {"source": "topic", "topic": "/odom", "max_gap": 0.1,
                        "extrinsic": {"translation": [0.3, 0.0, 0.2], "rpy_deg": [0, 15, 0],
                                      "optical": True}}
    if spec.feet == "points":
        cfg["footholds"] = {"source": "points",
                            "topics": {f: f"/footholds/{f}" for f in FEET}}
    else:
        cfg["footholds"] = {"source": "contacts", "frames": {f: f"{f}_FOOT" for f in FEET},
                            "contacts": {f: f"/contact/{f}" for f in FEET},
                            "foot_radius": spec.foot_radius}
        if spec.feet == "wrench":
            cfg["footholds"]["force_threshold"] = 50.0  # type: ignore[index]
    cfg.update(overrides)
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path
