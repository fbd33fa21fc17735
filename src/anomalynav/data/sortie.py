"""The sortie format: one robot walk as RGB-D frames, camera poses and footholds.

A sortie is a folder (see ``docs/sortie-format.md``)::

    sortie.json               format, version, camera (model, K, size), depth scale, robot, ...
    poses.csv                 frame, stamp, T_world_camera (3x4, row-major) per frame
    footholds.csv             stamp, foot, x, y, z (world frame) at every touchdown
    frames/<i>_rgb.png        8-bit colour, true R,G,B in the file
    frames/<i>_depth.png      16-bit z-depth in units of depth_scale (mm), 0 = invalid (16UC1)
    frames/<i>_label.png      optional ground truth: 0 unknown/no return, 1 traversable,
                              2 untraversable
    frames/<i>_hazard.png     optional ground truth: hazard class per pixel (``Hazard``)
    world/                    optional world ground truth (simulated sorties): world.json,
                              height.npy, hazard.png, material.png

This module is the only one that reads or writes the layout: ``read_sortie`` gives a
``Sortie``; ``SortieWriter`` writes one atomically (the simulator and ingesters use it).
World frame: gravity-aligned odometry frame, z up (REP 103). Camera: optical frame (x right,
y down, z forward); ``T_world_camera`` (4, 4) float64 maps camera points into the world.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import json
import math
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from decimal import Decimal
from enum import IntEnum
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from anomalynav.atomic import atomic_dir
from anomalynav.errors import InputError, check_regular
from anomalynav.jsonfile import finite_number, read_json_object
from anomalynav.pngfile import read_png

FORMAT_NAME = "anomalynav.sortie"
FORMAT_VERSION = 1
NS = 1_000_000_000

LABEL_UNKNOWN = 0
LABEL_TRAVERSABLE = 1
LABEL_UNTRAVERSABLE = 2

#: Largest image side (pixels) read_sortie accepts; no RGB-D camera comes near it.
MAX_IMAGE_SIDE = 32768
#: Focal lengths (pixels) read_sortie accepts: below one pixel a single pixel would span
#: more than 90 degrees; no lens comes near either end.
MIN_FOCAL_PX = 1.0
MAX_FOCAL_PX = 1e6
#: Largest depth_scale (metres per depth unit) read_sortie accepts.
MAX_DEPTH_SCALE = 1.0
#: Largest camera translation (m) read_sortie accepts: beyond any odometry frame on Earth.
MAX_TRANSLATION_M = 1e7
#: Largest element of |R R^T - I| a pose's rotation may have (float32 rounding is ~1e-7).
ORTHONORMAL_TOL = 1e-5
#: Largest |stamp| (s) read_sortie accepts: nanoseconds must fit an int64.
MAX_STAMP_S = 9e9


class Hazard(IntEnum):
    """Hazard class per pixel (``frames/<i>_hazard.png``) and per world cell."""

    NONE = 0  #: traversable ground
    WALL = 1  #: walls and buildings
    RUBBLE = 2  #: boxes and rubble
    STEP = 3  #: steps and curbs
    SLOPE = 4  #: steep slopes
    POLE = 5  #: poles and trees
    VEGETATION = 6  #: tall vegetation
    WATER = 7  #: water puddles (visual only; depth fails on them)
    MUD = 8  #: mud (visual only)
    FIRE = 9  #: fire and its pit (visual only; flames give spurious depth)
    NO_RETURN = 255  #: the ray hits nothing (sky, beyond the world)


HAZARD_NAMES: dict[int, str] = {
    Hazard.NONE: "none", Hazard.WALL: "wall/building", Hazard.RUBBLE: "box/rubble",
    Hazard.STEP: "step/curb", Hazard.SLOPE: "steep slope", Hazard.POLE: "pole/tree",
    Hazard.VEGETATION: "tall vegetation", Hazard.WATER: "water", Hazard.MUD: "mud",
    Hazard.FIRE: "fire", Hazard.NO_RETURN: "no return",
}
#: Hazards that are in the geometry (and so in depth) rather than only in appearance.
GEOMETRIC_HAZARDS = (Hazard.WALL, Hazard.RUBBLE, Hazard.STEP, Hazard.SLOPE, Hazard.POLE,
                     Hazard.VEGETATION)
VISUAL_HAZARDS = (Hazard.WATER, Hazard.MUD, Hazard.FIRE)

_POSE_COLUMNS = ["frame", "stamp"] + [f"T{r}{c}" for r in range(3) for c in range(4)]
_FOOTHOLD_COLUMNS = ["stamp", "foot", "x", "y", "z"]


def label_from_hazard(hazard: np.ndarray) -> np.ndarray:
    """Traversability label (uint8: 0 unknown, 1 traversable, 2 untraversable) per class."""
    hazard = np.asarray(hazard)
    out = np.full(hazard.shape, LABEL_UNTRAVERSABLE, dtype=np.uint8)
    out[hazard == Hazard.NONE] = LABEL_TRAVERSABLE
    out[hazard == Hazard.NO_RETURN] = LABEL_UNKNOWN
    return out


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame of a sortie.

    Attributes:
        index: frame number in the sortie.
        stamp: seconds.
        rgb: (H, W, 3) uint8, R,G,B order.
        depth: (H, W) float32 z-depth in metres, 0 = invalid.
        T_world_camera: (4, 4) float64 camera (optical frame) pose in the world frame.
        label: (H, W) uint8 ground-truth label (0/1/2) or None.
        hazard: (H, W) uint8 ground-truth hazard class (``Hazard``) or None.
    """

    index: int
    stamp: float
    rgb: np.ndarray
    depth: np.ndarray
    T_world_camera: np.ndarray
    label: np.ndarray | None = None
    hazard: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Footholds:
    """Footholds at touchdown: (M,) float64 stamps (s), (M,) foot names, (M, 3) world xyz (m),
    and (M,) int64 ``stamps_ns`` parsed exactly from footholds.csv (as ``Sortie.stamps_ns``:
    float64 seconds are up to ~0.1 us off at epoch-scale stamps)."""

    stamp: np.ndarray
    foot: np.ndarray
    xyz: np.ndarray
    stamps_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp)


@dataclass(frozen=True, eq=False)
class WorldTruth:
    """Ground truth of a simulated world on a regular grid of height samples (vertices).

    Vertex (row j, column i) sits at world ``x = origin[0] + i * resolution``,
    ``y = origin[1] + j * resolution``; row 0 is the smallest y. A vertex's hazard and material
    hold for the square cell of side ``resolution`` centred on it.

    Attributes:
        height: (ny, nx) float32 terrain height z in metres (world frame); the surface is the
            bilinear interpolation of these samples.
        hazard: (ny, nx) uint8 hazard class (``Hazard``); 0 = traversable.
        material: (ny, nx) uint8 material id (names in ``material_names``).
        resolution: metres between neighbouring vertices.
        origin: (2,) float64 world x, y of vertex (0, 0).
        material_names: id -> name.
    """

    height: np.ndarray
    hazard: np.ndarray
    material: np.ndarray
    resolution: float
    origin: np.ndarray
    material_names: dict[int, str] = field(default_factory=dict)

    @property
    def traversable(self) -> np.ndarray:
        """(ny, nx) bool: cells without a hazard."""
        return self.hazard == Hazard.NONE

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest vertex (row j, column i) of (N, 2) world points, clipped to the grid."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        ny, nx = self.height.shape
        i = np.clip(np.rint((xy[:, 0] - self.origin[0]) / self.resolution), 0, nx - 1)
        j = np.clip(np.rint((xy[:, 1] - self.origin[1]) / self.resolution), 0, ny - 1)
        return j.astype(np.intp), i.astype(np.intp)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) float64 bilinear surface height at (N, 2) world points (clamped to the grid)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        ny, nx = self.height.shape
        gx = np.clip((xy[:, 0] - self.origin[0]) / self.resolution, 0, nx - 1 - 1e-9)
        gy = np.clip((xy[:, 1] - self.origin[1]) / self.resolution, 0, ny - 1 - 1e-9)
        i, j = np.floor(gx).astype(np.intp), np.floor(gy).astype(np.intp)
        u, v = gx - i, gy - j
        h = self.height.astype(np.float64)
        return ((h[j, i] * (1 - u) + h[j, i + 1] * u) * (1 - v)
                + (h[j + 1, i] * (1 - u) + h[j + 1, i + 1] * u) * v)

    def hazard_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) uint8 hazard class of the cells holding (N, 2) world points."""
        j, i = self.index(xy)
        return self.hazard[j, i]


@dataclass(frozen=True, eq=False)
class Sortie:
    """A sortie on disk; frames are read on demand with ``frame(i)``.

    Attributes:
        root: the sortie folder.
        meta: the whole of sortie.json.
        K: (3, 3) float64 intrinsics of the (depth-registered) colour camera.
        width, height: image size in pixels.
        depth_scale: metres per unit of the 16-bit depth PNGs.
        indices: (N,) int frame numbers (file names).
        stamps: (N,) float64 seconds.
        stamps_ns: (N,) int64 nanoseconds, parsed exactly from the decimal text of
            poses.csv (float64 seconds lose up to ~0.1 us at epoch-scale stamps; ROS
            consumers that match stamps exactly need these).
        poses: (N, 4, 4) float64 T_world_camera per frame.
        footholds: every touchdown of the walk.
    """

    root: Path
    meta: dict[str, Any]
    K: np.ndarray
    width: int
    height: int
    depth_scale: float
    indices: np.ndarray
    stamps: np.ndarray
    stamps_ns: np.ndarray
    poses: np.ndarray
    footholds: Footholds

    def __len__(self) -> int:
        return len(self.stamps)

    def frame_path(self, i: int, kind: str) -> Path:
        """Path of frame i's ``kind`` image (rgb, depth, label or hazard)."""
        return self.root / "frames" / f"{int(self.indices[i]):06d}_{kind}.png"

    def frame(self, i: int) -> Frame:
        """Read frame i (0 <= i < len); raise InputError naming a missing or bad file."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range 0..{len(self) - 1}")
        shape = (self.height, self.width)
        # UNCHANGED, not COLOR: a grey, RGBA or 16-bit image is refused, not converted
        bgr = _read_png(self.frame_path(i, "rgb"), cv2.IMREAD_UNCHANGED, (*shape, 3),
                        np.uint8)
        return Frame(index=int(self.indices[i]), stamp=float(self.stamps[i]),
                     rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth=self.depth(i),
                     T_world_camera=self.poses[i].copy(), label=self.truth(i, "label"),
                     hazard=self.truth(i, "hazard"))

    def depth(self, i: int) -> np.ndarray:
        """Frame i's (H, W) float32 depth in metres (0 = invalid) alone, as ``frame`` reads it."""
        raw = _read_png(self.frame_path(i, "depth"), cv2.IMREAD_UNCHANGED,
                        (self.height, self.width), np.uint16)
        return raw.astype(np.float32) * np.float32(self.depth_scale)

    def truth(self, i: int, kind: str) -> np.ndarray | None:
        """Frame i's ``label`` or ``hazard`` image, None if absent; InputError if malformed.

        A label image may only hold 0, 1 and 2: any other value would silently count as
        neither traversable nor untraversable downstream.
        """
        path = self.frame_path(i, kind)
        if not path.exists():
            return None
        img = _read_png(path, cv2.IMREAD_UNCHANGED, (self.height, self.width), np.uint8)
        if kind == "label" and img.size and int(img.max()) > LABEL_UNTRAVERSABLE:
            raise InputError(f"label image holds the value {int(img.max())}; labels are 0 "
                             "(unknown), 1 (traversable) and 2 (untraversable)", path)
        return img

    @functools.cached_property
    def world(self) -> WorldTruth | None:
        """The world's ground truth (simulated sorties), or None when the sortie has none."""
        return _read_world(self.root / "world") if (self.root / "world").exists() else None


def _read_png(path: Path, flags: int, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """Read a PNG with OpenCV and check its shape and dtype; InputError naming the file."""
    img = read_png(path, flags, what="frame file")
    if img.shape != shape or img.dtype != dtype:
        raise InputError(f"expected {np.dtype(dtype).name} image of shape {shape}, found "
                         f"{img.dtype.name} {img.shape}", path)
    return img


def _read_json(path: Path) -> dict[str, Any]:
    """A JSON object file of the sortie; InputError naming it if missing or malformed."""
    if not path.exists():
        raise InputError(f"missing {path.name}", path)
    return read_json_object(path, what=path.name)


def _read_csv(path: Path, columns: list[str]) -> list[list[str]]:
    """Rows of a CSV file whose header must be ``columns`` (a UTF-8 byte order mark, as
    spreadsheet programs write, is skipped)."""
    if not path.exists():
        raise InputError(f"missing {path.name}", path)
    check_regular(path, path.name)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"unreadable CSV ({exc})", path) from None
    if not rows or [c.strip() for c in rows[0]] != columns:
        raise InputError(f"expected header {','.join(columns)}", path)
    body = [r for r in rows[1:] if any(c.strip() for c in r)]  # blank lines are no rows
    for n, r in enumerate(body, start=2):
        if len(r) != len(columns):
            raise InputError(f"line {n}: expected {len(columns)} columns, found {len(r)}", path)
    return body


def _floats(rows: list[list[str]], cols: slice, path: Path) -> np.ndarray:
    """(rows, cols) float64 of CSV cells; InputError on a bad or non-finite number."""
    try:
        out = np.array([[float(x) for x in r[cols]] for r in rows], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"bad number ({exc})", path) from None
    bad = ~np.isfinite(out)
    if bad.any():
        raise InputError(f"non-finite number in data row {int(np.nonzero(bad)[0][0]) + 1}",
                         path)
    return out


def _get(meta: dict[str, Any], path: Path, *keys: str) -> Any:
    """meta[keys[0]][keys[1]]...; InputError naming the key that is missing or not an object."""
    node: Any = meta
    for n, k in enumerate(keys):
        if not isinstance(node, dict):
            raise InputError(f"{'.'.join(keys[:n])} must be a JSON object, got {node!r:.40}",
                             path)
        if k not in node:
            raise InputError(f"missing key {'.'.join(keys)}", path)
        node = node[k]
    return node


def read_sortie(path: str | Path) -> Sortie:
    """Open a sortie folder: read sortie.json, poses.csv, footholds.csv; check frame files.

    Everything downstream trusts what this returns, so it is checked here, once: a pinhole K
    without skew (finite, fx, fy > 0, principal point in the image), a plausible image size and
    depth_scale, proper rotations, finite non-decreasing stamps, and one poses.csv row per
    frame (as many as sortie.json's ``frames`` and as the colour images in frames/; at least
    one). Raises InputError naming the file and the problem when the sortie is malformed.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError("not a sortie folder", root)
    meta_path = root / "sortie.json"
    meta = _read_json(meta_path)
    if meta.get("format") != FORMAT_NAME:
        raise InputError(f"not a sortie (format is not {FORMAT_NAME!r})", meta_path)
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or not (
            1 <= version <= FORMAT_VERSION):
        raise InputError(f"unsupported sortie version {version!r:.40}", meta_path)
    width, height = _image_side(meta, meta_path, "width"), _image_side(meta, meta_path, "height")
    K = camera_matrix(_get(meta, meta_path, "camera", "K"), width, height, meta_path)
    depth_scale = _number(_get(meta, meta_path, "depth_scale"))
    if depth_scale is None or not 0 < depth_scale <= MAX_DEPTH_SCALE:
        raise InputError(f"depth_scale must be the metres per depth unit, in (0, "
                         f"{MAX_DEPTH_SCALE:g}], got {meta['depth_scale']!r:.40}", meta_path)

    pose_path = root / "poses.csv"
    rows = _read_csv(pose_path, _POSE_COLUMNS)
    _check_frame_count(len(rows), meta, pose_path)
    nums = _floats(rows, slice(0, None), pose_path)
    nums = nums.reshape(len(rows), len(_POSE_COLUMNS))
    indices = nums[:, 0].astype(np.int64)
    if (indices != nums[:, 0]).any() or (indices < 0).any() or len(set(indices)) != len(rows):
        raise InputError("frame numbers must be distinct non-negative integers", pose_path)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = nums[:, 2:].reshape(-1, 3, 4)
    _check_poses(indices, nums[:, 1], poses, pose_path)

    foot_path = root / "footholds.csv"
    frows = _read_csv(foot_path, _FOOTHOLD_COLUMNS)
    fstamp = _floats(frows, slice(0, 1), foot_path).reshape(-1)
    if (np.abs(fstamp) > MAX_STAMP_S).any():
        raise InputError(f"line {int(np.argmax(np.abs(fstamp) > MAX_STAMP_S)) + 2}: the stamp "
                         f"is beyond +-{MAX_STAMP_S:g} s", foot_path)
    fxyz = _floats(frows, slice(2, 5), foot_path).reshape(-1, 3)
    far = (np.abs(fxyz) > MAX_TRANSLATION_M).any(axis=1)
    if far.any():
        raise InputError(f"line {int(np.argmax(far)) + 2}: the foothold is beyond "
                         f"{MAX_TRANSLATION_M:g} m", foot_path)
    footholds = Footholds(stamp=fstamp, foot=np.array([r[1] for r in frows], dtype=str),
                          xyz=fxyz, stamps_ns=_stamps_ns(frows, 0, foot_path))

    sortie = Sortie(root=root, meta=meta, K=K, width=width, height=height,
                    depth_scale=depth_scale, indices=indices, stamps=nums[:, 1].copy(),
                    stamps_ns=_stamps_ns(rows, 1, pose_path),
                    poses=poses, footholds=footholds)
    _check_frame_files(sortie, pose_path)
    return sortie


def _number(value: Any) -> float | None:
    """A JSON number as a finite float (``finite_number``); None for anything else."""
    try:
        return finite_number(value, "value")
    except InputError:
        return None


def _image_side(meta: dict[str, Any], path: Path, key: str) -> int:
    """camera.width or camera.height: an integer number of pixels in 1..MAX_IMAGE_SIDE."""
    value = _get(meta, path, "camera", key)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_IMAGE_SIDE:
        raise InputError(f"camera.{key} must be an integer number of pixels in "
                         f"1..{MAX_IMAGE_SIDE}, got {value!r:.40}", path)
    return value


def camera_matrix(value: Any, width: int, height: int, path: Path) -> np.ndarray:
    """camera.K (nested lists) as (3, 3) float64 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
    checked; InputError naming ``path`` otherwise. Ingest checks a CameraInfo with it too.

    Every projection in the package assumes this layout (no skew); fx, fy <= 0 would mirror
    the geometry and a principal point outside the image means the wrong image size or K.
    """
    rows = value if isinstance(value, list) else []
    nums = [_number(x) for r in rows if isinstance(r, list) for x in r]
    if (len(rows) != 3 or any(not isinstance(r, list) or len(r) != 3 for r in rows)
            or None in nums):
        raise InputError(f"camera.K must be a 3x3 list of finite numbers, got {value!r:.60}",
                         path)
    K = np.array(nums, dtype=np.float64).reshape(3, 3)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (MIN_FOCAL_PX <= fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= fy <= MAX_FOCAL_PX):
        raise InputError(f"camera.K: focal lengths must be in [{MIN_FOCAL_PX:g}, "
                         f"{MAX_FOCAL_PX:g}] px, got "
                         f"fx = {fx:g}, fy = {fy:g}", path)
    zeros = np.abs([K[0, 1], K[1, 0], K[2, 0], K[2, 1], K[2, 2] - 1.0])
    if (zeros > 1e-9 * np.array([fx, fy, 1.0, 1.0, 1.0])).any():  # rounding noise is fine
        raise InputError("camera.K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (a pinhole "
                         f"camera without skew), got {K.tolist()}", path)
    K[0, 1] = K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    K[2, 2] = 1.0
    if not (-0.5 <= cx <= width + 0.5 and -0.5 <= cy <= height + 0.5):
        raise InputError(f"camera.K: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside "
                         f"the {width}x{height} image", path)
    return K


def _check_frame_count(n_rows: int, meta: dict[str, Any], path: Path) -> None:
    """poses.csv has at least one row, and as many as sortie.json's ``frames`` (if given)."""
    frames = meta.get("frames", n_rows)
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise InputError(f"frames must be a non-negative integer, got {frames!r:.40}",
                         path.parent / "sortie.json")
    if frames != n_rows:
        raise InputError(f"poses.csv has {n_rows} rows but sortie.json says {frames} frames",
                         path)
    if n_rows == 0:
        raise InputError("poses.csv has no rows: a sortie needs at least one frame", path)


def _check_poses(indices: np.ndarray, stamps: np.ndarray, poses: np.ndarray,
                 path: Path) -> None:
    """Proper rotations, bounded translations, stamps bounded and non-decreasing (time order)."""
    R = poses[:, :3, :3]
    off = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    skew = off > ORTHONORMAL_TOL
    checks = [
        (skew, f"the rotation is not orthonormal (R R^T is "
               f"{float(off[np.argmax(skew)]) if skew.any() else 0.0:.2g} off the identity, "
               f"more than {ORTHONORMAL_TOL:g}: write rotations with full float precision)"),
        (np.linalg.det(R) <= 0, "the rotation is a reflection (det R = -1), not a rotation"),
        (np.abs(poses[:, :3, 3]).max(axis=1) > MAX_TRANSLATION_M,
         f"the translation is beyond {MAX_TRANSLATION_M:g} m"),
        (np.abs(stamps) > MAX_STAMP_S, f"the stamp is beyond +-{MAX_STAMP_S:g} s"),
        (np.concatenate([[False], np.diff(stamps) < 0]),
         "the stamp is earlier than the previous row's (rows must be in time order)"),
    ]
    for bad, problem in checks:
        if bad.any():
            raise InputError(f"frame {int(indices[np.argmax(bad)])}: {problem}", path)


def _check_frame_files(sortie: Sortie, path: Path) -> None:
    """Every row's colour and depth images exist, and every colour image has a row."""
    for i in range(len(sortie)):
        for kind in ("rgb", "depth"):
            if not sortie.frame_path(i, kind).exists():
                raise InputError("missing frame file", sortie.frame_path(i, kind))
    present = {p.name.split("_", 1)[0] for p in (sortie.root / "frames").glob("*_rgb.png")}
    extra = sorted(present - {f"{int(i):06d}" for i in sortie.indices})
    if extra:
        raise InputError(f"poses.csv has {len(sortie)} rows but frames/ holds "
                         f"{len(sortie) + len(extra)} colour images; no row for frame "
                         f"{', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''}", path)


def _read_world(folder: Path) -> WorldTruth:
    info_path = folder / "world.json"
    info = _read_json(info_path)
    try:
        resolution = float(_get(info, info_path, "resolution"))
        origin = np.asarray(_get(info, info_path, "origin"), dtype=np.float64)
        names = {int(k): str(v) for k, v in _get(info, info_path, "material_names").items()}
    except (TypeError, ValueError, AttributeError):
        raise InputError("bad resolution, origin or material_names", info_path) from None
    if not (math.isfinite(resolution) and resolution > 0 and origin.shape == (2,)
            and np.isfinite(origin).all() and (np.abs(origin) <= MAX_TRANSLATION_M).all()):
        raise InputError("resolution must be a positive number of metres and origin a "
                         f"finite [x, y] within {MAX_TRANSLATION_M:g} m", info_path)
    height_path = folder / "height.npy"
    if not height_path.exists():
        raise InputError("missing height.npy", height_path)
    try:  # mapped first: a damaged header cannot ask for memory the file does not hold
        mapped = np.load(height_path, mmap_mode="r", allow_pickle=False)
        if mapped.ndim != 2 or mapped.dtype != np.float32:
            raise InputError("expected a 2-D float32 array", height_path)
        height = np.array(mapped)
    except (OSError, ValueError, EOFError) as exc:  # EOFError: an empty file
        raise InputError(f"unreadable or truncated .npy ({exc})", height_path) from None
    hazard = _read_png(folder / "hazard.png", cv2.IMREAD_UNCHANGED, height.shape, np.uint8)
    material = _read_png(folder / "material.png", cv2.IMREAD_UNCHANGED, height.shape, np.uint8)
    return WorldTruth(height=height, hazard=hazard, material=material, resolution=resolution,
                      origin=origin, material_names=names)


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(x))


def _ns_to_text(ns: int) -> str:
    """Exact decimal seconds of an integer nanosecond stamp, e.g. 1700000000.123456789."""
    sign, ns = ("-", -ns) if ns < 0 else ("", ns)
    return f"{sign}{ns // NS}.{ns % NS:09d}"


def _stamps_ns(rows: list[list[str]], column: int, path: Path) -> np.ndarray:
    """(N,) int64 nanoseconds of each row's decimal seconds text in ``column``, exactly
    (rounded half to even below 1 ns); the texts already read as floats within
    ``MAX_STAMP_S``, so only an exponent beyond Decimal's range fails here."""
    out = np.empty(len(rows), dtype=np.int64)
    for i, row in enumerate(rows):
        try:
            out[i] = int((Decimal(row[column].strip()) * NS).to_integral_value())
        except ArithmeticError:  # decimal.InvalidOperation, Overflow: e.g. 0e99999999999999999
            raise InputError(f"line {i + 2}: the stamp {row[column].strip()[:40]!r} is not a "
                             "number of seconds this file can hold", path) from None
    return out


class SortieWriter:
    """Write a sortie folder atomically (it appears only when the ``with`` block succeeds).

    Example::

        with SortieWriter(out, K=K, width=W, height=H, meta={"source": "rosbag"}) as w:
            w.add_frame(stamp, rgb, depth, T_world_camera)
            w.set_footholds(stamps, feet, xyz)

    Args:
        root: the sortie folder to create (replaced if it exists).
        K: (3, 3) intrinsics; width, height: image size in pixels.
        camera: extra camera fields for sortie.json (model, name, baseline, range, ...).
        meta: extra top-level fields for sortie.json (source, world, condition, seed, robot).
        depth_scale: metres per unit of the 16-bit depth PNGs (0.001: millimetres).
        workers: threads that encode and write the PNGs (1: in ``add_frame`` itself). With
            more, ``add_frame`` returns once the frame is queued (frame numbers still follow
            the calls), its arrays must not be changed afterwards, and a write error is
            raised by a later ``add_frame`` or at the end of the ``with`` block.
    """

    def __init__(self, root: str | Path, *, K: np.ndarray, width: int, height: int,
                 camera: dict[str, Any] | None = None, meta: dict[str, Any] | None = None,
                 depth_scale: float = 0.001, workers: int = 1) -> None:
        self.root = Path(root)
        self.workers = max(1, int(workers))
        self._pool: ThreadPoolExecutor | None = None
        self._pending: deque[Future[None]] = deque()
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.camera = dict(camera or {})
        self.meta = dict(meta or {})
        self.depth_scale = float(depth_scale)
        self._poses: list[tuple[str, np.ndarray]] = []
        self._footholds: tuple[list[str], np.ndarray, np.ndarray] | None = None
        self._has = {"label": False, "hazard": False, "world": False}
        self._stack = contextlib.ExitStack()
        self._tmp: Path | None = None

    def __enter__(self) -> SortieWriter:
        self._tmp = self._stack.enter_context(atomic_dir(self.root))
        (self._tmp / "frames").mkdir()
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="sortie-png")
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> bool | None:
        try:
            while self._pending:  # wait for every frame; re-raise a write error
                self._pending.popleft().result()
        except BaseException:
            if exc_type is None:
                self._shutdown()
                raise
        self._shutdown()
        if exc_type is None:
            self._finish()
        return self._stack.__exit__(exc_type, exc, tb)

    def _shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    @property
    def folder(self) -> Path:
        """The temporary folder being written (renamed to ``root`` on success)."""
        if self._tmp is None:
            raise RuntimeError("SortieWriter used outside its with block")
        return self._tmp

    def add_frame(self, stamp: float, rgb: np.ndarray, depth: np.ndarray,
                  T_world_camera: np.ndarray, *, label: np.ndarray | None = None,
                  hazard: np.ndarray | None = None, stamp_ns: int | None = None) -> int:
        """Write one frame now; returns its number.

        Args:
            stamp: seconds.
            stamp_ns: the same stamp as integer nanoseconds (a ROS header stamp), stored
                exactly; it must agree with ``stamp`` within 1 us.
            rgb: (H, W, 3) uint8 R,G,B.
            depth: (H, W) z-depth in metres; 0, negative or non-finite = invalid. Stored as
                uint16 units of depth_scale (rounded; beyond the 16-bit range -> invalid).
            T_world_camera: (4, 4) camera pose in the world frame.
            label, hazard: optional (H, W) uint8 ground truth.
        """
        i = len(self._poses)
        shape = (self.height, self.width)
        rgb = np.asarray(rgb)
        if rgb.shape != (*shape, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 {(*shape, 3)}, got {rgb.dtype} {rgb.shape}")
        depth = np.asarray(depth)
        if depth.shape != shape:
            raise ValueError(f"depth must have shape {shape}, got {depth.shape}")
        extra: dict[str, np.ndarray] = {}
        for kind, img in (("label", label), ("hazard", hazard)):
            if img is None:
                continue
            img = np.asarray(img)
            if img.shape != shape or img.dtype != np.uint8:
                raise ValueError(f"{kind} must be uint8 {shape}")
            extra[kind] = img
            self._has[kind] = True
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("T_world_camera must be a finite 4x4 matrix")
        if stamp_ns is None:
            text = _fmt(stamp)
        else:
            if abs(int(stamp_ns) / NS - float(stamp)) > 1e-6:
                raise ValueError(f"stamp {stamp} s and stamp_ns {stamp_ns} disagree")
            text = _ns_to_text(int(stamp_ns))
        self._poses.append((text, T))
        if self._pool is None:
            self._write_frame(i, rgb, depth, extra)
        else:
            self._pending.append(self._pool.submit(self._write_frame, i, rgb, depth, extra))
            while len(self._pending) > 2 * self.workers:  # bound memory; surface errors
                self._pending.popleft().result()
        return i

    def _write_frame(self, i: int, rgb: np.ndarray, depth: np.ndarray,
                     extra: dict[str, np.ndarray]) -> None:
        depth = np.asarray(depth, dtype=np.float64)
        units = np.where(np.isfinite(depth) & (depth > 0), depth / self.depth_scale, 0.0)
        units = np.rint(units)
        units[units > np.iinfo(np.uint16).max] = 0
        self._write_png(f"{i:06d}_rgb.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self._write_png(f"{i:06d}_depth.png", units.astype(np.uint16))
        for kind, img in extra.items():
            self._write_png(f"{i:06d}_{kind}.png", img)

    def set_footholds(self, stamp: Sequence[float] | np.ndarray, foot: Sequence[str],
                      xyz: np.ndarray, *, stamp_ns: Sequence[int] | np.ndarray | None = None
                      ) -> None:
        """Footholds of the walk: (M,) stamps (s), M foot names, (M, 3) world points (m).

        ``stamp_ns``: the same stamps as integer nanoseconds (ROS header stamps), stored
        exactly as in ``add_frame``; each must agree with ``stamp`` within 1 us.
        """
        s = np.asarray(stamp, dtype=np.float64).reshape(-1)
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        names = [str(f) for f in foot]
        if not len(s) == len(names) == len(p):
            raise ValueError("footholds: stamp, foot and xyz differ in length")
        if any("," in f or "\n" in f for f in names):
            raise ValueError("foot names must not contain commas or newlines")
        if stamp_ns is None:
            texts = [_fmt(x) for x in s]
        else:
            ns = [int(x) for x in np.asarray(stamp_ns).reshape(-1)]
            if len(ns) != len(s) or any(abs(n / NS - x) > 1e-6
                                        for n, x in zip(ns, s, strict=True)):
                raise ValueError("footholds: stamp and stamp_ns disagree")
            texts = [_ns_to_text(n) for n in ns]
        self._footholds = (texts, np.array(names, dtype=str), p)

    def set_world(self, truth: WorldTruth) -> None:
        """Store the world's ground truth under world/."""
        folder = self.folder / "world"
        folder.mkdir(exist_ok=True)
        np.save(folder / "height.npy", np.ascontiguousarray(truth.height, dtype=np.float32),
                allow_pickle=False)
        for name, arr in (("hazard", truth.hazard), ("material", truth.material)):
            if not cv2.imwrite(str(folder / f"{name}.png"), np.ascontiguousarray(arr, np.uint8)):
                raise OSError(f"could not write {folder / name}.png")
        info = {"resolution": float(truth.resolution),
                "origin": [float(x) for x in truth.origin],
                "shape": list(truth.height.shape),
                "grid": "vertex (row j, column i) at x = origin[0] + i*resolution, "
                        "y = origin[1] + j*resolution; row 0 = smallest y",
                "material_names": {str(k): v for k, v in sorted(truth.material_names.items())},
                "hazard_classes": {str(int(k)): v for k, v in HAZARD_NAMES.items()}}
        (folder / "world.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n",
                                           encoding="utf-8")
        self._has["world"] = True

    def _write_png(self, name: str, img: np.ndarray) -> None:
        path = self.folder / "frames" / name
        if not cv2.imwrite(str(path), img):
            raise OSError(f"could not write {path}")

    def _finish(self) -> None:
        folder = self.folder
        with (folder / "poses.csv").open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(_POSE_COLUMNS)
            for i, (stamp, T) in enumerate(self._poses):
                w.writerow([str(i), stamp, *(_fmt(x) for x in T[:3, :].ravel())])
        stamps, names, p = self._footholds or ([], np.zeros(0, dtype=str), np.zeros((0, 3)))
        with (folder / "footholds.csv").open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(_FOOTHOLD_COLUMNS)
            for k, stamp in enumerate(stamps):
                w.writerow([stamp, names[k], *(_fmt(x) for x in p[k])])
        cam = {"model": "pinhole", "distortion": {"model": "none", "coeffs": []}, **self.camera,
               "width": self.width, "height": self.height,
               "K": [[float(x) for x in row] for row in self.K]}
        meta = {**self.meta, "format": FORMAT_NAME, "version": FORMAT_VERSION,
                "frames": len(self._poses), "camera": cam, "depth_scale": self.depth_scale,
                "depth_encoding": "16UC1",
                "ground_truth": {"frame_labels": self._has["label"],
                                 "frame_hazards": self._has["hazard"],
                                 "world": "world/" if self._has["world"] else None}}
        if self._has["hazard"]:
            meta["hazard_classes"] = {str(int(k)): v for k, v in HAZARD_NAMES.items()}
        (folder / "sortie.json").write_text(
            json.dumps(meta, indent=1, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")

