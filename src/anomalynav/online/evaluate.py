"""Pixel AUROC over walking time, for judging online learning on a sortie whose condition
changes (``bench_online``, the demo's online section).

A stream's result is kept per frame as the (traversable, untraversable) scores of its
labelled pixels within the map's range (``FusionParams``: 0.3-4 m, what the robot acts on;
every 2nd row and column); AUROC is taken over windows of frames. Labels are read here,
after scoring, never by the learner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from anomalynav.data.sortie import LABEL_TRAVERSABLE, LABEL_UNTRAVERSABLE, Frame, Sortie
from anomalynav.metrics import evaluate_scores
from anomalynav.models.inputs import ScoringModel
from anomalynav.online.learner import OnlineLearner
from anomalynav.online.stream import stream_sortie
from anomalynav.pipeline.infer import infer_frames
from anomalynav.pipeline.mapping import FusionParams

__all__ = ["TOLERANCE", "PerFrame", "StreamPixels", "auroc_curves", "condition_spans",
           "labelled_pixels", "learner_pixels", "model_pixels", "recovery", "window_auroc"]

#: Within this much AUROC of the reference model counts as recovered (issue 16).
TOLERANCE = 0.02
#: Frame position -> (traversable, untraversable) float64 scores of its labelled pixels.
PerFrame = dict[int, tuple[np.ndarray, np.ndarray]]
_RANGE = FusionParams()


def labelled_pixels(scores: np.ndarray, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """(traversable, untraversable) finite scores of a frame's labelled pixels within the
    map's depth range, every 2nd row and column."""
    if frame.label is None:
        raise ValueError(f"frame {frame.index} has no label image")
    s, lab, d = scores[::2, ::2], frame.label[::2, ::2], frame.depth[::2, ::2]
    ok = np.isfinite(s) & (d >= _RANGE.min_range_m) & (d <= _RANGE.max_range_m)
    return (s[ok & (lab == LABEL_TRAVERSABLE)].astype(np.float64),
            s[ok & (lab == LABEL_UNTRAVERSABLE)].astype(np.float64))


def model_pixels(det: ScoringModel, sortie: Sortie, frames: Sequence[int] | None = None,
                 progress: bool = False) -> PerFrame:
    """Labelled pixels of a fixed model's score maps (``infer_frames``), per frame."""
    return {i: labelled_pixels(s, f) for i, f, s
            in infer_frames(det, sortie, frames=frames, progress=progress)}


@dataclass(frozen=True, eq=False)
class StreamPixels:
    """A learner's stream over a sortie: labelled pixels per frame as streamed, each
    frame's wall time (scoring + update) and how many updates refitted the model."""

    pixels: PerFrame
    seconds: list[float]
    refits: int


def learner_pixels(learner: OnlineLearner, sortie: Sortie) -> StreamPixels:
    """Stream ``sortie`` through ``learner`` (``stream_sortie``) and keep what is judged."""
    pixels: PerFrame = {}
    seconds: list[float] = []
    refits = 0
    for s in stream_sortie(learner, sortie):
        pixels[s.position] = labelled_pixels(s.scores, s.frame)
        seconds.append(s.seconds)
        refits += s.update is not None and s.update.refit
    return StreamPixels(pixels, seconds, refits)


def window_auroc(per_frame: PerFrame, frames: range) -> float | None:
    """AUROC of the pooled pixels of ``frames`` (None: a class is missing)."""
    pos = [per_frame[i][0] for i in frames if i in per_frame]
    neg = [per_frame[i][1] for i in frames if i in per_frame]
    if not pos or not sum(map(len, pos)) or not sum(map(len, neg)):
        return None
    return evaluate_scores(np.concatenate(pos), np.concatenate(neg))["auroc"]


def condition_spans(sortie: Sortie) -> list[dict[str, Any]]:
    """The sortie's condition spans (``simulate --condition a,b,...``), or one span."""
    return sortie.meta.get("conditions") or [
        {"condition": sortie.meta.get("condition", "unknown"), "first_frame": 0,
         "last_frame": len(sortie) - 1}]


def auroc_curves(streams: dict[str, PerFrame], stamps: np.ndarray, window: int
                 ) -> dict[str, list[tuple[float, float]]]:
    """Per stream: (seconds from the first frame to a window's last frame, its AUROC) for
    consecutive windows of ``window`` frames."""
    n = len(stamps)
    return {name: [(float(stamps[min(s + window, n) - 1] - stamps[0]), a)
                   for s in range(0, n, window)
                   if (a := window_auroc(per, range(s, min(s + window, n)))) is not None]
            for name, per in streams.items()}


def _within(streams: dict[str, PerFrame], name: str, reference: str, frames: range
            ) -> bool | None:
    """Whether ``name``'s AUROC on ``frames`` is within ``TOLERANCE`` of ``reference``'s."""
    a = window_auroc(streams[name], frames)
    r = window_auroc(streams[reference], frames)
    return None if a is None or r is None else a >= r - TOLERANCE


def recovery(streams: dict[str, PerFrame], spans: list[dict[str, Any]], stamps: np.ndarray,
             window: int, reference: str) -> list[dict[str, Any]]:
    """Per span: each stream's AUROC over it and, for every other stream, the seconds of
    walking from the span's start to the end of the first window that is within
    ``TOLERANCE`` of ``reference`` and after which no window falls below it
    (``<name>_within_after_s``; None: never). A window without both classes counts as
    neither."""
    out = []
    for span in spans:
        first, last = span["first_frame"], span["last_frame"]
        rec: dict[str, Any] = {"condition": span["condition"], "frames": [first, last]}
        for name, per_frame in streams.items():
            rec[name] = window_auroc(per_frame, range(first, last + 1))
        windows = [range(s, min(s + window, last + 1)) for s in range(first, last + 1, window)]
        for name in streams:
            if name == reference:
                continue
            ok = [_within(streams, name, reference, w) for w in windows]
            since = next((k for k in range(len(ok))
                          if ok[k] is True and all(v is not False for v in ok[k:])), None)
            rec[f"{name}_within_after_s"] = (None if since is None else
                                             float(stamps[windows[since][-1]] - stamps[first]))
        out.append(rec)
    return out
