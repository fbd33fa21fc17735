"""``online_sortie``: a sortie replayed as a stream through the ``OnlineLearner``; the
``anomalynav online`` stage.

Frames arrive in time order. Each is scored with the model as it stands (that score map is
what the robot would have acted on), then the touchdowns since the previous frame teach
it. The output is an infer folder (``anomalynav.data.artifacts``: ``map``, ``plan`` and
the ROS export read it unchanged) plus::

    updates.jsonl        one line per frame whose touchdowns gave rows (frame, footholds,
                         views, pool sizes, refit or not, threshold, seconds)
    model/               the model as it stands after the last frame (a gauss run folder)

``infer.json`` records the final model (threshold, held-out score quantiles, the starting
model's training depths), per-frame wall times and thresholds and, when the sortie has
label images, pixel metrics of the scores as streamed. ``map`` calibrates every frame's
scores with the final model's record, although earlier frames were scored by earlier
Gaussians: the gauss score keeps its units as the model refits (a squared Mahalanobis
distance), so this is close, not exact.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from anomalynav.data.artifacts import InferWriter, check_infer_out
from anomalynav.data.sortie import Frame, Sortie, read_sortie
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector
from anomalynav.online.learner import OnlineLearner, OnlineSettings, Update
from anomalynav.pipeline.infer import PixelEvaluation, model_record, overlay

__all__ = ["StreamedFrame", "online_sortie", "stream_sortie"]


@dataclass(frozen=True, eq=False)
class StreamedFrame:
    """One frame of the stream: its position, the frame, its scores as streamed, the
    threshold of the model that scored it (None: no model yet), the update its touchdowns
    made (None: none) and the wall time of both."""

    position: int
    frame: Frame
    scores: np.ndarray
    threshold: float | None
    update: Update | None
    seconds: float


def stream_sortie(learner: OnlineLearner, sortie: Sortie) -> Iterator[StreamedFrame]:
    """Replay ``sortie`` through ``learner``: score each frame, then learn from the
    touchdowns in (previous frame's stamp, this frame's stamp]."""
    feet = sortie.footholds
    order = np.argsort(feet.stamp, kind="stable")
    sorted_stamps = feet.stamp[order]
    done = 0
    for i in range(len(sortie)):
        frame = sortie.frame(i)
        t0 = time.perf_counter()
        scores = learner.score_frame(frame.stamp, frame.rgb, frame.depth, frame.T_world_camera)
        threshold = learner.threshold if learner.ready else None
        end = int(np.searchsorted(sorted_stamps, frame.stamp, side="right"))
        new = order[done:end]
        done = end
        update = learner.learn(feet.xyz[new], feet.stamp[new], new) if len(new) else None
        yield StreamedFrame(i, frame, scores, threshold, update, time.perf_counter() - t0)


def _frame_record(s: StreamedFrame) -> dict[str, Any]:
    """infer.json's record of one frame: wall time, threshold and its pixels' shares."""
    thr = s.threshold
    known = np.isfinite(s.scores)
    n = s.scores.size
    out = {"position": s.position, "frame": s.frame.index, "stamp": s.frame.stamp,
           "seconds": round(s.seconds, 6), "threshold": thr,
           "unknown": float((~known).sum() / n)}
    if thr is not None:
        out["anomalous"] = float((known & (s.scores > thr)).sum() / n)
        out["traversable"] = float((known & (s.scores <= thr)).sum() / n)
    return out


def online_sortie(base: Detector | None, sortie_path: str | Path, out: str | Path, *,
                  settings: OnlineSettings | None = None, modalities: str = "RGB+G+N",
                  overlays: bool = True, progress: bool = True) -> dict[str, Any]:
    """Learn online over a sortie and write the infer folder (see the module docstring).

    Args:
        base: a fitted gauss detector to adapt, or None to learn from scratch.
        sortie_path: the sortie folder; out: the output folder (replaces only an earlier
            infer output).
        settings: the learner's ``OnlineSettings`` (None: the defaults); modalities: from
            scratch only.
        overlays: also write overlay PNGs (at each frame's threshold as it stood).
        progress: tqdm bar with frames/s and the number of updates.
    Returns:
        The summary written to ``infer.json``.
    """
    sortie_path, out = Path(sortie_path), Path(out)
    sortie = read_sortie(sortie_path)
    check_infer_out(out, sortie_path)
    if len(sortie.footholds) == 0:
        raise InputError("the sortie has no footholds: there is nothing to learn from",
                         sortie_path)
    learner = OnlineLearner(base, sortie.K, sortie.width, sortie.height,
                            settings or OnlineSettings(), modalities)
    ev = PixelEvaluation()
    per_frame, updates, has_labels = [], [], True
    t0 = time.perf_counter()
    with InferWriter.open(out, overlays) as writer:
        bar = tqdm(total=len(sortie), desc="online", unit="frame", disable=not progress)
        for s in stream_sortie(learner, sortie):
            writer.add(s.frame.index, s.scores, overlay(s.frame.rgb, s.scores, s.threshold)
                       if overlays and s.threshold is not None and s.frame.rgb is not None
                       else None)
            per_frame.append(_frame_record(s))
            if s.update is not None:
                updates.append(s.update.to_json())
            if s.frame.label is not None and has_labels:
                ev.add(s.scores, s.frame.label, s.frame.hazard, s.frame.depth)
            else:
                has_labels = False
            bar.update()
            bar.set_postfix(updates=len(updates))  # frames whose touchdowns gave rows
        bar.close()
        final = learner.detector()
        final.save(writer.tmp / "model")
        refits = sum(u["refit"] for u in updates)
        (writer.tmp / "updates.jsonl").write_text(
            "".join(json.dumps(u) + "\n" for u in updates), encoding="utf-8")
        summary = {
            "model": model_record(final, out / "model").to_json(),
            "sortie": str(sortie_path.resolve()),
            "threshold": {"value": final.threshold_, "source": "online model, final"},
            "online": {"start": "from scratch" if base is None else "adapted",
                       "settings": learner.settings_json(), "updates": len(updates),
                       "refits": refits},
            "score": "higher = more anomalous", "frames": per_frame,
            "seconds": time.perf_counter() - t0,
            "pixel_metrics": ev.result() if has_labels and per_frame else None}
        writer.finish(summary)
    return summary

