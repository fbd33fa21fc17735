"""ROS map_server / nav2 occupancy map files: an image plus a YAML file, read and written.

A file format of the grid type (no ROS installation or message involved), so it sits with
the other formats in ``anomalynav.data``; the map stage writes these files into its folder.

The semantics follow nav2's ``nav2_map_server/src/map_io.cpp`` (and ROS 1 map_server,
which agrees for everything written here):

- YAML keys: ``image`` (relative to the YAML file's folder unless absolute),
  ``resolution`` (m/cell), ``origin`` [x, y, yaw] of the lower-left pixel, ``negate``
  (0/1 or a bool), ``occupied_thresh``, ``free_thresh`` (both required) and ``mode``
  (``trinary`` by default, ``scale`` or ``raw``).
- Per pixel, ``shade`` = mean of the colour channels / max value (0 black .. 1 white; in
  trinary mode an alpha channel is averaged in, as nav2 does);
  ``occ = shade if negate else 1 - shade``.
- trinary: ``occ > occupied_thresh`` -> 100 (occupied), ``occ < free_thresh`` -> 0 (free),
  otherwise -1 (unknown). With nav2's default ``free_thresh`` 0.25 the usual unknown grey
  205 (occ = 0.196) would load as *free*, so maps written here use 0.196: 205 stays unknown.
- scale: a transparent pixel (alpha < max) -> unknown; occupied / free as trinary; in
  between ``rint(100 (occ - free) / (occupied - free))``.
- raw: the pixel value itself (``round(shade * 255)``, negate ignored as in nav2) if it is
  in 0..100, otherwise unknown (we write 255).
- The image's top row is the largest y: grid row ``H - 1 - y`` holds image row ``y``.

In memory a grid is ``OccupancyGrid``: (H, W) int8 values as nav_msgs/OccupancyGrid
(-1 unknown, 0 free .. 100 occupied) on a ``GridGeometry`` (row 0 = smallest y) and a yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from anomalynav.atomic import atomic_file
from anomalynav.data.grid import GridGeometry
from anomalynav.errors import InputError, check_regular

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "OccupancyGrid", "read_nav2_map", "write_nav2_map"]

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
#: Pixel values written in trinary mode (those of ROS map_saver).
PIXEL_FREE, PIXEL_OCCUPIED, PIXEL_UNKNOWN = 254, 0, 205
#: Thresholds written to the YAML files: 205 (occ 0.19608) is above free_thresh 0.196.
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
MODES = ("trinary", "scale", "raw")


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """An occupancy grid as nav_msgs/OccupancyGrid holds it.

    Attributes:
        data: (H, W) int8: -1 unknown, 0 free .. 100 occupied; row 0 = smallest y.
        grid: where the cells lie (origin = lower-left corner of cell (0, 0), metres).
        yaw: rotation of the grid about the origin, radians (the YAML origin's third value).
    """

    data: np.ndarray
    grid: GridGeometry
    yaw: float = 0.0

    @property
    def free(self) -> np.ndarray:
        """(H, W) bool: value 0."""
        return self.data == FREE

    @property
    def occupied(self) -> np.ndarray:
        """(H, W) bool: value 100."""
        return self.data == OCCUPIED

    @property
    def unknown(self) -> np.ndarray:
        """(H, W) bool: value -1."""
        return self.data == UNKNOWN


def _require(doc: dict[str, Any], key: str, path: Path) -> Any:
    if key not in doc:
        raise InputError(f"missing key {key!r} (nav2 requires it)", path)
    return doc[key]


def _number(value: Any, key: str, path: Path) -> float:
    if isinstance(value, bool):
        raise InputError(f"{key} must be a number, got {value!r}", path)
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{key} must be a number, got {value!r}", path) from None
    if not math.isfinite(out):
        raise InputError(f"{key} must be finite, got {value!r}", path)
    return out


def read_nav2_map(yaml_path: str | Path) -> OccupancyGrid:
    """Load a map_server / nav2 map (YAML + image) with nav2's semantics (module docstring).

    Raises InputError naming the file for a missing / malformed YAML key or image.
    """
    path = Path(yaml_path)
    check_regular(path, "map YAML")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"unreadable map YAML ({exc})", path) from None
    if not isinstance(doc, dict):
        raise InputError("a map YAML must be a mapping", path)
    image = str(_require(doc, "image", path))
    if not image:
        raise InputError("the image key is empty", path)
    resolution = _number(_require(doc, "resolution", path), "resolution", path)
    if resolution <= 0:
        raise InputError(f"resolution must be > 0, got {resolution}", path)
    origin = _require(doc, "origin", path)
    if not isinstance(origin, list | tuple) or len(origin) != 3:
        raise InputError(f"origin must be [x, y, yaw], got {origin!r}", path)
    ox, oy, yaw = (_number(v, "origin", path) for v in origin)
    occ_th = _number(_require(doc, "occupied_thresh", path), "occupied_thresh", path)
    free_th = _number(_require(doc, "free_thresh", path), "free_thresh", path)
    negate_raw = _require(doc, "negate", path)
    if isinstance(negate_raw, bool) or negate_raw in (0, 1):
        negate = bool(negate_raw)
    else:
        raise InputError(f"negate must be 0, 1, true or false, got {negate_raw!r}", path)
    mode = str(doc.get("mode", "trinary")).lower()
    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}", path)

    img_path = Path(image) if Path(image).is_absolute() else path.parent / image
    img = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("missing or unreadable map image", img_path)
    maxval = float(np.iinfo(img.dtype).max) if img.dtype.kind == "u" else 1.0
    px = img.astype(np.float64)
    if px.ndim == 2:
        colour, alpha = px, None
    elif px.shape[2] in (3, 4):
        colour = px[..., :3].mean(axis=2)
        alpha = px[..., 3] if px.shape[2] == 4 else None
    elif px.shape[2] == 2:  # grey + alpha
        colour, alpha = px[..., 0], px[..., 1]
    else:
        raise InputError(f"unsupported image with {px.shape[2]} channels", img_path)
    if mode == "trinary" and alpha is not None:
        # nav2 averages R, G, B (equal for grey images) and alpha.
        colour = (colour * 3 + alpha) / 4
    shade = colour / maxval
    occ = shade if negate else 1.0 - shade
    data = np.full(shade.shape, UNKNOWN, dtype=np.int8)
    if mode == "trinary":
        data[occ > occ_th] = OCCUPIED
        data[(occ < free_th) & ~(occ > occ_th)] = FREE
    elif mode == "scale":
        opaque = np.ones(shade.shape, bool) if alpha is None else alpha >= maxval
        mid = opaque & ~(occ > occ_th) & ~(occ < free_th)
        data[opaque & (occ > occ_th)] = OCCUPIED
        data[opaque & (occ < free_th) & ~(occ > occ_th)] = FREE
        data[mid] = np.rint((occ[mid] - free_th) / (occ_th - free_th) * 100.0).astype(np.int8)
    else:  # raw
        value = np.round(shade * 255.0)
        ok = (value >= 0) & (value <= 100)
        data[ok] = value[ok].astype(np.int8)
    return OccupancyGrid(data=data[::-1].copy(),
                         grid=GridGeometry((ox, oy), resolution, data.shape), yaw=yaw)


def write_nav2_map(yaml_path: str | Path, grid: OccupancyGrid, *, mode: str = "trinary",
                   image_format: str = "pgm") -> Path:
    """Write ``grid`` as a map_server / nav2 map: ``<stem>.<image_format>`` beside the YAML.

    trinary: 0 -> pixel 254 (free), 100 -> 0 (occupied), -1 -> 205 (unknown); other values
    are refused (threshold the grid first). raw: values 0..100 as pixel values, -1 -> 255.
    The YAML uses negate 0, occupied_thresh 0.65, free_thresh 0.196, so nav2 and ROS 1
    map_server read back exactly the same free / occupied / unknown cells. Each file is
    written atomically. Returns the YAML path.
    """
    if mode not in ("trinary", "raw"):
        raise InputError(f"write mode must be trinary or raw, got {mode!r}")
    data = np.asarray(grid.data)
    if data.ndim != 2 or data.dtype != np.int8:
        raise ValueError(f"grid data must be (H, W) int8, got {data.dtype} {data.shape}")
    path = Path(yaml_path)
    if mode == "trinary":
        bad = ~np.isin(data, (FREE, OCCUPIED, UNKNOWN))
        if bad.any():
            raise ValueError("a trinary map holds only -1, 0 and 100")
        img = np.full(data.shape, PIXEL_UNKNOWN, dtype=np.uint8)
        img[data == FREE] = PIXEL_FREE
        img[data == OCCUPIED] = PIXEL_OCCUPIED
    else:
        if ((data < -1) | (data > 100)).any():
            raise ValueError("a raw map holds -1 and 0..100")
        img = np.where(data < 0, 255, data).astype(np.uint8)
    img = np.ascontiguousarray(img[::-1])  # top row = largest y
    image_name = f"{path.stem}.{image_format}"
    with atomic_file(path.parent / image_name) as tmp:
        ok, buf = cv2.imencode(f".{image_format}", img)
        if not ok:
            raise OSError(f"could not encode {image_name}")
        tmp.write_bytes(buf.tobytes())
    ox, oy, yaw = (float(v) for v in (*grid.grid.origin, grid.yaw))
    text = (f"image: {image_name}\n"
            f"mode: {mode}\n"
            f"resolution: {float(grid.grid.resolution)!r}\n"
            f"origin: [{ox!r}, {oy!r}, {yaw!r}]\n"
            f"negate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\n"
            f"free_thresh: {FREE_THRESH}\n")
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
