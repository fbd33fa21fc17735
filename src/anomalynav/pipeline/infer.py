"""The infer stage: dense anomaly maps of a sortie's frames, overlays, pixel metrics.

Every frame is turned into the network input by the model's own pre-processing
(``Detector.frame_input``, from model.json) and scored by ``Detector.score_image``: one
dense pass of the model (``AnomalyModel.score_cells``; the fast paths live next to each
network in ``anomalynav.models``), the cells placed at their patch centres and upsampled to
pixels (``anomalynav.models.cells``). Pixels without a full 32x32 patch around them are NaN:
unknown. Pixels the caller marks invalid (no depth) are NaN too: unknown, never traversable.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from anomalynav.atomic import check_apart
from anomalynav.data.artifacts import (
    INFER_FORMAT,
    INFER_VERSION,
    InferWriter,
    ModelRecord,
    ScoreMaps,
    check_infer_out,
)
from anomalynav.data.sortie import (
    HAZARD_NAMES,
    LABEL_TRAVERSABLE,
    LABEL_UNTRAVERSABLE,
    Frame,
    Hazard,
    Sortie,
    read_sortie,
)
from anomalynav.deploy.runtime import load_model
from anomalynav.errors import InputError
from anomalynav.metrics import (
    class_key,
    evaluate_by_class,
    evaluate_by_depth,
    evaluate_scores,
)
from anomalynav.models.cells import PATCH, STRIDE
from anomalynav.models.inputs import ScoringModel, checked_cell_step

__all__ = ["PixelEvaluation", "check_labelled", "evaluate_pixels", "infer_frames",
           "infer_sortie", "model_record", "overlay", "score_maps"]


# --------------------------------------------------------------------------------------------
# Frames of a sortie
# --------------------------------------------------------------------------------------------

def _frame_mask(frame: Frame, stack_valid: np.ndarray, valid_from: str) -> np.ndarray:
    depth_ok = np.isfinite(frame.depth) & (frame.depth > 0)
    if valid_from == "depth":
        return depth_ok
    if valid_from == "modalities":
        return depth_ok & stack_valid
    raise InputError(f"valid_from must be 'depth' or 'modalities', got {valid_from!r}")


def _check_every(every: object, path: Path | None = None) -> None:
    """InputError unless ``every`` (take every n-th frame) is a positive integer."""
    if not isinstance(every, int) or every < 1:
        raise InputError(f"every must be a positive integer, got {every!r}", path)


def infer_frames(det: ScoringModel, sortie: Sortie, *, every: int = 1, cell_step: int = 1,
                 frames: Sequence[int] | None = None, valid_from: str = "depth",
                 progress: bool = False) -> Iterator[tuple[int, Frame, np.ndarray]]:
    """Dense score maps of a sortie's frames, in memory: yields (position, frame, scores).

    Args:
        det: a fitted model, torch or ONNX (its recorded pre-processing makes the stack).
        sortie: an open sortie (``read_sortie``).
        every: take every n-th frame (positions 0, n, 2n, ...), unless ``frames`` is given.
        cell_step: score every n-th cell along each axis and interpolate the rest
            (``Detector.score_image``; an ONNX model scores as it was exported).
        frames: explicit frame positions (0-based) instead.
        valid_from: ``"depth"`` (default): pixels without depth are unknown (NaN);
            ``"modalities"``: also pixels where a requested modality is invalid (e.g. no
            FALS normal at a depth edge).
        progress: tqdm bar.
    Yields:
        position, the frame, and its (H, W) float32 score map (higher = more anomalous,
        NaN = unknown; ``Detector.score_image``).
    """
    from tqdm import tqdm

    _check_every(every)
    checked_cell_step(cell_step)
    positions = list(range(0, len(sortie), every)) if frames is None else [int(i) for i in
                                                                           frames]

    def load(i: int) -> tuple[int, Frame, np.ndarray, np.ndarray]:
        frame = sortie.frame(i)
        stack, valid = det.frame_input(frame.rgb, frame.depth, sortie.K,
                                       frame.T_world_camera[:3, :3])
        return i, frame, stack, _frame_mask(frame, valid, valid_from)

    # One reader thread prepares the next frame (PNG decoding, FALS: GIL released) while the
    # network scores the current one.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: list[Future[tuple[int, Frame, np.ndarray, np.ndarray]]] = []
        it = iter(positions)
        nxt = next(it, None)
        if nxt is not None:
            pending.append(pool.submit(load, nxt))
        bar = tqdm(total=len(positions), desc="infer", unit="frame", disable=not progress)
        try:
            while pending:
                i, frame, stack, mask = pending.pop().result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(pool.submit(load, nxt))
                yield i, frame, det.score_image(stack, mask, cell_step=cell_step)
                bar.update()
        finally:
            bar.close()
            for fut in pending:
                fut.cancel()


# --------------------------------------------------------------------------------------------
# Overlays (paper Fig. 4)
# --------------------------------------------------------------------------------------------

_RED = np.array([230, 30, 30], dtype=np.float32)
_GREEN = np.array([30, 200, 60], dtype=np.float32)


def overlay(rgb: np.ndarray, scores: np.ndarray, threshold: float, alpha: float = 0.45
            ) -> np.ndarray:
    """Fig. 4-style overlay: (H, W, 3) uint8 R,G,B.

    Red: anomalous (score > threshold); green: traversable; unknown (NaN) desaturated and
    hatched with dark diagonal lines.
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    known = np.isfinite(scores)
    anomalous = known & (scores > threshold)
    out = rgb.copy()
    out[anomalous] = (1 - alpha) * rgb[anomalous] + alpha * _RED
    trav = known & ~anomalous
    out[trav] = (1 - alpha) * rgb[trav] + alpha * _GREEN
    grey = rgb[~known].mean(axis=-1, keepdims=True) * 0.6 + 60
    out[~known] = grey
    v, u = np.indices(scores.shape)
    hatch = ~known & (((u + v) % 10) < 2)
    out[hatch] = 40
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Pixel-level evaluation against ground-truth labels
# --------------------------------------------------------------------------------------------

class PixelEvaluation:
    """Accumulates per-pixel scores and ground truth over frames; ``result()`` gives metrics.

    Only pixels labelled traversable (1) or untraversable (2) with a finite score count
    (unknown / no return and unscored pixels are left out). Pixels are taken on a regular
    grid of step ``stride`` (deterministic subsampling; 2 keeps a quarter). With a
    ``threshold`` (the model's) every metric also gives the rates at it; with each frame's
    depth, the metrics per depth band (``evaluate_by_depth``) too.
    """

    def __init__(self, stride: int = 2, threshold: float | None = None) -> None:
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.stride = stride
        self.threshold = threshold
        self._scores: list[np.ndarray] = []
        self._hazard: list[np.ndarray] = []
        self._depth: list[np.ndarray] = []
        self._labelled: dict[int, int] = {}
        self._scored: dict[int, int] = {}
        self.n_frames = 0

    def add(self, scores: np.ndarray, label: np.ndarray, hazard: np.ndarray | None = None,
            depth: np.ndarray | None = None) -> None:
        """One frame: (H, W) float scores (NaN = unknown), uint8 label, optional hazard and
        float32 depth (m; without it the frame's pixels go to the "no depth" band)."""
        s = self.stride
        sc = np.asarray(scores)[::s, ::s]
        lab = np.asarray(label)[::s, ::s]
        if hazard is None:
            hz = np.where(lab == LABEL_TRAVERSABLE, Hazard.NONE, 254).astype(np.int32)
        else:
            hz = np.asarray(hazard)[::s, ::s].astype(np.int32)
        labelled = (lab == LABEL_TRAVERSABLE) | (lab == LABEL_UNTRAVERSABLE)
        keep = labelled & np.isfinite(sc)
        for cls, n in zip(*np.unique(hz[labelled], return_counts=True), strict=True):
            self._labelled[int(cls)] = self._labelled.get(int(cls), 0) + int(n)
        for cls, n in zip(*np.unique(hz[keep], return_counts=True), strict=True):
            self._scored[int(cls)] = self._scored.get(int(cls), 0) + int(n)
        self._scores.append(sc[keep].astype(np.float64))
        self._hazard.append(hz[keep])
        self._depth.append(np.zeros(int(keep.sum()), np.float32) if depth is None
                           else np.asarray(depth, dtype=np.float32)[::s, ::s][keep])
        self.n_frames += 1

    def result(self) -> dict[str, Any]:
        """Overall, per-hazard-class and per-depth-band metrics (traversable = positive).

        Returns a dict: ``overall`` (all untraversable vs traversable), ``per_class``
        (hazard class name -> that class vs all traversable), ``by_depth`` (depth band name
        -> metrics within it), ``coverage`` (class name -> share of its labelled pixels that
        got a finite score), ``threshold``, ``n_frames``, ``stride``. Each metrics record is
        ``evaluate_scores``' (with the rates at ``threshold`` when it is set), or None
        where a class is missing.
        """
        scores = np.concatenate(self._scores) if self._scores else np.zeros(0)
        hazard = np.concatenate(self._hazard) if self._hazard else np.zeros(0, np.int32)
        depth = np.concatenate(self._depth) if self._depth else np.zeros(0, np.float32)
        is_pos = hazard == Hazard.NONE
        pos = scores[is_pos]
        neg_mask = ~is_pos

        def metrics(neg: np.ndarray) -> dict[str, Any] | None:
            if pos.size == 0 or neg.size == 0:
                return None
            return evaluate_scores(pos, neg, self.threshold)

        names = {**HAZARD_NAMES, 254: "untraversable"}
        per_class = evaluate_by_class(pos, scores[neg_mask], hazard[neg_mask], names,
                                      self.threshold)
        coverage = {class_key(c, names): self._scored.get(c, 0) / n
                    for c, n in sorted(self._labelled.items())}
        return {"overall": metrics(scores[neg_mask]), "per_class": per_class,
                "by_depth": evaluate_by_depth(pos, scores[neg_mask], depth[is_pos],
                                              depth[neg_mask], self.threshold),
                "coverage": coverage, "threshold": self.threshold,
                "n_frames": self.n_frames, "stride": self.stride}


def evaluate_pixels(det: ScoringModel | str | os.PathLike[str], sortie_path: str | Path | Sortie, *,
                    every: int = 1, stride: int = 2, valid_from: str = "depth",
                    progress: bool = False) -> dict[str, Any]:
    """Pixel-level AUROC and TPR@5%FPR of a detector on a sortie with ground-truth labels.

    Every ``every``-th frame is scored densely (``infer_frames``); see ``PixelEvaluation``
    for which pixels count. Raises InputError if the sortie has no label images.
    (``infer_sortie`` computes the same metrics while it writes, without scoring again.)
    """
    det = _detector(det)
    sortie = _sortie(sortie_path)
    ev = PixelEvaluation(stride, float(det.threshold_))
    for _, frame, scores in infer_frames(det, sortie, every=every, valid_from=valid_from,
                                         progress=progress):
        if frame.label is None:
            raise InputError("the sortie has no ground-truth label images", sortie.root)
        ev.add(scores, frame.label, frame.hazard, frame.depth)
    return ev.result()


# --------------------------------------------------------------------------------------------
# The infer stage
# --------------------------------------------------------------------------------------------

def _detector(det: ScoringModel | str | os.PathLike[str]) -> ScoringModel:
    """A fitted model as given, or loaded from a run folder or an exported .onnx file."""
    return load_model(det) if isinstance(det, (str, os.PathLike)) else det


def model_record(det: ScoringModel, run: str | Path | None = None) -> ModelRecord:
    """What the stages after infer need of a fitted detector (``ModelRecord``): its
    threshold, held-out score quantiles (the map's ramp) and training depths (its range)."""
    q = det.threshold_info_.get("score_quantiles") or {}
    depth_q = (getattr(det, "train_summary_", None) or {}).get("centre_depth_m") or {}
    return ModelRecord(method=det.method_.name, modalities=str(det.modalities_),
                       run=None if run is None else str(run), threshold=float(det.threshold_),
                       score_quantiles={k: float(q[k]) for k in ("q50", "q95") if k in q},
                       centre_depth_q99=float(depth_q["q99"]) if "q99" in depth_q else None)


def score_maps(model: ScoringModel | str | os.PathLike[str], sortie_path: str | Path | Sortie, *,
               every: int = 1, progress: bool = False) -> ScoreMaps:
    """Score maps of a sortie computed on demand (``infer_frames``), for ``build_map``.

    ``model``: a fitted model, its run folder or an exported .onnx file; ``sortie_path``:
    a sortie folder or an open Sortie. The maps are produced lazily, one frame at a time,
    when the result's ``maps`` is iterated (once).
    """
    det = _detector(model)
    sortie = _sortie(sortie_path)
    _check_every(every, sortie.root)
    run = model if isinstance(model, str | os.PathLike) else None
    maps = ((frame.index, scores) for _, frame, scores
            in infer_frames(det, sortie, every=every, progress=progress))
    return ScoreMaps(sortie=sortie, model=model_record(det, run), maps=maps)


def _sortie(sortie: str | Path | Sortie) -> Sortie:
    """The sortie given, or read from the folder given (the callers take either)."""
    return sortie if isinstance(sortie, Sortie) else read_sortie(sortie)


def check_labelled(sortie: Sortie, every: int) -> None:
    """InputError naming the first label image missing among the frames ``infer_sortie``
    would score with ``every`` (``--evaluate`` needs them all), before anything is written."""
    _check_every(every)
    for i in range(0, len(sortie), every):
        path = sortie.frame_path(i, "label")
        if not path.is_file():
            raise InputError("missing: --evaluate needs the ground-truth label image of "
                             "every frame scored", path)


def _threshold(det: ScoringModel, threshold: float | None) -> tuple[float, dict[str, Any]]:
    """The overlay threshold and where it came from: the model's, or the user's."""
    if threshold is None:
        return float(det.threshold_), {"source": "model", **det.threshold_info_}
    if not math.isfinite(float(threshold)):
        raise InputError(f"threshold must be a finite number, got {threshold!r}")
    return float(threshold), {"source": "user"}


def _shares(position: int, frame: Frame, scores: np.ndarray, thr: float) -> dict[str, Any]:
    """Shares of a frame's pixels that are anomalous, traversable and unknown."""
    known = np.isfinite(scores)
    n = scores.size
    return {"position": position, "frame": frame.index, "stamp": frame.stamp,
            "anomalous": float((known & (scores > thr)).sum() / n),
            "traversable": float((known & (scores <= thr)).sum() / n),
            "unknown": float((~known).sum() / n)}


def _geometry(cell_step: int) -> dict[str, Any]:
    """How score-map pixels relate to the network's cells (recorded in infer.json)."""
    return {"stride_px": STRIDE, "receptive_field_px": PATCH, "cell_step": cell_step,
            "cell_centre": "cell (i, j) at pixel (u, v) = (4j + 16, 4i + 16)",
            "upsampling": "bilinear between cell centres",
            "unknown": "NaN: no full 32x32 patch, or no depth"}


def infer_sortie(run_dir: str | Path | ScoringModel, sortie_path: str | Path | Sortie,
                 out: str | Path, *,
                 threshold: float | None = None, every: int = 1, cell_step: int = 1,
                 overlays: bool = True, progress: bool = True) -> dict[str, Any]:
    """Score every frame of a sortie densely and write an infer folder (``infer``).

    The folder (``anomalynav.data.artifacts``: score maps, overlays, infer.json) is written
    atomically; an existing one is replaced only if it is an earlier infer output. Pixel
    metrics against ground-truth labels are computed from the same score maps when every
    frame has labels (``pixel_metrics``; None otherwise): nothing is scored twice.

    Args:
        run_dir: a model folder (``Detector.save``), an exported .onnx file or a fitted
            model (``ScoringModel``).
        sortie_path: the sortie folder, or the sortie read from it (``read_sortie``).
        out: output folder.
        threshold: anomaly threshold for the overlays; default the model's ``threshold_``
            (a quantile of held-out positive scores, recorded in model.json).
        every: score every n-th frame.
        cell_step: score every n-th cell and interpolate (``infer_frames``; recorded in
            infer.json's ``geometry``). Pixels without depth are unknown (NaN).
        overlays: also write the overlay PNGs.
        progress: tqdm bar.
    Returns:
        The summary written to ``infer.json``.
    """
    checked_cell_step(cell_step)
    det = _detector(run_dir)
    out = Path(out)
    sortie = _sortie(sortie_path)
    check_infer_out(out, sortie.root)
    if isinstance(run_dir, str | os.PathLike):
        check_apart(out, run_dir, "model", inside_ok=True)
    thr, source = _threshold(det, threshold)
    ev = PixelEvaluation(threshold=float(det.threshold_))  # the model's, as it acts on a map
    per_frame = []
    has_labels = True
    t0 = time.perf_counter()
    with InferWriter.open(out, overlays) as writer:
        for i, frame, scores in infer_frames(det, sortie, every=every, cell_step=cell_step,
                                             progress=progress):
            writer.add(frame.index, scores, overlay(frame.rgb, scores, thr) if overlays
                       else None)
            per_frame.append(_shares(i, frame, scores, thr))
            if frame.label is not None and has_labels:
                ev.add(scores, frame.label, frame.hazard, frame.depth)
            else:
                has_labels = False
        run = run_dir if isinstance(run_dir, str | os.PathLike) else None
        summary = {
            "model": model_record(det, run).to_json(), "sortie": str(sortie.root.resolve()),
            "threshold": {"value": thr, **source}, "geometry": _geometry(cell_step),
            "score": "higher = more anomalous", "frames": per_frame,
            "seconds": time.perf_counter() - t0,
            "pixel_metrics": ev.result() if has_labels and per_frame else None}
        writer.finish(summary)
    return {"format": INFER_FORMAT, "version": INFER_VERSION, **summary}
