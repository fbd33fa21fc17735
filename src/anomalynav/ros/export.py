"""Results back to bags: anomaly masks, overlays and the fused map for RViz, Foxglove, nav2.

``export_results`` takes plain arrays (it does not depend on the mapping code) and writes a
new ROS1 ``.bag``, ROS2 sqlite3 bag or MCAP with:

- ``sensor_msgs/Image`` 32FC1: the anomaly score map of each frame (higher = more
  anomalous; NaN where there is no score), in the camera frame, at the frame's stamp;
- ``sensor_msgs/Image`` rgb8: a colour overlay of each frame;
- ``nav_msgs/OccupancyGrid``: the map, occupancy = round(100 (1 - p)), -1 unknown;
- ``grid_map_msgs/GridMap``: layers ``traversability`` (p, NaN unknown) and
  ``observation_count``.

Use the frames and stamps of the input log (the sortie keeps both), so the results line up
with the log when both are played. ``export_folders`` (``anomalynav export``) does that for
an ``infer`` output and a ``map`` folder. Message building is ``anomalynav.ros.rosbag``'s.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from tqdm import tqdm

from anomalynav.atomic import check_apart
from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json_object
from anomalynav.pngfile import read_png
from anomalynav.ros import rosbag
from anomalynav.ros.rosbag import BagFormat, BagWriter

if TYPE_CHECKING:
    from anomalynav.data.sortie import Sortie

#: Default topics of ``export_results`` (override with its ``topics`` argument).
TOPICS: dict[str, str] = {
    "mask": "/anomalynav/anomaly_score",
    "overlay": "/anomalynav/overlay",
    "occupancy": "/anomalynav/traversability_grid",
    "grid_map": "/anomalynav/grid_map",
}


@dataclass(frozen=True)
class GridResult:
    """A fused traversability map on a regular grid.

    Attributes:
        prob: (H, W) float32 probability that the cell is traversable, in [0, 1]; NaN unknown.
        count: (H, W) int number of observations (frames) fused into the cell.
        resolution: cell side in metres.
        origin: (x, y) of the lower-left corner of cell (0, 0) in ``frame_id``; row r,
            column c is the cell centred at x = origin x + (c + 0.5) res,
            y = origin y + (r + 0.5) res (row 0 = smallest y, as in nav_msgs/OccupancyGrid).
        frame_id: the map frame (the sortie's odometry frame).
        stamp_ns: stamp of the map messages (int ns), e.g. the last frame's.
    """

    prob: np.ndarray
    count: np.ndarray
    resolution: float
    origin: tuple[float, float]
    frame_id: str
    stamp_ns: int


def as_grid(grid: Any, stamp_ns: int | None = None) -> GridResult:
    """A GridResult from a GridResult, a dict or any object with its fields (e.g.
    ``anomalynav.pipeline.mapping.TraversabilityMap``); checks shapes and values.

    The stamp is the grid's ``stamp_ns``, else its ``stamp`` (float seconds), else
    ``stamp_ns``; ``frame_id`` defaults to ``"odom"`` only if the object has none.
    """
    def get(name: str) -> Any:
        if isinstance(grid, Mapping):
            return grid.get(name)
        return getattr(grid, name, None)

    stamp = get("stamp_ns")
    if stamp is None and get("stamp") is not None:
        stamp = round(float(get("stamp")) * 1e9)
    if stamp is None:
        stamp = stamp_ns
    prob = np.asarray(get("prob"), dtype=np.float32)
    count = np.asarray(get("count"))
    if prob.ndim != 2 or count.shape != prob.shape:
        raise ValueError(f"grid prob and count must be (H, W) of one shape, got {prob.shape}, "
                         f"{count.shape}")
    finite = prob[np.isfinite(prob)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise ValueError("grid prob must be in [0, 1] (NaN = unknown)")
    res = float(get("resolution"))
    origin = tuple(float(v) for v in np.asarray(get("origin"), dtype=np.float64).reshape(-1))
    if not res > 0 or len(origin) < 2:
        raise ValueError("grid needs resolution > 0 and origin (x, y)")
    frame = str(get("frame_id") or "")
    if not frame or stamp is None:
        raise ValueError("grid needs frame_id and a stamp (stamp_ns, or export's grid_stamp_ns)")
    return GridResult(prob=prob, count=count, resolution=res, origin=(origin[0], origin[1]),
                      frame_id=rosbag.frame_id(frame), stamp_ns=int(stamp))


def occupancy_from_probability(prob: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """(H, W) traversable probability -> int8 occupancy: round(100 (1 - p)) in 0..100, -1
    where p is NaN or (with ``count``) the cell was never observed."""
    prob = np.asarray(prob, dtype=np.float64)
    unknown = ~np.isfinite(prob)
    if count is not None:
        unknown |= np.asarray(count) <= 0
    occ = np.rint(100.0 * (1.0 - np.clip(np.where(unknown, 0.0, prob), 0.0, 1.0)))
    return np.where(unknown, -1, occ).astype(np.int8)


def export_results(out: Path, *, fmt: BagFormat, frame_id: str,
                   masks: Iterable[tuple[int, np.ndarray]] = (),
                   overlays: Iterable[tuple[int, np.ndarray]] = (),
                   grid: GridResult | Mapping[str, Any] | Any | None = None,
                   grid_stamp_ns: int | None = None,
                   topics: Mapping[str, str] | None = None) -> Path:
    """Write masks, overlays and a map to a new bag, streaming (one frame in memory at a time).

    Args:
        out: the bag to create: a ``.bag`` file (ros1), a folder (ros2; mcap) or a ``.mcap``
            file (mcap). An existing path is refused (InputError); the bag is written under a
            temporary name beside it and renamed when complete.
        fmt: ``"ros1"``, ``"ros2"`` (sqlite3) or ``"mcap"``.
        frame_id: the camera optical frame of the masks and overlays.
        masks: (stamp ns, (H, W) float32 anomaly score map) per frame -> 32FC1 images.
        overlays: (stamp ns, (H, W, 3) uint8 R,G,B) per frame -> rgb8 images.
        grid: a GridResult, or a dict / object with its fields (a
            ``mapping.TraversabilityMap`` works) -> OccupancyGrid + GridMap.
        grid_stamp_ns: the map's stamp when ``grid`` has none; default: the last mask or
            overlay stamp.
        topics: overrides of ``TOPICS`` (keys mask, overlay, occupancy, grid_map).
    Returns:
        ``out``.
    """
    names = {**TOPICS, **(topics or {})}
    frame = rosbag.frame_id(frame_id)
    out = Path(out)
    g = None
    if grid is not None:
        try:
            g = as_grid(grid, grid_stamp_ns)
        except ValueError:
            if grid_stamp_ns is not None or not (masks or overlays):
                raise  # otherwise retried below with the last frame's stamp
    last_stamp: int | None = None
    with BagWriter(out, fmt) as bag:
        ts = bag.ts
        for stamp, mask in masks:
            m = np.asarray(mask, dtype=np.float32)
            if m.ndim != 2:
                raise ValueError(f"a mask must be (H, W), got {m.shape}")
            bag.write(names["mask"], int(stamp), rosbag.image_msg(ts, int(stamp), frame, m,
                                                                  "32FC1"))
            last_stamp = max(int(stamp), last_stamp if last_stamp is not None else int(stamp))
        for stamp, overlay in overlays:
            o = np.asarray(overlay)
            if o.ndim != 3 or o.shape[2] != 3 or o.dtype != np.uint8:
                raise ValueError(f"an overlay must be (H, W, 3) uint8, got {o.dtype} {o.shape}")
            bag.write(names["overlay"], int(stamp), rosbag.image_msg(ts, int(stamp), frame, o,
                                                                     "rgb8"))
            last_stamp = max(int(stamp), last_stamp if last_stamp is not None else int(stamp))
        if grid is not None and g is None:
            g = as_grid(grid, last_stamp)
        if g is not None:
            occ = occupancy_from_probability(g.prob, g.count)
            bag.write(names["occupancy"], g.stamp_ns, rosbag.occupancy_grid_msg(
                ts, g.stamp_ns, g.frame_id, occ, g.resolution, g.origin))
            layers = {"traversability": g.prob.astype(np.float32),
                      "observation_count": g.count.astype(np.float32)}
            bag.write(names["grid_map"], g.stamp_ns, rosbag.grid_map_msg(
                ts, g.stamp_ns, g.frame_id, layers, g.resolution, g.origin,
                basic_layers=["traversability"]))
    return out


# --------------------------------------------------------------------------------------------
# anomalynav export: infer and map folders -> one bag
# --------------------------------------------------------------------------------------------

#: The camera frame written when the sortie names none (simulated sorties).
DEFAULT_CAMERA_FRAME = "camera_color_optical_frame"


def bag_format_of(out: Path) -> BagFormat:
    """The bag kind a path asks for: ``.bag`` -> ros1, ``.mcap`` -> mcap, else a ROS2 folder
    (sqlite3)."""
    suffix = Path(out).suffix.lower()
    return "ros1" if suffix == ".bag" else "mcap" if suffix == ".mcap" else "ros2"


def _recorded_sortie(path: Path) -> str | None:
    """The sortie an infer.json records (None if it records none)."""
    info = read_json_object(path, what="infer description")
    if info.get("format") != "anomalynav.infer":
        raise InputError("not an 'anomalynav.infer' description", path)
    return _sortie_field(info.get("sortie"), path)


def _sortie_field(value: Any, path: Path) -> str | None:
    """A recorded sortie: absent (None) or a non-empty string, else InputError naming ``path``."""
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise InputError(f"the recorded sortie must be a folder name, got {value!r}", path)
    return value


def _check_bag_out(out: Path, inputs: Mapping[str, Path | None]) -> None:
    """Refuse a bag that would be, lie in or hold an input folder (named by role): writing
    that folder again (a new map, a new infer run) would delete the bag, or the reverse."""
    for what, folder in inputs.items():
        if folder is not None:
            check_apart(out, folder, what)


def _classify(inputs: Sequence[Path]) -> tuple[Path | None, Path | None]:
    """(infer folder, map folder) among ``inputs``; at most one of each."""
    found: dict[str, Path] = {}
    for path in inputs:
        path = Path(path)
        kind = ("infer" if (path / "infer.json").is_file() else
                "map" if (path / "map.json").is_file() else None)
        if kind is None:
            raise InputError("not an infer output (infer.json) or a map folder (map.json)",
                             path)
        if kind in found:
            raise InputError(f"two {kind} folders given ({found[kind]} and this one); "
                             "export one of each at most", path)
        found[kind] = path
    return found.get("infer"), found.get("map")


def _frames(folder: Path, sortie: Sortie) -> list[tuple[int, Path, Path | None]]:
    """(stamp ns, scores .npy, overlay .png or None) per scored frame of an infer folder."""
    position = {int(k): i for i, k in enumerate(sortie.indices)}
    frames = []
    for npy in sorted((folder / "scores").glob("*.npy")):
        try:
            i = position[int(npy.stem)]
        except (ValueError, KeyError):
            raise InputError(f"frame {npy.stem} is not in the sortie {sortie.root}", npy
                             ) from None
        png = folder / "overlays" / f"{npy.stem}.png"
        frames.append((int(sortie.stamps_ns[i]), npy, png if png.is_file() else None))
    if not frames:
        raise InputError("no score maps (scores/*.npy)", folder)
    return frames


def _load_overlay(path: Path, shape: tuple[int, int]) -> np.ndarray:
    bgr = read_png(path, cv2.IMREAD_COLOR, what="overlay")
    if bgr.shape[:2] != shape:
        raise InputError(f"unreadable overlay or not {shape[1]}x{shape[0]}", path)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def export_folders(inputs: Sequence[str | Path], out: str | Path, *,
                   fmt: BagFormat | None = None, sortie: str | Path | None = None,
                   camera_frame: str | None = None, overlays: bool = True,
                   topics: Mapping[str, str] | None = None, progress: bool = True
                   ) -> dict[str, Any]:
    """Export an ``infer`` output and/or a ``map`` folder to one new bag (``anomalynav export``).

    Stamps are the sortie's exact image stamps (``Sortie.stamps_ns``); the masks' frame is
    the sortie's camera frame (the ingested camera_info's), the map's its own frame_id;
    the map is stamped with the last exported frame (or the sortie's last frame).

    Args:
        inputs: one infer folder, one map folder, or one of each.
        out: the bag to create (``bag_format_of`` picks the kind unless ``fmt`` is given).
        fmt: ``"ros1"``, ``"ros2"`` or ``"mcap"``.
        sortie: the sortie the results came from; default: the one infer.json / map.json
            records.
        camera_frame: override of the masks' frame id.
        overlays: also write the overlay images (if the infer folder has them).
        topics: overrides of ``TOPICS``.
        progress: tqdm bar over the frames.
    Returns:
        A summary: output, format, sortie, frames, overlays written, whether a map was.
    """
    from anomalynav.data.sortie import read_sortie
    from anomalynav.pipeline.mapping import load_array, load_map

    if not inputs:
        raise InputError("nothing to export: give an infer output and/or a map folder")
    infer_dir, map_dir = _classify([Path(p) for p in inputs])
    recorded = _recorded_sortie(infer_dir / "infer.json") if infer_dir else None
    tmap = load_map(map_dir) if map_dir else None
    map_sortie = (_sortie_field(tmap.meta.get("sortie"), map_dir / "map.json")
                  if map_dir and tmap is not None else None)
    if sortie is None and recorded and map_sortie and (
            Path(recorded).resolve() != Path(map_sortie).resolve()):
        raise InputError(f"the map was made from {map_sortie}, the masks from {recorded}; "
                         "export results of one sortie together", map_dir)
    recorded = recorded or map_sortie
    src = Path(sortie) if sortie is not None else Path(recorded) if recorded else None
    if src is None:
        raise InputError("the map records no sortie; give --sortie", map_dir)
    if not (src / "sortie.json").is_file():
        hint = "" if sortie is not None else " (recorded by the input; give --sortie)"
        raise InputError(f"no sortie here{hint}", src)
    _check_bag_out(Path(out), {"infer folder": infer_dir, "map folder": map_dir, "sortie": src})
    s = read_sortie(src)
    camera = s.meta.get("camera")
    cam = (camera_frame or (camera.get("frame_id") if isinstance(camera, dict) else None)
           or DEFAULT_CAMERA_FRAME)
    frames = _frames(infer_dir, s) if infer_dir else []
    shape = (s.height, s.width)
    with_overlay = [(st, png) for st, _, png in frames if png is not None] if overlays else []
    bar = tqdm(total=len(frames) + len(with_overlay), disable=not progress or not frames,
               unit="msg", desc="export", dynamic_ncols=True)

    def masks() -> Iterator[tuple[int, np.ndarray]]:
        for stamp, npy, _ in frames:
            yield stamp, load_array(npy, np.float32, shape)
            bar.update(1)

    def overlay_images() -> Iterator[tuple[int, np.ndarray]]:
        for stamp, png in with_overlay:
            yield stamp, _load_overlay(png, shape)
            bar.update(1)

    fmt = fmt or bag_format_of(Path(out))
    try:
        export_results(Path(out), fmt=fmt, frame_id=cam, masks=masks(),
                       overlays=overlay_images(), grid=tmap,
                       grid_stamp_ns=None if frames else int(s.stamps_ns[-1]), topics=topics)
    finally:
        bar.close()
    return {"out": str(out), "format": fmt, "sortie": str(src), "camera_frame": cam,
            "frames": len(frames), "overlays": len(with_overlay), "map": tmap is not None,
            "topics": {**TOPICS, **(topics or {})}}
