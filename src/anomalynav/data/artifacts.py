"""The folders the stages hand on: infer, map and plan; how each is read and checked.

One writer and one reader per folder. The infer folder's writer is here (``InferWriter``);
the map and plan folders also hold figures and nav2 maps, so their writers are their stages'
(``anomalynav.pipeline.mapping.save_map``, ``anomalynav.pipeline.planning.save_plan``:
the layers above this one draw the figures) and use the formats and checks defined here.

infer folder (``anomalynav infer``; ``InferWriter`` / ``read_infer``)::

    scores/<frame>.npy     (H, W) float32 anomaly score per pixel, NaN = unknown
                           (np.load(path, allow_pickle=False)); <frame> = 6-digit number
    overlays/<frame>.png   Fig. 4-style overlay: red anomalous, green traversable,
                           grey hatched unknown
    infer.json             the sortie, the model (``ModelRecord``: its threshold and what the
                           map's probability ramp and range need), the overlay threshold,
                           geometry, per-frame shares, pixel metrics when labelled

map folder (``pipeline.mapping.save_map`` / ``load_map``)::

    map.png        for people: P(traversable) colour map (red = anomalous, green =
                   traversable), unknown grey, axes in metres
    prob.npy       (H, W) float32 P(traversable), NaN = unknown      (lossless)
    count.npy      (H, W) int32 frames that observed each cell      (lossless)
    map.json       resolution, origin, shape, frame id, conventions, how it was made, the
                   decision rule and calibration (and error rates against world truth)
    calibration.png  reliability diagram and the foothold cells' P with the decision levels
    nav2.yaml      ROS map_server / nav2 map, mode trinary: free (254) = P >= free_p,
    nav2.pgm         occupied (0) = P < occupied_p, unknown (205) otherwise / unseen;
                     free_thresh 0.196 so that 205 reloads as unknown (FACTS.md §6)
    nav2_cost.yaml ROS map_server / nav2 map, mode raw: cell value round(100 (1 - P))
    nav2_cost.pgm    (0 = surely traversable .. 100 = surely anomalous), 255 = unknown

plan files (``pipeline.planning.save_plan`` / ``read_path_csv``): ``path.csv`` (header
``x,y``, world metres), ``plan.json``, ``plan.png``.

Every reader checks what it returns, once: a damaged, truncated or inconsistent file is an
InputError naming it, so later stages can trust the artifact.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from anomalynav.atomic import atomic_dir, check_replaceable
from anomalynav.data.grid import GridGeometry, PlannedPath, TraversabilityMap
from anomalynav.data.sortie import Sortie, read_sortie
from anomalynav.errors import InputError, check_regular
from anomalynav.jsonfile import finite_number, read_json_object

__all__ = ["INFER_FORMAT", "MAP_FORMAT", "MAX_CELLS", "PLAN_FILES", "PLAN_FORMAT", "InferFrame",
           "InferOutput", "InferWriter", "ModelRecord", "ScoreMaps", "check_infer_out",
           "check_map_out", "check_plan_out", "folder_kind", "load_array", "load_map",
           "map_description", "path_csv", "plan_description", "read_infer", "read_path_csv",
           "read_score_maps", "recorded_sortie"]

INFER_FORMAT = "anomalynav.infer"
INFER_VERSION = 1
MAP_FORMAT = "anomalynav.map"
MAP_VERSION = 1
PLAN_FORMAT = "anomalynav.plan"
#: Most cells a map may have (e.g. 500 x 500 m at 0.1 m): 16 bytes each while fusing, 32 in
#: its figure; a finer resolution over a larger area is refused rather than run out of memory.
MAX_CELLS = 25_000_000


def folder_kind(path: str | Path) -> str | None:
    """``"infer"`` or ``"map"`` for a folder holding infer.json or map.json, else None."""
    path = Path(path)
    return ("infer" if (path / "infer.json").is_file() else
            "map" if (path / "map.json").is_file() else None)


def recorded_sortie(value: Any, path: Path) -> str | None:
    """A sortie an artifact records: absent (None) or a non-empty string, else InputError
    naming ``path``."""
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise InputError(f"the recorded sortie must be a folder name, got {value!r}", path)
    return value


def load_array(path: str | Path, dtype: type[np.generic], shape: tuple[int, ...]
               ) -> np.ndarray:
    """A .npy of exactly ``dtype`` and ``shape`` (checked before its data is read, so a
    damaged header cannot ask for any amount of memory); InputError naming it otherwise."""
    path = Path(path)
    try:
        mapped = np.load(path, mmap_mode="r", allow_pickle=False)
        if mapped.shape != shape or mapped.dtype != dtype:
            raise InputError(f"expected {np.dtype(dtype).name} {shape}, found {mapped.dtype} "
                             f"{mapped.shape}", path)
        return np.array(mapped)
    except FileNotFoundError:
        raise InputError("missing", path) from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"unreadable or truncated array ({exc})", path) from None


# --------------------------------------------------------------------------------------------
# infer folder
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ModelRecord:
    """What the stages after ``infer`` need of the model that scored: no network, numbers.

    Attributes:
        method, modalities: the detector's (e.g. ``"nvp-fixed"``, ``"RGB+G+N"``).
        run: the model folder it was loaded from, None for a model in memory.
        threshold: the model's anomaly threshold ``Detector.threshold_`` (score units).
        score_quantiles: held-out positive score quantiles (``"q50"``, ``"q95"``) that set
            the map's probability ramp; empty for models saved without them.
        centre_depth_q99: 99th percentile (metres) of the training patches' centre depth,
            the map's default range; None for models that do not record it.
    """

    method: str
    modalities: str
    run: str | None
    threshold: float
    score_quantiles: dict[str, float]
    centre_depth_q99: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The ``model`` object of infer.json."""
        return {"method": self.method, "modalities": self.modalities, "run": self.run,
                "threshold": self.threshold, "score_quantiles": dict(self.score_quantiles),
                "centre_depth_m_q99": self.centre_depth_q99}

    @classmethod
    def from_json(cls, obj: Any, path: Path) -> ModelRecord | None:
        """The record of an infer.json ``model`` object; None if it has no threshold (an
        infer output of an older anomalynav); InputError naming ``path`` if malformed."""
        if not isinstance(obj, dict):
            raise InputError("the recorded model must be a JSON object", path)
        if "threshold" not in obj:
            return None
        for key in ("method", "modalities"):
            if not isinstance(obj.get(key), str):
                raise InputError(f"the recorded model's {key} must be a string", path)
        run = obj.get("run")
        if run is not None and not isinstance(run, str):
            raise InputError(f"the recorded model's run must be a folder name, got {run!r}",
                             path)
        quantiles = obj.get("score_quantiles") or {}
        if not isinstance(quantiles, dict):
            raise InputError("score_quantiles must be a JSON object", path)
        depth = obj.get("centre_depth_m_q99")
        if depth is not None and finite_number(depth, "centre_depth_m_q99", path) <= 0:
            raise InputError(f"centre_depth_m_q99 must be a positive depth (m), got {depth!r}",
                             path)
        return cls(method=obj["method"], modalities=obj["modalities"], run=run,
                   threshold=finite_number(obj["threshold"], "threshold", path),
                   score_quantiles={str(k): finite_number(v, "score_quantiles", path)
                                    for k, v in quantiles.items()},
                   centre_depth_q99=(None if depth is None else
                                     finite_number(depth, "centre_depth_m_q99", path)))


@dataclass(frozen=True, eq=False)
class ScoreMaps:
    """Score maps of one sortie with the record of the model that scored them: what
    ``build_map`` fuses, from memory (``pipeline.infer.score_maps``) or an infer folder
    (``InferOutput.score_maps``).

    Attributes:
        sortie: the scored sortie (its depth, poses and K place each pixel).
        model: the scoring model's record (threshold, ramp quantiles, range).
        maps: (frame number, (H, W) float32 scores, NaN = unknown), in frame order;
            iterated once.
    """

    sortie: Sortie
    model: ModelRecord
    maps: Iterable[tuple[int, np.ndarray]]


def check_infer_out(out: str | Path, sortie: str | Path) -> None:
    """Refuse to replace anything but an earlier infer output (``atomic_dir`` replaces it
    whole), or an output that is, lies in or holds the ``sortie``."""
    check_replaceable(out, "infer.json", INFER_FORMAT, "an infer output", source=sortie)


class InferWriter:
    """Writes one infer folder, frame by frame, into the temporary folder of ``atomic_dir``.

    Use ``InferWriter.open(out, overlays)``: the folder appears complete, with infer.json,
    or not at all.
    """

    def __init__(self, tmp: Path, overlays: bool) -> None:
        self.tmp = tmp
        self.overlays = overlays
        (tmp / "scores").mkdir()
        if overlays:
            (tmp / "overlays").mkdir()

    @classmethod
    @contextmanager
    def open(cls, out: str | Path, overlays: bool) -> Iterator[InferWriter]:
        """A writer into a temporary folder renamed to ``out`` when the block succeeds."""
        with atomic_dir(Path(out)) as tmp:
            yield cls(tmp, overlays)

    def add(self, frame: int, scores: np.ndarray, overlay: np.ndarray | None) -> None:
        """One frame: (H, W) float32 scores stored exactly, (H, W, 3) uint8 R,G,B overlay."""
        name = f"{frame:06d}"
        np.save(self.tmp / "scores" / f"{name}.npy", scores, allow_pickle=False)
        if self.overlays and overlay is not None:
            path = self.tmp / "overlays" / f"{name}.png"
            if not cv2.imwrite(str(path), cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {path}")

    def finish(self, summary: dict[str, Any]) -> None:
        """Write infer.json (``summary`` with the format name and version first)."""
        info = {"format": INFER_FORMAT, "version": INFER_VERSION, **summary}
        (self.tmp / "infer.json").write_text(json.dumps(info, indent=1, allow_nan=False)
                                             + "\n", encoding="utf-8")


@dataclass(frozen=True)
class InferFrame:
    """One scored frame of an infer folder: its position in the sortie, number and files."""

    position: int
    frame: int
    scores: Path
    overlay: Path | None


@dataclass(frozen=True)
class InferOutput:
    """An infer folder, read by ``read_infer``.

    Attributes:
        root: the folder.
        info: infer.json.
        sortie: the sortie it records (None if none).
        model: what it records of the model (None for infer outputs of older versions).
    """

    root: Path
    info: dict[str, Any]
    sortie: str | None
    model: ModelRecord | None

    def frames(self, sortie: Sortie) -> list[InferFrame]:
        """The scored frames in frame order, each found in ``sortie``; InputError if one is
        not there, if one infer.json lists has no score map, or if there are none."""
        position = {int(k): i for i, k in enumerate(sortie.indices)}
        frames = []
        for npy in sorted((self.root / "scores").glob("*.npy")):
            try:
                i = position[int(npy.stem)]
            except (ValueError, KeyError):
                raise InputError(f"frame {npy.stem} is not in the sortie {sortie.root}", npy
                                 ) from None
            png = self.root / "overlays" / f"{npy.stem}.png"
            frames.append(InferFrame(i, int(npy.stem), npy, png if png.is_file() else None))
        if not frames:
            raise InputError("no score maps (scores/*.npy)", self.root)
        have = {f.frame for f in frames}
        listed = self.info.get("frames")
        for record in listed if isinstance(listed, list) else []:
            n = record.get("frame") if isinstance(record, dict) else None
            if type(n) is int and n not in have:
                raise InputError("missing, although infer.json lists the frame",
                                 self.root / "scores" / f"{n:06d}.npy")
        return frames

    def score_maps(self, sortie: Sortie) -> Iterator[tuple[int, np.ndarray]]:
        """(frame number, (H, W) float32 scores) in frame order, each checked to be float32
        of the sortie's image size."""
        shape = (sortie.height, sortie.width)
        for f in self.frames(sortie):
            yield f.frame, load_array(f.scores, np.float32, shape)


def read_infer(folder: str | Path) -> InferOutput:
    """Read an infer folder's description (infer.json); InputError naming what is wrong."""
    root = Path(folder)
    path = root / "infer.json"
    if not path.is_file():
        raise InputError("not an infer output (no infer.json)", root)
    info = read_json_object(path, what="infer description")
    if info.get("format") != INFER_FORMAT:
        raise InputError(f"not an {INFER_FORMAT!r} description", path)
    model = info.get("model")
    return InferOutput(root=root, info=info, sortie=recorded_sortie(info.get("sortie"), path),
                       model=None if model is None else ModelRecord.from_json(model, path))


def read_score_maps(folder: str | Path) -> ScoreMaps:
    """The score maps of an infer folder with its sortie (the recorded one, opened) and model
    record, for ``build_map``; the maps are read one at a time as they are iterated."""
    out = read_infer(folder)
    path = out.root / "infer.json"
    if out.model is None:
        raise InputError("the infer output records no model threshold (written by an older "
                         "anomalynav): map from the run and the sortie, or infer again", path)
    if out.sortie is None:
        raise InputError("the infer output records no sortie", path)
    if not (Path(out.sortie) / "sortie.json").is_file():
        raise InputError(f"the sortie it records, {out.sortie}, is not there (moved or "
                         "renamed?)", path)
    sortie = read_sortie(out.sortie)
    return ScoreMaps(sortie=sortie, model=out.model, maps=out.score_maps(sortie))


# --------------------------------------------------------------------------------------------
# map folder
# --------------------------------------------------------------------------------------------

def check_map_out(out: str | Path, sortie: str | Path | None = None) -> None:
    """Refuse an output folder that is not absent, empty or an earlier map folder, or that
    is, lies in or holds the ``sortie`` the map is made from."""
    check_replaceable(out, "map.json", MAP_FORMAT, "a map folder", source=sortie)


def map_description(tmap: TraversabilityMap, free_p: float, occupied_p: float) -> str:
    """The text of a map folder's ``map.json``: geometry, conventions, the nav2 thresholds
    (``free_p``, ``occupied_p``) and ``tmap.meta``."""
    origin = [float(tmap.origin[0]), float(tmap.origin[1])]
    info = {"format": MAP_FORMAT, "version": MAP_VERSION,
            "resolution": tmap.resolution, "origin": origin,
            "shape": list(tmap.shape), "frame_id": tmap.frame_id,
            "grid": "prob[j, i] covers x in [origin_x + i*res, origin_x + (i+1)*res), "
                    "y in [origin_y + j*res, ...); row 0 = smallest y; origin = lower-left "
                    "corner of cell (0, 0)",
            "prob": "P(traversable), float32, NaN = unknown (never observed)",
            "count": "frames that observed the cell, int32",
            "nav2": {"trinary": {"yaml": "nav2.yaml", "free_p": free_p,
                                 "occupied_p": occupied_p},
                     "raw": {"yaml": "nav2_cost.yaml",
                             "value": "round(100 * (1 - P)), 255 unknown"}},
            "known_cells": int(tmap.known.sum()), "meta": tmap.meta}
    return json.dumps(info, indent=1, allow_nan=False, default=_json_default) + "\n"


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _read_map_json(path: Path) -> dict[str, Any]:
    """map.json checked for everything ``load_map`` uses; InputError naming it otherwise."""
    info = read_json_object(path, what="map description")
    if info.get("format") != MAP_FORMAT:
        raise InputError(f"not a map description (format is not {MAP_FORMAT!r})", path)
    if info.get("version") != MAP_VERSION:
        raise InputError(f"map format version {info.get('version')!r} is not the "
                         f"{MAP_VERSION} this anomalynav reads", path)
    if not finite_number(info.get("resolution"), "resolution", path) > 0:
        raise InputError(f"resolution must be > 0, got {info['resolution']!r}", path)
    origin = info.get("origin")
    if not isinstance(origin, list) or len(origin) != 2:
        raise InputError(f"origin must be [x, y], got {origin!r}", path)
    for v in origin:
        finite_number(v, "origin", path)
    shape = info.get("shape")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(type(v) is int and v >= 1 for v in shape)):
        raise InputError(f"shape must be [rows, columns] of positive integers, got {shape!r}",
                         path)
    if shape[0] * shape[1] > MAX_CELLS:
        raise InputError(f"shape {shape} has more than {MAX_CELLS:,} cells", path)
    frame_id = info.setdefault("frame_id", "odom")
    if not isinstance(frame_id, str) or not frame_id:
        raise InputError(f"frame_id must be a non-empty string, got {frame_id!r}", path)
    if not isinstance(info.setdefault("meta", {}), dict):
        raise InputError("meta must be a JSON object", path)
    return info


def _check_values(prob: np.ndarray, count: np.ndarray, out: Path) -> None:
    """P(traversable) in [0, 1] or NaN (unknown), observation counts >= 0."""
    bad = ~(np.isnan(prob) | ((prob >= 0) & (prob <= 1)))
    if bad.any():
        raise InputError(f"P(traversable) must be in [0, 1] or NaN (unknown), found "
                         f"{float(prob[bad][0])!r}", out / "prob.npy")
    if (count < 0).any():
        raise InputError(f"observation counts must be >= 0, found {count.min()}",
                         out / "count.npy")


def load_map(out_dir: str | Path) -> TraversabilityMap:
    """Read a map folder written by ``save_map`` (prob.npy, count.npy, map.json).

    Everything is checked here, once: any damaged, truncated or inconsistent file is an
    InputError naming it, so the planner and the exporters can trust the map.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError("map folder does not exist" if not out.exists()
                         else "not a map folder (not a folder)", out)
    jpath = out / "map.json"
    if not jpath.is_file():
        hint = " (this is an infer output)" if (out / "infer.json").is_file() else ""
        raise InputError(f"not a map folder (no map.json){hint}", out)
    info = _read_map_json(jpath)
    shape = (info["shape"][0], info["shape"][1])
    prob = load_array(out / "prob.npy", np.float32, shape)
    count = load_array(out / "count.npy", np.int32, shape)
    _check_values(prob, count, out)
    grid = GridGeometry((float(info["origin"][0]), float(info["origin"][1])),
                        float(info["resolution"]), shape)
    return TraversabilityMap(prob=prob, count=count, grid=grid, frame_id=info["frame_id"],
                             meta=dict(info["meta"]))


# --------------------------------------------------------------------------------------------
# plan files
# --------------------------------------------------------------------------------------------

#: The files ``pipeline.planning.save_plan`` writes; ``plan.json`` marks them as a plan's.
PLAN_FILES = ("path.csv", "plan.json", "plan.png")


def check_plan_out(out: Path) -> None:
    """Refuse a plan folder whose plan files would overwrite something that is not a plan."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", out)
    present = [name for name in PLAN_FILES if (out / name).exists()]
    if not present:
        return
    try:
        fmt = read_json_object(out / "plan.json", what="plan description").get("format")
    except InputError:
        fmt = None
    if fmt != PLAN_FORMAT:
        raise InputError(f"holds {', '.join(present)} that are not an earlier plan's; "
                         "refusing to replace them", out)


def path_csv(path: PlannedPath) -> str:
    """``path.csv`` text: header ``x,y``, one waypoint per line, exact floats."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["x", "y"])
    for x, y in path.xy:
        w.writerow([repr(float(x)), repr(float(y))])
    return buf.getvalue()


def plan_description(path: PlannedPath, frame_id: str) -> str:
    """The text of ``plan.json``: format, the map's frame, length, cost and how it was
    planned."""
    info = {"format": PLAN_FORMAT, "version": 1, "frame_id": frame_id,
            "length_m": path.length, "cost": path.cost, "waypoints": len(path.xy),
            "params": path.params}
    return json.dumps(info, indent=1, allow_nan=False) + "\n"


def read_path_csv(csv_path: str | Path) -> np.ndarray:
    """(N, 2) float64 world waypoints of a ``path.csv``."""
    p = Path(csv_path)
    check_regular(p, "path CSV")
    try:
        rows = list(csv.reader(p.read_text(encoding="utf-8").splitlines()))
        if not rows or rows[0] != ["x", "y"]:
            raise InputError("expected header x,y", p)
        return np.array([[float(a), float(b)] for a, b in rows[1:]], dtype=np.float64)
    except (OSError, ValueError, csv.Error) as exc:
        raise InputError(f"unreadable path CSV ({exc})", p) from None
