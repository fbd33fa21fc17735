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
with the log when both are played. Message building is ``anomalynav.data.rosbag``'s.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.data import rosbag
from anomalynav.data.rosbag import BagFormat, BagWriter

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
    ``anomalynav.mapping.TraversabilityMap``); checks shapes and values.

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
    """Write masks, overlays and a map to a new bag.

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
    masks, overlays = list(masks), list(overlays)
    if grid_stamp_ns is None and (masks or overlays):
        grid_stamp_ns = max(int(s) for s, _ in (*masks, *overlays))
    g = None if grid is None else as_grid(grid, grid_stamp_ns)
    with BagWriter(out, fmt) as bag:
        ts = bag.ts
        for stamp, mask in masks:
            m = np.asarray(mask, dtype=np.float32)
            if m.ndim != 2:
                raise ValueError(f"a mask must be (H, W), got {m.shape}")
            bag.write(names["mask"], int(stamp), rosbag.image_msg(ts, int(stamp), frame, m,
                                                                  "32FC1"))
        for stamp, overlay in overlays:
            o = np.asarray(overlay)
            if o.ndim != 3 or o.shape[2] != 3 or o.dtype != np.uint8:
                raise ValueError(f"an overlay must be (H, W, 3) uint8, got {o.dtype} {o.shape}")
            bag.write(names["overlay"], int(stamp), rosbag.image_msg(ts, int(stamp), frame, o,
                                                                     "rgb8"))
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
