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
an ``infer`` output and a ``map`` folder. Message building is ``anomalynav.ros.messages``'s.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from anomalynav.atomic import check_apart
from anomalynav.data.artifacts import (
    InferOutput,
    folder_kind,
    load_array,
    load_map,
    read_infer,
    recorded_sortie,
)
from anomalynav.data.grid import TraversabilityMap
from anomalynav.data.sortie import read_sortie
from anomalynav.errors import InputError
from anomalynav.pngfile import read_png
from anomalynav.ros import messages
from anomalynav.ros.bag import BagFormat, BagWriter

#: Default topics of ``export_results`` (override with its ``topics`` argument).
TOPICS: dict[str, str] = {
    "mask": "/anomalynav/anomaly_score",
    "overlay": "/anomalynav/overlay",
    "occupancy": "/anomalynav/traversability_grid",
    "grid_map": "/anomalynav/grid_map",
}


def occupancy_msg(ts: Any, stamp_ns: int, tmap: TraversabilityMap) -> Any:
    """nav_msgs/OccupancyGrid of a map: ``TraversabilityMap.cost_percent`` (round(100 (1 -
    P)), -1 unknown), row-major from cell (0, 0) at the grid's origin, in its frame."""
    g = tmap.grid
    return messages.occupancy_grid_msg(ts, stamp_ns, messages.frame_id(tmap.frame_id),
                                     tmap.cost_percent(), g.resolution, g.origin)


def grid_map_msg(ts: Any, stamp_ns: int, tmap: TraversabilityMap) -> Any:
    """grid_map_msgs/GridMap of a map: layers ``traversability`` (P, NaN unknown) and
    ``observation_count`` (float32)."""
    g = tmap.grid
    layers = {"traversability": tmap.prob.astype(np.float32),
              "observation_count": tmap.count.astype(np.float32)}
    return messages.grid_map_msg(ts, stamp_ns, messages.frame_id(tmap.frame_id), layers,
                               g.resolution, g.origin, basic_layers=["traversability"])


def _check_prob(tmap: TraversabilityMap) -> None:
    finite = tmap.prob[np.isfinite(tmap.prob)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise ValueError("grid prob must be in [0, 1] (NaN = unknown)")
    messages.frame_id(tmap.frame_id)


def export_results(out: Path, *, fmt: BagFormat, frame_id: str,
                   masks: Iterable[tuple[int, np.ndarray]] = (),
                   overlays: Iterable[tuple[int, np.ndarray]] = (),
                   grid: TraversabilityMap | None = None,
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
        grid: the map -> OccupancyGrid (``occupancy_msg``) + GridMap (``grid_map_msg``), in
            the map's ``frame_id``.
        grid_stamp_ns: the map's stamp; default: the last mask or overlay stamp.
        topics: overrides of ``TOPICS`` (keys mask, overlay, occupancy, grid_map).
    Returns:
        ``out``.
    """
    names = {**TOPICS, **(topics or {})}
    frame = messages.frame_id(frame_id)
    out = Path(out)
    if grid is not None:
        _check_prob(grid)
        if grid_stamp_ns is None and not (masks or overlays):
            raise ValueError("grid needs a stamp (export's grid_stamp_ns, or masks or "
                             "overlays to take the last stamp from)")
    last_stamp: int | None = None
    with BagWriter(out, fmt) as bag:
        ts = bag.ts
        for stamp, mask in masks:
            m = np.asarray(mask, dtype=np.float32)
            if m.ndim != 2:
                raise ValueError(f"a mask must be (H, W), got {m.shape}")
            bag.write(names["mask"], int(stamp), messages.image_msg(ts, int(stamp), frame, m,
                                                                  "32FC1"))
            last_stamp = max(int(stamp), last_stamp if last_stamp is not None else int(stamp))
        for stamp, overlay in overlays:
            o = np.asarray(overlay)
            if o.ndim != 3 or o.shape[2] != 3 or o.dtype != np.uint8:
                raise ValueError(f"an overlay must be (H, W, 3) uint8, got {o.dtype} {o.shape}")
            bag.write(names["overlay"], int(stamp), messages.image_msg(ts, int(stamp), frame, o,
                                                                     "rgb8"))
            last_stamp = max(int(stamp), last_stamp if last_stamp is not None else int(stamp))
        if grid is not None:
            stamp = grid_stamp_ns if grid_stamp_ns is not None else last_stamp
            if stamp is None:
                raise ValueError("grid needs a stamp (export's grid_stamp_ns)")
            bag.write(names["occupancy"], int(stamp), occupancy_msg(ts, int(stamp), grid))
            bag.write(names["grid_map"], int(stamp), grid_map_msg(ts, int(stamp), grid))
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
        kind = folder_kind(path)
        if kind is None:
            raise InputError("not an infer output (infer.json) or a map folder (map.json)",
                             path)
        if kind in found:
            raise InputError(f"two {kind} folders given ({found[kind]} and this one); "
                             "export one of each at most", path)
        found[kind] = path
    return found.get("infer"), found.get("map")


def _sources(infer_dir: Path | None, map_dir: Path | None, sortie: str | Path | None
             ) -> tuple[InferOutput | None, TraversabilityMap | None, Path]:
    """The infer output and map read, and the sortie they came from (``sortie``, else the
    one they record: both the same one)."""
    infer = read_infer(infer_dir) if infer_dir else None
    recorded = infer.sortie if infer is not None else None
    tmap = load_map(map_dir) if map_dir else None
    map_sortie = (recorded_sortie(tmap.meta.get("sortie"), map_dir / "map.json")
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
    return infer, tmap, src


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
    if not inputs:
        raise InputError("nothing to export: give an infer output and/or a map folder")
    infer_dir, map_dir = _classify([Path(p) for p in inputs])
    infer, tmap, src = _sources(infer_dir, map_dir, sortie)
    _check_bag_out(Path(out), {"infer folder": infer_dir, "map folder": map_dir, "sortie": src})
    s = read_sortie(src)
    camera = s.meta.get("camera")
    cam = (camera_frame or (camera.get("frame_id") if isinstance(camera, dict) else None)
           or DEFAULT_CAMERA_FRAME)
    frames = infer.frames(s) if infer is not None else []
    shape = (s.height, s.width)
    with_overlay = ([(int(s.stamps_ns[f.position]), f.overlay) for f in frames
                     if f.overlay is not None] if overlays else [])
    bar = tqdm(total=len(frames) + len(with_overlay), disable=not progress or not frames,
               unit="msg", desc="export", dynamic_ncols=True)

    def masks() -> Iterator[tuple[int, np.ndarray]]:
        for f in frames:
            yield int(s.stamps_ns[f.position]), load_array(f.scores, np.float32, shape)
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
