"""Robot logs to sorties: read a ROS1 / ROS2 / MCAP bag and write a sortie folder.

``ingest_bag(bag, config, out)`` reads the topics that a YAML file names (``docs/ros.md``,
``examples/topics_*.yaml``): colour and aligned depth images, CameraInfo, the camera pose
(from /tf + /tf_static, or from an Odometry / PoseStamped topic plus a fixed extrinsic) and
the footholds (PointStamped topics, or foot frames in TF plus contact topics). It pairs
colour and depth by header stamp, looks up ``T_odom_camera`` at each colour stamp
(interpolated: linear translation, slerp rotation), and writes the sortie with
``SortieWriter``. Message decoding is ``anomalynav.ros.messages``'s and bag reading
``anomalynav.ros.bag``'s; this module sees arrays.

Two passes over the bag: the first reads stamps, poses, calibration and footholds (images
are deserialised, which is a zero-copy view, but not decoded); the second decodes and
writes only the frames kept, with PNG writing on a background thread.
"""

from __future__ import annotations

import array
import json
import math
import queue
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from anomalynav import camera
from anomalynav.atomic import check_replaceable
from anomalynav.cores import current_threads
from anomalynav.data.sortie import FORMAT_NAME as SORTIE_FORMAT
from anomalynav.data.sortie import SortieWriter, camera_matrix
from anomalynav.errors import InputError
from anomalynav.ros import messages
from anomalynav.ros.bag import BagReader

NS = 1_000_000_000
#: Upper bounds of the topics YAML's numbers, far beyond any real setting: a depth unit
#: of 10 cm, a range of 1 km, an hour between paired stamps or pose samples, a mega-newton.
MAX_DEPTH_UNIT_M = 0.1
MAX_RANGE_M = 1000.0
MAX_SECONDS = 3600.0
MAX_FORCE_N = 1e6
#: Largest topics YAML read (bytes); a real one is a few kilobytes.
MAX_CONFIG_BYTES = 256 * 1024
#: Deepest nesting of mappings and lists in a topics YAML (the file itself needs 3).
MAX_CONFIG_DEPTH = 32
#: Most values a topics YAML may hold with its aliases expanded (an alias bomb holds 10^9).
MAX_CONFIG_VALUES = 100_000

# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PoseConfig:
    """Where camera poses come from.

    Attributes:
        source: ``"tf"`` (chain odom_frame -> camera_frame in /tf + /tf_static) or ``"topic"``
            (an Odometry / PoseStamped / PoseWithCovarianceStamped / TransformStamped topic
            giving T_odom_body, times ``extrinsic``).
        topic: the pose topic (source ``topic``).
        extrinsic: (4, 4) T_body_camera (camera optical frame in the pose's body frame), or
            None to look it up in TF (body = the Odometry's child_frame_id).
        max_gap: seconds; a stamp whose bracketing samples are further apart is a TF gap.
    """

    source: str = "tf"
    topic: str | None = None
    extrinsic: np.ndarray | None = None
    max_gap: float = 0.1


@dataclass(frozen=True)
class FootholdConfig:
    """Where footholds come from.

    Attributes:
        source: ``"points"`` (one geometry_msgs/PointStamped per touchdown, one topic per
            foot), ``"contacts"`` (foot frames in TF, contact topics per foot) or ``"none"``.
        topics: foot name -> PointStamped topic (source ``points``).
        frames: foot name -> TF frame of the foot (source ``contacts``).
        contacts: foot name -> contact topic: std_msgs/Bool, or std_msgs/Float32 / Float64 /
            geometry_msgs/WrenchStamped compared with ``force_threshold``.
        force_threshold: newtons; a force above it is contact.
        foot_radius: metres; the contact point is this far below the foot frame (world z).
    """

    source: str = "none"
    topics: dict[str, str] = field(default_factory=dict)
    frames: dict[str, str] = field(default_factory=dict)
    contacts: dict[str, str] = field(default_factory=dict)
    force_threshold: float | None = None
    foot_radius: float = 0.0


@dataclass(frozen=True)
class IngestConfig:
    """A parsed topics YAML (``load_config``); see ``docs/ros.md`` for the file."""

    colour_topic: str
    depth_topic: str
    camera_info_topic: str
    odom_frame: str
    camera_frame: str | None = None
    depth_scale: float = 0.001
    depth_max_range: float | None = None
    pair_tolerance: float = 0.005
    tf_topics: tuple[str, ...] = ("/tf",)
    tf_static_topics: tuple[str, ...] = ("/tf_static",)
    poses: PoseConfig = field(default_factory=PoseConfig)
    footholds: FootholdConfig = field(default_factory=FootholdConfig)
    robot: dict[str, Any] = field(default_factory=dict)


_TOP_KEYS = {"colour", "color", "depth", "camera_info", "odom_frame", "camera_frame",
             "pair_tolerance", "tf_topics", "tf_static_topics", "poses", "footholds", "robot"}


class _Cfg:
    """Typed access to a YAML mapping with errors naming the file and the key."""

    def __init__(self, data: Any, path: Path, where: str, keys: Iterable[str]) -> None:
        if not isinstance(data, dict):
            raise InputError(f"{where or 'the file'} must be a mapping", path)
        unknown = sorted(set(map(str, data)) - set(keys))
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r} in {where or 'the top level'} "
                             f"(known: {', '.join(sorted(keys))})", path)
        self.data, self.path, self.where = data, path, where

    def qualified(self, key: str) -> str:
        """The key's dotted name in the file, e.g. ``poses.extrinsic.translation``."""
        return f"{self.where}.{key}" if self.where else key

    def has(self, key: str) -> bool:
        return self.data.get(key) is not None

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = None,
            required: bool = False) -> Any:
        value = self.data.get(key)
        if value is None:
            if required:
                raise InputError(f"missing {self.qualified(key)}", self.path)
            return default
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
            names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__
                                                                         for k in kind)
            raise InputError(f"{self.qualified(key)} must be a {names}, not {value!r}", self.path)
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(f"{self.qualified(key)} must be finite", self.path)
        return value

    def positive(self, key: str, default: float | None, at_most: float) -> float | None:
        """A number in (0, ``at_most``] (a bound far beyond any real setting: it refuses
        typos such as 1e300, which would overflow the nanosecond and millimetre
        arithmetic)."""
        value = self.get(key, float, default)
        if value is not None and not 0 < value <= at_most:
            raise InputError(f"{self.qualified(key)} must be > 0 and at most {at_most:g}",
                             self.path)
        return value

    def topic(self, key: str, required: bool = True) -> str | None:
        """A topic given as ``key: /name`` or ``key: {topic: /name}``."""
        value = self.data.get(key)
        if isinstance(value, dict):
            value = _Cfg(value, self.path, self.qualified(key), {"topic"}).get("topic", str,
                                                                            required=True)
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value.strip():
            raise InputError(f"{self.qualified(key)} must be a topic name", self.path)
        return value.strip()

    def names(self, key: str) -> dict[str, str]:
        """A mapping foot name -> topic / frame."""
        value = self.get(key, dict, {})
        out = {}
        for k, v in value.items():
            if not isinstance(v, str) or not v.strip() or "," in str(k) or "\n" in str(k):
                raise InputError(f"{self.qualified(key)}.{k} must map a foot name (no commas) "
                                 "to a name", self.path)
            out[str(k)] = v.strip()
        return out

    def section(self, key: str, keys: Iterable[str]) -> _Cfg:
        value = self.data.get(key)
        return _Cfg({} if value is None else value, self.path, self.qualified(key), keys)


def _vector(value: Any, n: int, name: str, path: Path) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        arr = np.zeros(0)
    if arr.size != n or not np.isfinite(arr).all():
        raise InputError(f"{name} must be a list of {n} numbers", path)
    return arr


def _extrinsic(cfg: _Cfg) -> np.ndarray:
    """T_body_camera from ``translation`` and ``quaternion`` (x, y, z, w) or ``rpy_deg``
    (roll, pitch, yaw about fixed x, y, z); ``optical: true`` appends the REP 103
    link -> optical rotation (the rotation was given for an x-forward camera link)."""
    T = np.eye(4)
    T[:3, 3] = _vector(cfg.get("translation", list, [0, 0, 0]), 3,
                       cfg.qualified("translation"), cfg.path)
    if cfg.has("quaternion") and cfg.has("rpy_deg"):
        raise InputError(f"{cfg.where}: give quaternion or rpy_deg, not both", cfg.path)
    if cfg.has("quaternion"):
        q = _vector(cfg.get("quaternion", list), 4, cfg.qualified("quaternion"), cfg.path)
        if np.linalg.norm(q) < 1e-9:
            raise InputError(f"{cfg.qualified('quaternion')} is zero", cfg.path)
        T[:3, :3] = Rotation.from_quat(q).as_matrix()
    elif cfg.has("rpy_deg"):
        rpy = _vector(cfg.get("rpy_deg", list), 3, cfg.qualified("rpy_deg"), cfg.path)
        T[:3, :3] = Rotation.from_euler("xyz", rpy, degrees=True).as_matrix()
    if cfg.get("optical", bool, False):
        T[:3, :3] = T[:3, :3] @ camera.R_LINK_OPTICAL
    return T


def _read_yaml(path: Path) -> Any:
    """``yaml.safe_load`` of a small file, refusing hostile ones with InputError naming it:
    too big, nested too deep (the composer recurses), an alias bomb or a self-reference
    (expanded later by ``json.dumps``), a value that does not convert (a 5000-digit
    integer, 2024-02-30) or an integer past 64 bits."""
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise InputError(f"cannot read the config ({exc.strerror})", path) from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise InputError(f"larger than {MAX_CONFIG_BYTES // 1024} KiB: not a topics YAML", path)
    try:
        text = raw.decode("utf-8")
        depth = 0
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            depth += (isinstance(event, yaml.CollectionStartEvent)
                      - isinstance(event, yaml.CollectionEndEvent))
            if depth > MAX_CONFIG_DEPTH:
                raise InputError(f"nested deeper than {MAX_CONFIG_DEPTH} levels", path)
        data = yaml.safe_load(text)
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    except (yaml.YAMLError, ValueError, OverflowError) as exc:
        problem = " ".join(str(exc).split())[:300]
        raise InputError(f"not valid YAML ({problem})", path) from None
    pending, count = [data], 0
    while pending:
        node = pending.pop()
        count += 1
        if count > MAX_CONFIG_VALUES:
            raise InputError(f"more than {MAX_CONFIG_VALUES} values with its aliases expanded "
                             "(an alias bomb?)", path)
        if isinstance(node, dict):
            pending += [*node, *node.values()]
        elif isinstance(node, list):
            pending += node
        elif isinstance(node, int) and not -2**63 <= node < 2**63:
            raise InputError("an integer is out of range (more than 64 bits)", path)
    return data


def load_config(path: str | Path) -> IngestConfig:
    """Parse a topics YAML file; InputError naming the file (and key) when it is bad."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such config file", path)
    top = _Cfg(_read_yaml(path), path, "", _TOP_KEYS)
    if top.has("colour") and top.has("color"):
        raise InputError("give colour or color, not both", path)
    colour_key = "color" if top.has("color") else "colour"
    depth = top.data.get("depth")
    if isinstance(depth, dict):
        dcfg = top.section("depth", {"topic", "scale", "max_range"})
        depth_topic = dcfg.topic("topic")
        scale = dcfg.positive("scale", 0.001, MAX_DEPTH_UNIT_M)
        max_range = dcfg.positive("max_range", None, MAX_RANGE_M)
    else:
        depth_topic, scale, max_range = top.topic("depth"), 0.001, None

    pcfg = top.section("poses", {"source", "topic", "extrinsic", "max_gap"})
    source = pcfg.get("source", str, "tf")
    if source not in ("tf", "topic"):
        raise InputError(f"poses.source must be tf or topic, not {source!r}", path)
    extrinsic = None
    if pcfg.has("extrinsic"):
        extrinsic = _extrinsic(pcfg.section("extrinsic",
                                            {"translation", "quaternion", "rpy_deg", "optical"}))
    poses = PoseConfig(source=source,
                       topic=pcfg.topic("topic", required=source == "topic"),
                       extrinsic=extrinsic,
                       max_gap=pcfg.positive("max_gap", 0.1, MAX_SECONDS) or 0.1)
    if source == "tf" and extrinsic is not None:
        raise InputError("poses.extrinsic is for poses.source: topic", path)

    fcfg = top.section("footholds", {"source", "topics", "frames", "contacts",
                                     "force_threshold", "foot_radius"})
    fsource = fcfg.get("source", str, "none")
    if fsource not in ("points", "contacts", "none"):
        raise InputError(f"footholds.source must be points, contacts or none, not {fsource!r}",
                         path)
    feet = FootholdConfig(source=fsource, topics=fcfg.names("topics"),
                          frames={foot: messages.frame_id(frame)
                                  for foot, frame in fcfg.names("frames").items()},
                          contacts=fcfg.names("contacts"),
                          force_threshold=fcfg.positive("force_threshold", None, MAX_FORCE_N),
                          foot_radius=fcfg.get("foot_radius", float, 0.0))
    if fsource == "points" and not feet.topics:
        raise InputError("footholds.topics must name a PointStamped topic per foot", path)
    if fsource == "contacts" and (not feet.frames or set(feet.frames) != set(feet.contacts)):
        raise InputError("footholds.frames and footholds.contacts must name the same feet", path)

    def topics(key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        value = top.get(key, list, list(default))
        if not all(isinstance(v, str) and v.strip() for v in value):
            raise InputError(f"{key} must be a list of topic names", path)
        return tuple(v.strip() for v in value)

    camera_frame = top.get("camera_frame", str, None)
    robot = top.get("robot", dict, {})
    try:  # as SortieWriter stores it, so that a bad value fails now, not after the frames
        json.dumps(robot, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InputError(f"robot must hold only JSON values: strings, finite numbers, lists "
                         f"and mappings with string keys ({exc})", path) from None
    colour_topic, camera_info_topic = top.topic(colour_key), top.topic("camera_info")
    if len({colour_topic, depth_topic, camera_info_topic}) < 3:
        raise InputError("colour, depth and camera_info must be three different topics", path)
    return IngestConfig(
        colour_topic=colour_topic or "", depth_topic=depth_topic or "",
        camera_info_topic=camera_info_topic or "",
        odom_frame=messages.frame_id(top.get("odom_frame", str, required=True)),
        camera_frame=messages.frame_id(camera_frame) if camera_frame else None,
        depth_scale=scale or 0.001, depth_max_range=max_range,
        pair_tolerance=top.positive("pair_tolerance", 0.005, MAX_SECONDS) or 0.005,
        tf_topics=topics("tf_topics", ("/tf",)),
        tf_static_topics=topics("tf_static_topics", ("/tf_static",)),
        poses=poses, footholds=feet, robot=robot)


# --------------------------------------------------------------------------- geometry


def pose_matrices(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 3) translations and (N, 4) quaternions (x, y, z, w) -> (N, 4, 4) float64."""
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        out[:, :3, :3] = Rotation.from_quat(np.asarray(q, dtype=np.float64).reshape(-1, 4)
                                            ).as_matrix()
        out[:, :3, 3] = t
    return out


def interpolate_poses(times: np.ndarray, t: np.ndarray, q: np.ndarray, query: np.ndarray,
                      max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``query`` stamps from samples: linear translation, slerp rotation.

    Args:
        times: (N,) int64 sample stamps (ns), strictly increasing.
        t: (N, 3) translations (m); q: (N, 4) unit quaternions x, y, z, w.
        query: (M,) int64 stamps (ns).
        max_gap_ns: a query between two samples further apart than this is invalid (a gap);
            a query that hits a sample exactly is always valid; no extrapolation.
    Returns:
        (M, 4, 4) float64 poses (identity where invalid) and (M,) bool valid.
    """
    query = np.asarray(query, dtype=np.int64)
    m, n = len(query), len(times)
    out = np.tile(np.eye(4), (m, 1, 1))
    if n == 0 or m == 0:
        return out, np.zeros(m, dtype=bool)
    idx = np.searchsorted(times, query, side="left")
    i1 = np.clip(idx, 0, n - 1)
    i0 = np.clip(idx - 1, 0, n - 1)
    exact = times[i1] == query
    inside = (idx > 0) & (idx < n)
    valid = exact | (inside & (times[i1] - times[i0] <= max_gap_ns))
    i0 = np.where(exact, i1, i0)
    span = (times[i1] - times[i0]).astype(np.float64)
    w = np.where(span > 0, (query - times[i0]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.where(valid, w, 0.0)
    out[:, :3, 3] = t[i0] + w[:, None] * (t[i1] - t[i0])
    r0 = Rotation.from_quat(q[i0])
    rel = r0.inv() * Rotation.from_quat(q[i1])
    out[:, :3, :3] = (r0 * Rotation.from_rotvec(rel.as_rotvec() * w[:, None])).as_matrix()
    out[~valid] = np.eye(4)
    return out, valid


def _invert_all(T: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(T), 1, 1))
    R = T[:, :3, :3].transpose(0, 2, 1)
    out[:, :3, :3] = R
    out[:, :3, 3] = -np.einsum("nij,nj->ni", R, T[:, :3, 3])
    return out


class _Samples:
    """Stamped poses of one frame pair (a TF edge or a pose topic), collected compactly
    (8 numbers per sample) then sorted."""

    def __init__(self) -> None:
        self.stamps = array.array("q")
        self.values = array.array("d")  # t x, y, z, q x, y, z, w per sample
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp: int, t: np.ndarray, q: np.ndarray) -> None:
        self.stamps.append(int(stamp))
        self.values.extend((float(t[0]), float(t[1]), float(t[2]), float(q[0]), float(q[1]),
                            float(q[2]), float(q[3])))
        self._arrays = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sorted (N,) stamps, (N, 3), (N, 4); a repeated stamp keeps its last sample."""
        if self._arrays is None:
            s = np.frombuffer(self.stamps, dtype=np.int64) if len(self) else np.zeros(0, np.int64)
            v = np.frombuffer(self.values, dtype=np.float64).reshape(-1, 7) if len(self) \
                else np.zeros((0, 7))
            order = np.argsort(s, kind="stable")
            s, v = s[order], v[order]
            keep = np.ones(len(s), dtype=bool)
            keep[:-1] = s[1:] != s[:-1]
            s, v = s[keep], v[keep]
            if len(v) and (np.linalg.norm(v[:, 3:], axis=1) < 1e-9).any():
                raise ValueError("a zero quaternion")
            self._arrays = (s, v[:, :3].copy(), v[:, 3:].copy())
        return self._arrays

    def at(self, query: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
        s, t, q = self.arrays()
        return interpolate_poses(s, t, q, query, max_gap_ns)


class TfBuffer:
    """A TF tree from /tf and /tf_static: chain lookups at many stamps at once.

    Each child frame has one parent. Dynamic edges are interpolated (``interpolate_poses``);
    static edges hold at every stamp.
    """

    def __init__(self, bag: Path) -> None:
        self.bag = bag
        self.parent: dict[str, str] = {}
        self.dynamic: dict[str, _Samples] = {}
        self.static: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def add(self, tf: messages.Transform, static: bool) -> None:
        """Add one transform T_parent_child."""
        if not tf.child or not tf.parent or tf.child == tf.parent:
            return
        old = self.parent.setdefault(tf.child, tf.parent)
        if old != tf.parent:
            raise InputError(f"TF frame {tf.child!r} has two parents ({old!r}, {tf.parent!r})",
                             self.bag)
        if static:
            self.static[tf.child] = (tf.t, tf.q)
        else:
            self.dynamic.setdefault(tf.child, _Samples()).add(tf.stamp, tf.t, tf.q)

    @property
    def frames(self) -> set[str]:
        """Every frame id in the tree."""
        return set(self.parent) | set(self.parent.values())

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent:
            chain.append(self.parent[chain[-1]])
            if len(chain) > 1000:
                raise InputError("TF tree has a loop", self.bag)
        return chain

    def _edge(self, child: str, stamps: np.ndarray, max_gap_ns: int
              ) -> tuple[np.ndarray, np.ndarray]:
        if child in self.dynamic:
            try:
                return self.dynamic[child].at(stamps, max_gap_ns)
            except ValueError as exc:
                raise InputError(f"TF {self.parent[child]} -> {child}: {exc}", self.bag) from None
        t, q = self.static[child]
        T = pose_matrices(t[None], q[None])[0]
        return np.broadcast_to(T, (len(stamps), 4, 4)).copy(), np.ones(len(stamps), bool)

    def lookup(self, target: str, source: str, stamps: np.ndarray, max_gap: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """T_target_source at each stamp.

        Args:
            target, source: frame ids (e.g. odom, camera optical frame).
            stamps: (M,) int64 ns.
            max_gap: seconds (see ``interpolate_poses``).
        Returns:
            (M, 4, 4) float64 transforms mapping source points into the target frame, and
            (M,) bool valid (False where any dynamic edge of the chain has a gap).
        Raises InputError (naming the bag) when a frame is unknown or not connected.
        """
        stamps = np.asarray(stamps, dtype=np.int64)
        known = self.frames
        for f in (target, source):
            if f not in known:
                listing = ", ".join(sorted(known)) or "none"
                raise InputError(f"frame {f!r} is not in TF (frames: {listing})", self.bag)
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise InputError(f"no TF path between {target!r} and {source!r}", self.bag)
        gap_ns = round(max_gap * NS)
        T_common_source, valid_s = self._to_ancestor(up_s, common, stamps, gap_ns)
        T_common_target, valid_t = self._to_ancestor(up_t, common, stamps, gap_ns)
        return _invert_all(T_common_target) @ T_common_source, valid_s & valid_t

    def _to_ancestor(self, chain: list[str], ancestor: str, stamps: np.ndarray, gap_ns: int
                     ) -> tuple[np.ndarray, np.ndarray]:
        """(M, 4, 4) T_ancestor_frame along ``chain`` (frame first, then its parents) and
        (M,) bool valid (no gap on any dynamic edge)."""
        T = np.tile(np.eye(4), (len(stamps), 1, 1))
        valid = np.ones(len(stamps), dtype=bool)
        for child in chain[: chain.index(ancestor)]:
            E, ok = self._edge(child, stamps, gap_ns)
            T = E @ T
            valid &= ok
        return T, valid


# --------------------------------------------------------------------------- pairing


def pair_stamps(colour: np.ndarray, depth: np.ndarray, tolerance_ns: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs of colour and depth messages whose stamps differ by <= tolerance.

    Closest pairs are taken first; each message is used at most once.

    Args:
        colour: (N,) int64 stamps (ns); depth: (M,) int64 stamps (ns).
    Returns:
        (P,) indices into ``colour`` and (P,) into ``depth``, sorted by colour stamp.
    """
    colour = np.asarray(colour, dtype=np.int64)
    depth = np.asarray(depth, dtype=np.int64)
    if not len(colour) or not len(depth):
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    d_order = np.argsort(depth, kind="stable")
    d_sorted = depth[d_order]
    pos = np.searchsorted(d_sorted, colour)
    cand_c, cand_d, cand_dist = [], [], []
    for off in (-1, 0):  # the neighbours on either side of each colour stamp
        j = pos + off
        ok = (j >= 0) & (j < len(d_sorted))
        jc = np.clip(j, 0, len(d_sorted) - 1)
        dist = np.abs(d_sorted[jc] - colour)
        ok &= dist <= tolerance_ns
        cand_c.append(np.flatnonzero(ok))
        cand_d.append(d_order[jc[ok]])
        cand_dist.append(dist[ok])
    ci, di, dist = (np.concatenate(a) for a in (cand_c, cand_d, cand_dist))
    order = np.lexsort((ci, dist))
    used_c, used_d = set(), set()
    pairs = []
    for k in order:
        c, d = int(ci[k]), int(di[k])
        if c in used_c or d in used_d:
            continue
        used_c.add(c)
        used_d.add(d)
        pairs.append((c, d))
    pairs.sort(key=lambda p: (colour[p[0]], p[0]))
    arr = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


# --------------------------------------------------------------------------- pipeline


@dataclass
class _Pass1:
    """What the first pass over the bag collects."""

    colour_stamps: list[int] = field(default_factory=list)
    depth_stamps: list[int] = field(default_factory=list)
    colour_frame: str = ""
    depth_frame: str = ""
    info: messages.CameraInfo | None = None
    poses: _Samples = field(default_factory=_Samples)
    pose_frames: tuple[str, str] | None = None
    points: dict[str, list[tuple[int, str, np.ndarray]]] = field(default_factory=dict)
    contacts: dict[str, list[tuple[int, float]]] = field(default_factory=dict)


def _check_encoding(msg: Any, msgtype: str, table: dict[str, Any], topic: str,
                    bag: Path) -> None:
    if msgtype == messages.IMAGE and str(msg.encoding) not in table:
        raise InputError(f"topic {topic}: unknown image encoding {msg.encoding!r} "
                         f"(supported: {', '.join(table)})", bag)


def _first_pass(reader: BagReader, cfg: IngestConfig, bag: Path,
                tf: TfBuffer, topics: dict[str, str]) -> _Pass1:
    p = _Pass1()
    feet_by_topic = {}
    if cfg.footholds.source == "points":
        feet_by_topic = {t: f for f, t in cfg.footholds.topics.items()}
    elif cfg.footholds.source == "contacts":
        feet_by_topic = {t: f for f, t in cfg.footholds.contacts.items()}
    tf_dynamic = {t for t in cfg.tf_topics if t in topics}
    tf_static = {t for t in cfg.tf_static_topics if t in topics}
    wanted = {cfg.colour_topic, cfg.depth_topic, cfg.camera_info_topic, *tf_dynamic,
              *tf_static, *feet_by_topic}
    if cfg.poses.topic:
        wanted.add(cfg.poses.topic)
    for topic, msgtype, log_ns, msg in reader.messages(wanted):
        if topic == cfg.colour_topic:
            _check_encoding(msg, msgtype, messages.COLOUR_ENCODINGS, topic, bag)
            p.colour_stamps.append(messages.header_stamp(msg))
            p.colour_frame = p.colour_frame or messages.frame_id(msg.header.frame_id)
        if topic == cfg.depth_topic:
            _check_encoding(msg, msgtype, messages.DEPTH_ENCODINGS, topic, bag)
            p.depth_stamps.append(messages.header_stamp(msg))
            p.depth_frame = p.depth_frame or messages.frame_id(msg.header.frame_id)
        if topic == cfg.camera_info_topic and p.info is None:
            try:
                p.info = messages.camera_info(msg)
            except messages.DecodeError as exc:
                raise InputError(f"topic {topic}: {exc}", bag) from None
            try:  # read_sortie's check: refuse now what could not be read back later
                camera_matrix(p.info.K.tolist(), p.info.width, p.info.height, bag)
            except InputError as exc:
                raise InputError(f"topic {topic}: CameraInfo {exc.problem}", bag) from None
        if topic in tf_dynamic or topic in tf_static:
            for t in messages.tf_transforms(msg):
                tf.add(t, static=topic in tf_static)
        if topic == cfg.poses.topic:
            pose = messages.pose_of(msg, msgtype)
            if pose.parent != cfg.odom_frame:
                raise InputError(f"pose topic {topic} is in frame {pose.parent!r}, but "
                                 f"odom_frame is {cfg.odom_frame!r}", bag)
            p.poses.add(pose.stamp, pose.t, pose.q)
            p.pose_frames = p.pose_frames or (pose.parent, pose.child)
        if topic in feet_by_topic:
            foot = feet_by_topic[topic]
            if cfg.footholds.source == "points":
                p.points.setdefault(foot, []).append(messages.point_of(msg))
            else:
                stamp, value = messages.contact_value(msg, msgtype)
                p.contacts.setdefault(foot, []).append((log_ns if stamp is None else stamp,
                                                        value))
    _check_pass(p, cfg, bag)
    return p


#: A header stamp this far (s) behind an earlier one on the same image topic is a second
#: recording or a clock reset in the bag, not messages logged out of order.
MAX_STAMP_BACKSTEP_S = 1.0


def _check_pass(p: _Pass1, cfg: IngestConfig, bag: Path) -> None:
    """Refuse what the first pass shows cannot be one walk of one aligned camera: header
    stamps that go back (two recordings in one bag: their frames and poses would be
    merged by stamp), or depth in another optical frame than the colour (not registered
    to it, so every depth pixel would be placed wrongly)."""
    for topic, stamps in ((cfg.colour_topic, p.colour_stamps),
                          (cfg.depth_topic, p.depth_stamps)):
        if len(stamps) < 2:
            continue
        s = np.asarray(stamps, dtype=np.int64)
        back = np.maximum.accumulate(s)[:-1] - s[1:]
        if back.max() > MAX_STAMP_BACKSTEP_S * NS:
            i = int(np.argmax(back > MAX_STAMP_BACKSTEP_S * NS)) + 1
            raise InputError(f"topic {topic}: header stamps go back by {back[i - 1] / NS:.3g} "
                             f"s at message {i} (two recordings, or a clock reset, in one "
                             "bag?); split the bag there", bag)
    if p.colour_frame and p.depth_frame and p.colour_frame != p.depth_frame:
        raise InputError(f"depth topic {cfg.depth_topic} is in frame {p.depth_frame!r}, the "
                         f"colour in {p.colour_frame!r}: the depth must be registered to the "
                         "colour image (RealSense: align_depth, the aligned_depth_to_color "
                         "topic)", bag)


def _check_topics(reader: BagReader, cfg: IngestConfig) -> dict[str, str]:
    """Check that every configured topic is in the bag with a usable type."""
    reader.require(cfg.colour_topic, messages.COLOUR_TYPES, "colour")
    reader.require(cfg.depth_topic, messages.DEPTH_TYPES, "depth")
    reader.require(cfg.camera_info_topic, (messages.CAMERA_INFO,), "camera_info")
    topics = reader.topics
    tf_present = [t for t in (*cfg.tf_topics, *cfg.tf_static_topics) if t in topics]
    for t in tf_present:
        reader.require(t, messages.TF_TYPES, "TF")
    needs_tf = (cfg.poses.source == "tf" or cfg.footholds.source == "contacts"
                or (cfg.poses.source == "topic" and cfg.poses.extrinsic is None))
    if needs_tf and not tf_present:
        listing = ", ".join((*cfg.tf_topics, *cfg.tf_static_topics))
        raise InputError(f"TF topic {listing} is not in the bag (topics: "
                         f"{', '.join(sorted(topics))})", reader.path)
    if cfg.poses.topic:
        reader.require(cfg.poses.topic, messages.POSE_TYPES, "pose")
    for foot, topic in cfg.footholds.topics.items():
        if cfg.footholds.source == "points":
            reader.require(topic, (messages.POINT_STAMPED,), f"foothold ({foot})")
    for foot, topic in cfg.footholds.contacts.items():
        if cfg.footholds.source == "contacts":
            kind = reader.require(topic, messages.CONTACT_TYPES, f"contact ({foot})")
            if kind != messages.BOOL and cfg.footholds.force_threshold is None:
                raise InputError(f"contact topic {topic} is {kind}: set "
                                 "footholds.force_threshold (N)", reader.path)
    return topics


def _camera_poses(p: _Pass1, cfg: IngestConfig, tf: TfBuffer, camera_frame: str,
                  stamps: np.ndarray, bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """T_odom_camera (M, 4, 4) and valid (M,) at the colour stamps."""
    if cfg.poses.source == "tf":
        return tf.lookup(cfg.odom_frame, camera_frame, stamps, cfg.poses.max_gap)
    if not len(p.poses):
        raise InputError(f"pose topic {cfg.poses.topic} has no messages", bag)
    try:
        T_odom_body, valid = p.poses.at(stamps, round(cfg.poses.max_gap * NS))
    except ValueError as exc:
        raise InputError(f"pose topic {cfg.poses.topic}: {exc}", bag) from None
    if cfg.poses.extrinsic is not None:
        return T_odom_body @ cfg.poses.extrinsic, valid
    body = p.pose_frames[1] if p.pose_frames else ""
    if not body:
        raise InputError(f"pose topic {cfg.poses.topic} has no child frame: set "
                         "poses.extrinsic", bag)
    T_body_cam, ok = tf.lookup(body, camera_frame, stamps, cfg.poses.max_gap)
    return T_odom_body @ T_body_cam, valid & ok


@dataclass(frozen=True, eq=False)
class BagFootholds:
    """Footholds found in the bag, in (stamp, foot) order.

    Attributes:
        stamps: (K,) int64 touchdown header stamps (ns).
        names: K foot names.
        xyz: (K, 3) float64 points (m) in the odometry frame.
        skipped: touchdowns dropped because TF had a gap at their stamp.
    """

    stamps: np.ndarray
    names: list[str]
    xyz: np.ndarray
    skipped: int


#: Footholds of one foot: foot name, (n,) int64 stamps (ns), (n, 3) odom points, skipped.
_FootTrack = tuple[str, np.ndarray, np.ndarray, int]


def _point_footholds(p: _Pass1, cfg: IngestConfig, tf: TfBuffer) -> list[_FootTrack]:
    """PointStamped touchdowns per foot and frame, moved into the odometry frame by TF."""
    tracks = []
    for foot, rows in p.points.items():
        for frame in sorted({r[1] or cfg.odom_frame for r in rows}):
            sel = [r for r in rows if (r[1] or cfg.odom_frame) == frame]
            s = np.array([r[0] for r in sel], dtype=np.int64)
            pts = np.array([r[2] for r in sel], dtype=np.float64).reshape(-1, 3)
            skipped = 0
            if frame != cfg.odom_frame:
                T, ok = tf.lookup(cfg.odom_frame, frame, s, cfg.poses.max_gap)
                pts = np.einsum("nij,nj->ni", T[:, :3, :3], pts) + T[:, :3, 3]
                skipped = int((~ok).sum())
                s, pts = s[ok], pts[ok]
            tracks.append((foot, s, pts, skipped))
    return tracks


#: Contact lost for less than this (s) is chatter within one stance (a force sensor
#: crossing its threshold back and forth at touchdown or lift-off), not a new step.
CONTACT_DEBOUNCE_S = 0.05


def _touchdowns(stamps: np.ndarray, on: np.ndarray) -> np.ndarray:
    """Indices of the touchdowns in a foot's time-ordered contact samples ((N,) int64 ns,
    (N,) bool in contact): each observed rising edge after at least
    ``CONTACT_DEBOUNCE_S`` out of contact. A foot already down at the first sample touched
    down before the log began, at an unknown instant: no touchdown until it lands again."""
    rising = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    falling = np.flatnonzero(~on[1:] & on[:-1]) + 1
    last_fall = np.searchsorted(falling, rising) - 1  # -1: off since the first sample
    off_since = np.where(last_fall >= 0, stamps[falling[np.maximum(last_fall, 0)]], -2**62)
    return rising[stamps[rising] - off_since >= round(CONTACT_DEBOUNCE_S * NS)]


def _contact_footholds(p: _Pass1, cfg: IngestConfig, tf: TfBuffer) -> list[_FootTrack]:
    """Touchdowns per foot from its contact topic, at the foot frame's TF position."""
    fc = cfg.footholds
    tracks = []
    for foot, frame in fc.frames.items():
        rows = sorted(p.contacts.get(foot, []), key=lambda r: r[0])
        if not rows:
            continue
        s = np.array([r[0] for r in rows], dtype=np.int64)
        v = np.array([r[1] for r in rows], dtype=np.float64)
        threshold = 0.5 if fc.force_threshold is None else fc.force_threshold
        s = s[_touchdowns(s, v > threshold)]
        if not len(s):
            continue
        T, ok = tf.lookup(cfg.odom_frame, frame, s, cfg.poses.max_gap)
        pts = T[:, :3, 3].copy()
        pts[:, 2] -= fc.foot_radius
        tracks.append((foot, s[ok], pts[ok], int((~ok).sum())))
    return tracks


def _footholds(p: _Pass1, cfg: IngestConfig, tf: TfBuffer) -> BagFootholds:
    """Every touchdown the config's foothold source gives, sorted by (stamp, foot)."""
    source = cfg.footholds.source
    tracks = (_point_footholds(p, cfg, tf) if source == "points"
              else _contact_footholds(p, cfg, tf) if source == "contacts" else [])
    skipped = sum(t[3] for t in tracks)
    names = [foot for foot, s, _, _ in tracks for _ in range(len(s))]
    if not names:
        return BagFootholds(np.zeros(0, np.int64), [], np.zeros((0, 3)), skipped)
    s_all = np.concatenate([t[1] for t in tracks])
    p_all = np.concatenate([t[2] for t in tracks])
    order = sorted(range(len(names)), key=lambda k: (int(s_all[k]), names[k]))
    return BagFootholds(s_all[order], [names[k] for k in order], p_all[order], skipped)


class _FrameSink:
    """SortieWriter.add_frame on a background thread, fed through a bounded queue, so that
    PNG encoding (cv2 releases the GIL) overlaps reading and decoding the bag."""

    def __init__(self, writer: SortieWriter, bar: tqdm) -> None:
        self.writer, self.bar = writer, bar
        self.q: queue.Queue[tuple | None] = queue.Queue(maxsize=8)
        self.error: BaseException | None = None
        self.discard = False
        self.thread = threading.Thread(target=self._run, name="sortie-writer", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while (item := self.q.get()) is not None:
            if self.error is None and not self.discard:
                try:
                    stamp_ns, rgb, depth, T = item
                    self.writer.add_frame(stamp_ns / NS, rgb, depth, T, stamp_ns=stamp_ns)
                    self.bar.update(1)
                except BaseException as exc:  # re-raised in the caller's thread
                    self.error = exc

    def put(self, stamp_ns: int, rgb: np.ndarray, depth: np.ndarray, T: np.ndarray) -> None:
        """Queue one frame (raises a write error of an earlier frame)."""
        if self.error is not None:
            raise self.error
        self.q.put((stamp_ns, rgb, depth, T))

    def close(self, discard: bool = False) -> None:
        """Wait until the thread has written the queued frames and ended; with ``discard``
        (the caller is failing or was interrupted: the sortie will not be kept) it drops
        them instead, so that the temporary folder is removed soon and by no one else."""
        self.discard = discard
        self.q.put(None)
        self.thread.join()
        if self.error is not None and not discard:
            raise self.error


@dataclass(frozen=True, eq=False)
class Pairing:
    """Colour and depth messages of the first pass, paired, with a pose per pair.

    Attributes:
        colour, depth: (N,) and (M,) int64 header stamps (ns) in message order.
        colour_index, depth_index: (P,) message indices of the pairs (``pair_stamps``).
        poses: (P, 4, 4) float64 T_odom_camera at the pairs' colour stamps.
        valid: (P,) bool, False where TF (or the pose topic) has a gap.
    """

    colour: np.ndarray
    depth: np.ndarray
    colour_index: np.ndarray
    depth_index: np.ndarray
    poses: np.ndarray
    valid: np.ndarray


def _pair(p: _Pass1, cfg: IngestConfig, tf: TfBuffer, camera_frame: str, bag: Path
          ) -> Pairing:
    """Pair colour and depth by header stamp and look up the camera pose of each pair."""
    colour = np.asarray(p.colour_stamps, dtype=np.int64)
    depth = np.asarray(p.depth_stamps, dtype=np.int64)
    ci, di = pair_stamps(colour, depth, round(cfg.pair_tolerance * NS))
    poses, valid = _camera_poses(p, cfg, tf, camera_frame, colour[ci], bag)
    return Pairing(colour=colour, depth=depth, colour_index=ci, depth_index=di, poses=poses,
                   valid=valid)


@dataclass(frozen=True, eq=False)
class IngestPlan:
    """What the second pass writes.

    Attributes:
        info: the camera's CameraInfo; camera_frame: its frame id.
        stamps: (F,) int64 colour header stamps (ns) of the frames, in stamp order.
        colour, depth: (F,) message indices of their images on the colour and depth topics.
        poses: (F, 4, 4) float64 T_odom_camera.
        footholds: the touchdowns.
    """

    info: messages.CameraInfo
    camera_frame: str
    stamps: np.ndarray
    colour: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    footholds: BagFootholds


def _camera(p: _Pass1, cfg: IngestConfig, bag: Path, config: Path
            ) -> tuple[messages.CameraInfo, str]:
    """The first CameraInfo and the camera frame id (config, CameraInfo or colour header)."""
    if p.info is None:
        raise InputError(f"camera_info topic {cfg.camera_info_topic} has no messages", bag)
    camera_frame = cfg.camera_frame or p.info.frame_id or p.colour_frame
    if not camera_frame:
        raise InputError("the images name no frame: set camera_frame in the config", config)
    return p.info, camera_frame


def _warnings(cfg: IngestConfig, info: messages.CameraInfo, pairs: Pairing,
              feet: BagFootholds) -> list[str]:
    """Problems that do not stop the ingest: repeated stamps, feet without footholds,
    distortion."""
    warnings = []
    for name, stamps in (("colour", pairs.colour), ("depth", pairs.depth)):
        repeated = len(stamps) - len(np.unique(stamps))
        if repeated:
            warnings.append(f"{repeated} {name} messages repeat another's header stamp "
                            "(does the driver stamp its images?)")
    fc = cfg.footholds
    for foot in (fc.topics if fc.source == "points" else fc.frames
                 if fc.source == "contacts" else {}):
        if foot not in feet.names:
            warnings.append(f"no footholds for foot {foot!r}")
    if info.from_projection:
        warnings.append("camera_info has non-zero distortion: the sortie takes the rectified "
                        "intrinsics from its P, so the images must be the rectified ones "
                        "(the image_rect topics)")
    return warnings


#: Summary counts that sortie.json keeps under ``ingest``.
_INGEST_COUNTS = ("colour_messages", "depth_messages", "paired", "unpaired_colour",
                  "unpaired_depth", "tf_gap_skipped", "foothold_tf_gap_skipped", "every",
                  "max_frames")


def _sortie_meta(cfg: IngestConfig, bag: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """The top-level sortie.json fields of an ingested sortie: source, topics, robot, counts."""
    return {"source": "rosbag", "bag": str(bag), "odom_frame": cfg.odom_frame,
            "topics": {"colour": cfg.colour_topic, "depth": cfg.depth_topic,
                       "camera_info": cfg.camera_info_topic, "poses": cfg.poses.source
                       if cfg.poses.source == "tf" else cfg.poses.topic},
            "robot": cfg.robot,
            "ingest": {k: summary[k] for k in _INGEST_COUNTS}}


def ingest_bag(bag: Path, config: Path, out: Path, *, every: int = 1,
               max_frames: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Convert a ROS1 ``.bag``, ROS2 sqlite3 or MCAP bag into a sortie folder.

    Args:
        bag: the bag (ROS1 file, ROS2 folder, ``.db3`` or ``.mcap`` file).
        config: the topics YAML (``docs/ros.md``).
        out: the sortie folder to write (atomically; an old sortie there is replaced).
        every: keep every N-th frame (of the frames that have a colour/depth pair and a
            pose), starting with the first.
        max_frames: keep at most this many frames (after ``every``).
        progress: show a tqdm progress bar.
    Returns:
        A summary: ``frames`` written; ``colour_messages``, ``depth_messages``, ``paired``,
        ``unpaired_colour``, ``unpaired_depth``; ``tf_gap_skipped`` (paired frames without a
        pose at their stamp); ``footholds`` written and ``foothold_tf_gap_skipped``;
        ``camera_frame``, ``seconds``, ``frames_per_second``, ``warnings``.
    Raises:
        InputError naming the file (and topic): a bad YAML, a missing topic, an unknown
        encoding, a bag that is not a bag, ends early or is damaged, no usable frame.
    """
    t_start = time.perf_counter()
    bag, config, out = Path(bag), Path(config), Path(out)
    if not isinstance(every, int) or every < 1:
        raise InputError(f"every must be an integer >= 1, not {every!r}")
    if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
        raise InputError(f"max_frames must be an integer >= 1, not {max_frames!r}")
    cfg = load_config(config)
    check_replaceable(out, "sortie.json", SORTIE_FORMAT, "a sortie", source=bag,
                      source_what="bag")
    with BagReader(bag) as reader:
        tf = TfBuffer(bag)
        p = _first_pass(reader, cfg, bag, tf, _check_topics(reader, cfg))
        info, camera_frame = _camera(p, cfg, bag, config)
        pairs = _pair(p, cfg, tf, camera_frame, bag)
        keep = np.flatnonzero(pairs.valid)[::every][:max_frames]
        feet = _footholds(p, cfg, tf)
        n_colour, n_depth = len(pairs.colour), len(pairs.depth)
        summary: dict[str, Any] = {
            "bag": str(bag), "out": str(out), "frames": len(keep),
            "colour_messages": n_colour, "depth_messages": n_depth,
            "paired": len(pairs.colour_index),
            "unpaired_colour": n_colour - len(pairs.colour_index),
            "unpaired_depth": n_depth - len(pairs.depth_index),
            "tf_gap_skipped": int((~pairs.valid).sum()), "footholds": len(feet.names),
            "foothold_tf_gap_skipped": feet.skipped, "camera_frame": camera_frame,
            "odom_frame": cfg.odom_frame, "every": every, "max_frames": max_frames,
        }
        if not len(keep):
            raise InputError(
                f"no frame to write: {n_colour} colour and {n_depth} depth messages, "
                f"{summary['paired']} paired within {cfg.pair_tolerance} s, "
                f"{summary['tf_gap_skipped']} without a pose ({cfg.odom_frame} -> "
                f"{camera_frame})", bag)
        warnings = _warnings(cfg, info, pairs, feet)
        ci = pairs.colour_index[keep]
        plan = IngestPlan(info=info, camera_frame=camera_frame, stamps=pairs.colour[ci],
                          colour=ci, depth=pairs.depth_index[keep], poses=pairs.poses[keep],
                          footholds=feet)
        _write_sortie(reader, cfg, bag, out, plan, _sortie_meta(cfg, bag, summary), progress)
    seconds = time.perf_counter() - t_start
    summary.update(seconds=round(seconds, 3),
                   frames_per_second=round(summary["frames"] / max(seconds, 1e-9), 1),
                   warnings=warnings)
    return summary


def _decode(topic: str, msgtype: str, msg: Any, cfg: IngestConfig, info: messages.CameraInfo,
            bag: Path) -> np.ndarray:
    """A colour (H, W, 3) uint8 R,G,B or depth (H, W) float32 metres image of one message,
    of the CameraInfo's size (depth beyond ``depth_max_range`` set to 0, invalid)."""
    try:
        if topic == cfg.colour_topic:
            img = messages.colour_to_rgb(msg, msgtype)
        else:
            img = messages.depth_to_metres(msg, msgtype, cfg.depth_scale)
    except messages.DecodeError as exc:
        raise InputError(f"topic {topic}: {exc}", bag) from None
    _check_size(img, info, topic, bag)
    if topic == cfg.depth_topic and cfg.depth_max_range is not None:
        img[img > cfg.depth_max_range] = 0
    return img


def _second_pass(reader: BagReader, cfg: IngestConfig, bag: Path, plan: IngestPlan,
                 sink: _FrameSink) -> int:
    """Decode the planned frames' images in bag order and hand each frame to ``sink`` as
    soon as both its images are in, in stamp order; returns how many frames it handed."""
    slot_of_colour = {int(c): k for k, c in enumerate(plan.colour)}
    slot_of_depth = {int(d): k for k, d in enumerate(plan.depth)}
    rgbs: dict[int, np.ndarray] = {}
    depths: dict[int, np.ndarray] = {}
    counters = {cfg.colour_topic: -1, cfg.depth_topic: -1}
    nxt = 0
    for topic, msgtype, _, msg in reader.messages(counters):
        counters[topic] += 1
        k = counters[topic]
        if topic == cfg.colour_topic and k in slot_of_colour:
            rgbs[slot_of_colour[k]] = _decode(topic, msgtype, msg, cfg, plan.info, bag)
        elif topic == cfg.depth_topic and k in slot_of_depth:
            depths[slot_of_depth[k]] = _decode(topic, msgtype, msg, cfg, plan.info, bag)
        else:
            continue
        while nxt in rgbs and nxt in depths:
            sink.put(int(plan.stamps[nxt]), rgbs.pop(nxt), depths.pop(nxt), plan.poses[nxt])
            nxt += 1
    return nxt


def _write_sortie(reader: BagReader, cfg: IngestConfig, bag: Path, out: Path,
                  plan: IngestPlan, meta: dict[str, Any], progress: bool) -> None:
    """Second pass: decode the planned frames in stamp order and write the sortie."""
    info, n = plan.info, len(plan.stamps)
    cam: dict[str, Any] = {"frame_id": plan.camera_frame}
    if info.from_projection:  # rectified images: no distortion left, K from P
        cam["intrinsics"] = "CameraInfo P (rectified)"
        cam["raw_distortion"] = {"model": info.distortion_model, "coeffs": info.D.tolist()}
    bar = tqdm(total=n, disable=not progress, unit="frame", desc="ingest", dynamic_ncols=True)
    try:
        with SortieWriter(out, K=info.K, width=info.width, height=info.height, camera=cam,
                          meta=meta, workers=max(1, min(4, current_threads()))) as w:
            sink = _FrameSink(w, bar)
            try:
                written = _second_pass(reader, cfg, bag, plan, sink)
            except BaseException:  # an error, Ctrl-C or SIGTERM: stop writing frames now
                sink.close(discard=True)
                raise
            sink.close()
            if written < n:
                raise InputError(f"bag ends early: {n - written} of {n} frames were not found "
                                 "again on the second read", bag)
            feet = plan.footholds
            w.set_footholds(feet.stamps / NS, list(feet.names), feet.xyz, stamp_ns=feet.stamps)
    finally:
        bar.close()


def _check_size(img: np.ndarray, info: messages.CameraInfo, topic: str, bag: Path) -> None:
    if img.shape[:2] != (info.height, info.width):
        raise InputError(f"topic {topic}: image is {img.shape[1]}x{img.shape[0]}, camera_info "
                         f"says {info.width}x{info.height} (use the depth aligned to colour "
                         "and the colour camera_info)", bag)
