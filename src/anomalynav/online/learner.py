"""``OnlineLearner``: score a stream of frames with the current model and learn from every
new touchdown, within a fixed memory.

Per frame (``score_frame``): the model's pre-processing makes the stack, the gauss head's
patch statistics give a feature row per cell, the current Gaussian scores them (the dense
map, as ``Detector.score_image`` would) and the frame is remembered (``RecentFrames``).
Per batch of touchdowns (``learn``): the remembered frames that saw each foothold before it
was stepped on (``candidate_views`` and ``visibility``, the rules ``extract`` applies, and
its ``ViewCap``) give positive rows, read at the cell nearest the foothold's pixel (2 px
off the patch ``extract`` would cut at most, 3 where the grid is clipped at an edge);
every ``heldout_every``-th foothold's rows are held out for the threshold; the Gaussian is
refitted on the pool (``online.gaussian``).

Labels are never read: what the learner knows of the ground comes only from footholds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from anomalynav.data.modalities import ModalitySet, Preprocessing
from anomalynav.errors import InputError
from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.cells import CENTRE_OFFSET, STRIDE
from anomalynav.models.detector import SCORE_QUANTILES, Detector, FittedState
from anomalynav.models.gauss import GaussHead, patch_statistics
from anomalynav.models.inputs import frame_scores
from anomalynav.models.methods import method_spec
from anomalynav.online.gaussian import Gaussian, blend, fit_rows, from_head, set_head
from anomalynav.online.memory import FrameMemory, RecentFrames, SamplePool
from anomalynav.pipeline.footholds import (
    VISIBLE,
    ViewCap,
    ViewRules,
    candidate_views,
    view_priority,
    visibility,
)

__all__ = ["ONLINE_METHODS", "OnlineLearner", "OnlineSettings", "Update", "check_online_model"]

#: Methods whose model the learner can adapt (its state must refit exactly from a stream).
ONLINE_METHODS = ("gauss",)


#: Largest row counts and frame buffer accepted: far beyond any walk, they refuse typos such
#: as 10**30 before a deque or the replay reservoir (allocated up front) is sized by them.
MAX_ROWS = 10_000_000
MAX_FRAMES = 1_000_000


@dataclass(frozen=True)
class OnlineSettings:
    """How the online learner remembers and updates (checked once; InputError if bad).

    Attributes:
        buffer_frames: recent frames a new touchdown can be seen in (16: the 3 m horizon
            at 2 Hz and 0.6 m/s is about 10).
        recent_rows: newest positive rows, all used in every refit.
        replay_rows: reservoir of older rows (replay: ground walked long ago still counts).
        heldout_rows: newest held-out rows kept for the threshold.
        heldout_every: every n-th foothold (by index) is held out, never fitted on.
        prior_weight: the starting model's Gaussian counts as this many rows.
        min_rows: rows before a model from scratch first scores (NaN until then).
        threshold_quantile: the threshold is this quantile of the held-out rows' scores.
        rules: which views of a foothold count (``extract``'s ``ViewRules``).
        seed: the view cap's and the reservoir's random order.
    """

    buffer_frames: int = 16
    recent_rows: int = 600
    replay_rows: int = 600
    heldout_rows: int = 300
    heldout_every: int = 5
    prior_weight: float = 200.0
    min_rows: int = 20
    threshold_quantile: float = 0.95
    rules: ViewRules = field(default_factory=ViewRules)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("buffer_frames", "recent_rows", "min_rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        for name in ("replay_rows", "heldout_rows", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"{name} must be a non-negative integer, got {value!r}")
        for name, limit in (("buffer_frames", MAX_FRAMES), ("recent_rows", MAX_ROWS),
                            ("replay_rows", MAX_ROWS), ("heldout_rows", MAX_ROWS)):
            if getattr(self, name) > limit:
                raise InputError(f"{name} must be at most {limit:,}, got {getattr(self, name)}")
        if self.min_rows < 2:
            raise InputError(f"min_rows must be at least 2, got {self.min_rows}")
        every = self.heldout_every
        if isinstance(every, bool) or not isinstance(every, int) or every < 2:
            raise InputError(f"heldout_every must be an integer of at least 2 (1 would hold "
                             f"out every foothold), got {every!r}")
        if not (math.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise InputError(f"prior_weight must be a finite number >= 0, got "
                             f"{self.prior_weight!r}")
        if not 0.0 < self.threshold_quantile < 1.0:
            raise InputError(f"threshold_quantile must be in (0, 1), got "
                             f"{self.threshold_quantile!r}")


@dataclass(frozen=True)
class Update:
    """New positive rows after a frame: from how many footholds and views, the pool's
    sizes, whether the model was refitted (not while it holds too few rows to fit, or when
    every new row was held out) and the threshold after it."""

    frame: int
    stamp: float
    footholds: int
    views: int
    rows: dict[str, int]
    refit: bool
    threshold: float | None
    seconds: float

    def to_json(self) -> dict[str, Any]:
        """One line of the update log."""
        return {"frame": self.frame, "stamp": self.stamp, "footholds": self.footholds,
                "views": self.views, **{f"rows_{k}": v for k, v in self.rows.items()},
                "refit": self.refit, "threshold": self.threshold,
                "seconds": round(self.seconds, 6)}


def check_online_model(base: object) -> None:
    """InputError unless ``base`` is a fitted torch Detector the learner can adapt."""
    if not isinstance(base, Detector):
        raise InputError("online learning needs a torch Detector (a run folder), not an "
                         "exported model")
    if base.method_.name not in ONLINE_METHODS:
        raise InputError(f"online learning adapts {', '.join(ONLINE_METHODS)} models (a "
                         f"Gaussian refits exactly from a stream); this run is "
                         f"{base.method_.name}: train one with --method gauss")


def _base_head(base: Detector) -> tuple[GaussHead, Preprocessing]:
    """A copy of a gauss detector's head and its pre-processing (``check_online_model``)."""
    check_online_model(base)
    src = base.model_.gauss
    head = GaussHead(src.mean.numel() // 2)
    head.load_state_dict(src.state_dict())
    return head.cpu(), base.preprocessing_


class OnlineLearner:
    """Scores frames with the current Gaussian and refits it from new footholds.

    Args:
        base: a fitted gauss ``Detector`` to start from (its Gaussian is the prior), or
            None to learn from scratch.
        K: (3, 3) camera matrix; width, height: image size (pixels).
        settings: ``OnlineSettings``.
        modalities: from scratch only: the channel stack (default RGB+G+N).
    """

    def __init__(self, base: Detector | None, K: np.ndarray, width: int, height: int,
                 settings: OnlineSettings = OnlineSettings(), modalities: str = "RGB+G+N"
                 ) -> None:
        self.settings = settings
        self.K = np.asarray(K, dtype=np.float64)
        self.size = (int(width), int(height))
        self.prior: Gaussian | None = None
        self.base_quantiles: dict[str, float] = {}
        #: the starting model's training depths (the map's range), kept in the final model
        self.base_depths: dict[str, Any] = {}
        if base is None:
            self.preprocessing = Preprocessing(ModalitySet.parse(modalities))
            self.head = GaussHead(self.preprocessing.modalities.n_channels)
            self.threshold: float | None = None
        else:
            self.head, self.preprocessing = _base_head(base)
            self.prior = from_head(self.head, settings.prior_weight)
            self.threshold = float(base.threshold_)
            self.base_quantiles = dict(base.threshold_info_.get("score_quantiles") or {})
            depths = (base.train_summary_ or {}).get("centre_depth_m")
            self.base_depths = {} if depths is None else {"centre_depth_m": depths}
        self.head.requires_grad_(False)
        self.ready = base is not None
        dim = int(self.head.mean.numel())
        self.frames = RecentFrames(settings.buffer_frames)
        self.pool = SamplePool(dim, settings.recent_rows, settings.replay_rows,
                               settings.heldout_rows, settings.seed)
        self.n_frames = 0

    # ------------------------------------------------------------------ scoring
    def score_frame(self, stamp: float, rgb: np.ndarray | None, depth: np.ndarray,
                    pose: np.ndarray) -> np.ndarray:
        """Score one frame with the current model and remember it.

        Args:
            stamp: seconds; rgb: (H, W, 3) uint8 (when the model uses RGB); depth: (H, W)
                float32 z-depth, metres, 0 = invalid; pose: (4, 4) T_world_camera.
        Returns:
            (H, W) float32 anomaly scores (higher = more anomalous), NaN = unknown: no
            depth, no full patch, or no model yet (from scratch, before ``min_rows``).
        """
        pose = np.asarray(pose, dtype=np.float64)
        stack, _ = self.preprocessing.frame_input(rgb, depth, self.K, pose[:3, :3])
        with torch.inference_mode():
            stats = patch_statistics(torch.from_numpy(stack)[None])[0]
            d, h, w = stats.shape
            cells = (self.head.score_rows(stats.permute(1, 2, 0).reshape(-1, d))
                     .reshape(h, w).numpy() if self.ready else np.full((h, w), np.nan))
        valid = np.isfinite(depth) & (depth > 0)
        scores = frame_scores(cells, stack.shape[1:], valid)
        self.frames.add(FrameMemory(float(stamp), pose, np.asarray(depth, dtype=np.float32),
                                    stats.numpy()))
        self.n_frames += 1
        return scores

    # ------------------------------------------------------------------ learning
    def learn(self, xyz: np.ndarray, stamps: np.ndarray, ids: np.ndarray) -> Update | None:
        """Learn from touchdowns (world (M, 3) points, (M,) stamps, (M,) foothold indices)
        seen by the remembered frames; refit when they gave rows. Returns the update, or
        None when no remembered frame saw any of them."""
        t0 = time.perf_counter()
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(xyz) == 0 or len(self.frames) == 0:
            return None
        kept = self._positive_rows(xyz, np.asarray(stamps, dtype=np.float64), ids)
        if not kept:
            return None
        trained = False
        for foothold, rows in kept.items():
            held = foothold % self.settings.heldout_every == 0
            self.pool.add(rows, heldout=held)
            trained |= not held
        refit = self._refit() if trained else False
        views = sum(len(r) for r in kept.values())
        return Update(self.n_frames - 1, self.frames.frames[-1].stamp, len(kept), views,
                      self.pool.sizes(), refit, self.threshold, time.perf_counter() - t0)

    def _positive_rows(self, xyz: np.ndarray, stamps: np.ndarray, ids: np.ndarray
                       ) -> dict[int, np.ndarray]:
        """Foothold index -> (k, D) rows of its capped visible views in the buffer."""
        rules = self.settings.rules
        frames = list(self.frames.frames)
        views = candidate_views(self.frames.poses, self.frames.stamps, self.K, *self.size,
                                xyz, stamps, rules)
        views = views.subset(views.in_view & views.before)
        if len(views) == 0:
            return {}
        measured = np.array([frames[f].depth[v, u] for f, u, v
                             in zip(views.frame, views.u, views.v, strict=True)])
        views = views.subset(visibility(views.z, measured, rules) == VISIBLE)
        cap = ViewCap(rules.max_views)
        keys = view_priority(views, self.settings.seed + self.n_frames)
        for k in range(len(views)):
            stats = frames[views.frame[k]].rows
            i = _cell(views.v[k], stats.shape[1])
            j = _cell(views.u[k], stats.shape[2])
            cap.offer(int(ids[views.foothold[k]]), float(keys[k]),
                      (int(ids[views.foothold[k]]), stats[:, i, j]))
        out: dict[int, list[np.ndarray]] = {}
        for foothold, row in cap.kept():
            out.setdefault(foothold, []).append(row)
        return {f: np.stack(rows) for f, rows in out.items()}

    def _refit(self) -> bool:
        """Refit the Gaussian on the pool (blended with the prior) and the threshold on
        the held-out rows (until 10 are held out: the prior's, or from scratch the training
        rows' own); False when the pool is still too small to fit."""
        train = self.pool.training
        if len(train) < (2 if self.prior is not None else self.settings.min_rows):
            return False
        set_head(self.head, blend(self.prior, fit_rows(train)))
        self.ready = True
        ref = self._reference_scores(train)
        if ref is not None:
            self.threshold = float(np.quantile(ref, self.settings.threshold_quantile))
        return True

    def _reference_scores(self, train: np.ndarray | None = None) -> np.ndarray | None:
        """Scores of the held-out rows (10 or more), else from scratch of the training
        rows (``train`` when the caller has built them), under the current Gaussian;
        None: keep the prior's threshold."""
        held = self.pool.heldout_rows
        if len(held) >= 10:
            rows = held
        elif self.prior is None:
            rows = self.pool.training if train is None else train
        else:
            return None
        with torch.inference_mode():
            return self.head.score_rows(torch.from_numpy(rows)).double().numpy()

    # ------------------------------------------------------------------ export
    def detector(self, device: str = "cpu") -> Detector:
        """The current model as a fitted gauss ``Detector`` (to save, export or infer)."""
        if not self.ready or self.threshold is None:
            raise InputError(f"the online model has not learnt anything yet: it holds "
                             f"{len(self.pool.training)} training rows, fewer than the "
                             f"min_rows {self.settings.min_rows} it fits on (rows come from "
                             f"footholds an earlier frame saw)")
        model = AnomalyModel(Architecture(int(self.head.mean.numel() // 2), "gauss"))
        model.gauss.load_state_dict(self.head.state_dict())
        held = self.pool.sizes()["heldout"] >= 10
        info: dict[str, Any] = {
            "rule": (f"online: quantile of held-out footholds' scores (every "
                     f"{self.settings.heldout_every}th foothold)" if held else
                     "online: the starting model's threshold (fewer than 10 rows held out)"
                     if self.prior is not None else
                     "online: quantile of the training rows' own scores (fewer than 10 rows "
                     "held out)"),
            "quantile": self.settings.threshold_quantile,
            "n_scores": self.pool.sizes()["heldout"]}
        if quantiles := self.score_quantiles():
            info["score_quantiles"] = quantiles
        summary = {"n_patches": int(sum(self.pool.sizes().values())),
                   "modalities": str(self.preprocessing.modalities), **self.base_depths}
        state = FittedState(model, method_spec("gauss"), self.preprocessing, self.threshold,
                            info, {"online": self.settings_json()}, [], summary)
        return Detector.from_fitted(state, device=device)

    def score_quantiles(self) -> dict[str, float]:
        """Quantiles (q50, q95, ...) of the reference scores under the current Gaussian:
        the held-out footholds' (from scratch, before 10 are held out, the training rows');
        with a starting model and fewer than 10 held out, the starting model's; empty when
        there is nothing to take them from. They set the probability ramp (``ScoreRamp``)."""
        ref = self._reference_scores()
        if ref is None or len(ref) == 0:
            return dict(self.base_quantiles)
        values = np.quantile(ref, SCORE_QUANTILES)
        return {f"q{round(100 * q):02d}": float(v)
                for q, v in zip(SCORE_QUANTILES, values, strict=True)}

    def settings_json(self) -> dict[str, Any]:
        """The settings as JSON-ready values."""
        s = self.settings
        return {"buffer_frames": s.buffer_frames, "recent_rows": s.recent_rows,
                "replay_rows": s.replay_rows, "heldout_rows": s.heldout_rows,
                "heldout_every": s.heldout_every, "prior_weight": s.prior_weight,
                "min_rows": s.min_rows, "threshold_quantile": s.threshold_quantile,
                "rules": s.rules.as_dict(), "seed": s.seed}


def _cell(pixel: int, n: int) -> int:
    """Index of the cell whose patch centre is nearest ``pixel`` along one axis."""
    return int(np.clip(round((int(pixel) - CENTRE_OFFSET) / STRIDE), 0, n - 1))
