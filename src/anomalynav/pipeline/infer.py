"""Dense (full-image) anomaly scoring: score maps, their pixel alignment, overlays, pixel metrics.

Geometry of a dense map (paper Sec. III-E). The encoder is fully convolutional without
padding, so an H x W frame gives an h x w grid of cells, ``h = feature_map_size(H)`` (about
H/4 - 7), one per 32x32 receptive field at a stride of 4 pixels: cell (i, j) sees rows
``4i .. 4i + 31`` and columns ``4j .. 4j + 31``. Its value is exactly the score of the 32x32
patch cut there, and it is placed at the pixel ``(u, v) = (4j + 16, 4i + 16)``, the centre
pixel of that patch under the convention of ``anomalynav.pipeline.extract.cut_patches`` (a patch cut
"at centre (u, v)" spans ``v - 16 .. v + 15``), so a dense value equals the patch score at
the same centre, as the training patches were cut. The cell grid is upsampled to pixels by
bilinear interpolation between cell centres (``cells_to_pixels``). Pixels without a full
32x32 patch around them (the 16 rows / columns at the top and left, the 15 at the bottom and
right, plus up to 3 more where H or W is not a multiple of 4) are NaN: unknown.
Pixels the caller marks invalid (no depth) are NaN too: unknown, never traversable.

Fast paths (``score_cells``): the networks run under ``torch.inference_mode`` on
channels-last input; leaky ReLU is applied after max-pooling (the two commute because leaky
ReLU is increasing), which halves the element-wise traffic of the first two blocks; the
Real-NVP head runs on every vector of the map as one (N, 128) GEMM chain per coupling, in
cache-sized row blocks, with the scale and shift of a coupling from one fused MLP output
and the coupling split done by slicing (never masked convolutions); the autoencoder head
decodes every cell on its own (as in training, so each cell's value is its patch's
reconstruction error), with each "nearest x2 up-sampling + 5x5 transposed convolution"
pair folded into one stride-2 6x6 transposed convolution (exact; ~4x fewer operations),
the last one run as a sub-pixel 3x3 convolution with 4x the output channels (a 7-channel
transposed convolution is slow) compared with the pixel-unshuffled input.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from anomalynav.data.artifacts import (
    INFER_FORMAT,
    INFER_VERSION,
    InferWriter,
    ModelRecord,
    ScoreMaps,
    check_infer_out,
)
from anomalynav.data.modalities import frame_stack
from anomalynav.data.sortie import (
    HAZARD_NAMES,
    LABEL_TRAVERSABLE,
    LABEL_UNTRAVERSABLE,
    Frame,
    Hazard,
    Sortie,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.metrics import evaluate_scores
from anomalynav.models import AnomalyModel
from anomalynav.models.detector import Detector
from anomalynav.models.encoder import PATCH, STRIDE, feature_map_size

__all__ = ["CENTRE_OFFSET", "PATCH", "STRIDE", "PixelEvaluation", "cell_centres",
           "cells_to_pixels", "evaluate_pixels", "infer_frames", "infer_sortie", "model_record",
           "overlay", "score_cells", "score_maps"]

#: Pixel offset of a cell's centre from the top-left corner of its receptive field.
CENTRE_OFFSET = PATCH // 2
#: Rows of (N, 128) vectors per block of the Real-NVP GEMM chain (~1-2 MB working set).
FLOW_BLOCK = 2048
#: Cells decoded per block by the autoencoder head.
AE_BLOCK = 256


# --------------------------------------------------------------------------------------------
# Cell geometry and upsampling
# --------------------------------------------------------------------------------------------

def cell_centres(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rows (h,) and columns (w,) of the cell centres of an H x W frame (int64)."""
    h, w = feature_map_size(height, width)
    return (np.arange(max(h, 0)) * STRIDE + CENTRE_OFFSET,
            np.arange(max(w, 0)) * STRIDE + CENTRE_OFFSET)


def _axis_weights(n_pixels: int, n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray]:
    """Pixels with a full patch along one axis, their lower cell and interpolation weight."""
    pix = np.arange(CENTRE_OFFSET, n_pixels - CENTRE_OFFSET + 1)
    t = np.clip((pix - CENTRE_OFFSET) / STRIDE, 0.0, n_cells - 1.0)
    i0 = np.minimum(np.floor(t).astype(np.intp), max(n_cells - 2, 0))
    i1 = np.minimum(i0 + 1, n_cells - 1)
    return pix, i0, i1, (t - i0).astype(np.float32)


def cells_to_pixels(cells: np.ndarray, height: int, width: int) -> np.ndarray:
    """Upsample an (h, w) cell map to an (H, W) float32 pixel map aligned with the frame.

    Bilinear between cell centres ``(4j + 16, 4i + 16)``; pixels ``v`` with a full patch
    (``16 <= v <= H - 16``) beyond the last centre take the nearest cell (at most 3 px);
    pixels without a full patch are NaN. ``cells`` must be ``feature_map_size(H, W)``.
    """
    cells = np.asarray(cells, dtype=np.float32)
    h, w = feature_map_size(height, width)
    if cells.shape != (h, w) or h < 1 or w < 1:
        raise ValueError(f"cells of shape {cells.shape} do not fit a {height}x{width} frame "
                         f"(expected {(h, w)})")
    rows, r0, r1, a = _axis_weights(height, h)
    cols, c0, c1, b = _axis_weights(width, w)
    top = cells[r0] * (1 - a)[:, None] + cells[r1] * a[:, None]
    out = np.full((height, width), np.nan, dtype=np.float32)
    out[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = (top[:, c0] * (1 - b)[None, :]
                                                      + top[:, c1] * b[None, :])
    return out


# --------------------------------------------------------------------------------------------
# Fast dense passes of the networks
# --------------------------------------------------------------------------------------------

def encode_dense(model: AnomalyModel, x: torch.Tensor) -> torch.Tensor:
    """Encoder feature map (B, 128, h, w) of (B, C, H, W) input; equals ``model.encoder(x)``.

    Leaky ReLU after max-pool instead of before (they commute), channels-last.
    """
    net = model.encoder.net
    slope = float(net[1].negative_slope)
    x = x.contiguous(memory_format=torch.channels_last)
    y = F.conv2d(x, net[0].weight)
    y = F.leaky_relu_(F.max_pool2d(y, 2), slope)
    y = F.conv2d(y, net[3].weight)
    y = F.leaky_relu_(F.max_pool2d(y, 2), slope)
    y = F.leaky_relu_(F.conv2d(y, net[6].weight), slope)
    return F.conv2d(y, net[8].weight)


def _vectors(y: torch.Tensor) -> torch.Tensor:
    """(B, D, h, w) map -> (B*h*w, D) contiguous rows (free for a channels-last map)."""
    return y.permute(0, 2, 3, 1).reshape(-1, y.shape[1])


@dataclass(frozen=True)
class _Coupling:
    perm: torch.Tensor | None  # None: identity
    split: int
    w1: torch.Tensor  # (split, hidden) = W1^T
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor
    w3: torch.Tensor  # (hidden, 2 * (D - split)): [scale | shift] outputs, fused
    b3: torch.Tensor
    clamp: float


def _flow_plan(model: AnomalyModel) -> tuple[list[_Coupling], torch.Tensor, torch.Tensor,
                                             float]:
    """Transposed coupling weights, the standardisation and the constant of -log p (<1 ms)."""
    head = model.flow
    assert head is not None
    couplings = []
    for c in head.flow.couplings:
        lin = [c.net[0], c.net[2], c.net[4]]
        perm = c.perm
        identity = bool(torch.equal(perm, torch.arange(perm.numel(), device=perm.device)))
        couplings.append(_Coupling(
            perm=None if identity else perm.clone(), split=int(c.split),
            w1=lin[0].weight.detach().t().contiguous(), b1=lin[0].bias.detach().clone(),
            w2=lin[1].weight.detach().t().contiguous(), b2=lin[1].bias.detach().clone(),
            w3=lin[2].weight.detach().t().contiguous(), b3=lin[2].bias.detach().clone(),
            clamp=float(c.scale_clamp)))
    inv_std = (1.0 / head.std).detach().clone()
    shift = (-head.mean * inv_std).detach().clone()
    const = float(0.5 * head.flow.dim * math.log(2 * math.pi) + head.std.log().sum())
    return couplings, inv_std, shift, const


def flow_nll_rows(model: AnomalyModel, y: torch.Tensor, block: int = FLOW_BLOCK
                  ) -> torch.Tensor:
    """-log p(y) of (N, D) float32 embedding rows under the model's Real-NVP head -> (N,).

    Equals ``model.flow.nll(y)``: standardise, then per coupling one GEMM chain
    (``addmm``: D/2 -> 256 -> 256 -> [scale | shift]) on the conditioning half, all in row
    blocks of ``block`` vectors so that the element-wise work stays in cache.
    """
    couplings, inv_std, shift, const = _flow_plan(model)
    n, d = y.shape
    out = torch.empty(n, dtype=y.dtype, device=y.device)
    for lo in range(0, n, block):
        x = torch.addcmul(shift, y[lo:lo + block], inv_std)
        logdet = None
        for c in couplings:
            if c.perm is not None:
                x = x.index_select(1, c.perm)
            x1, x2 = x[:, :c.split], x[:, c.split:]
            h = torch.addmm(c.b1, x1, c.w1).relu_()
            h = torch.addmm(c.b2, h, c.w2).relu_()
            st = torch.addmm(c.b3, h, c.w3)
            half = d - c.split
            s = st[:, :half].mul_(1.0 / c.clamp).tanh_().mul_(c.clamp)
            logdet = s.sum(dim=1) if logdet is None else logdet.add_(s.sum(dim=1))
            x2 = torch.addcmul(st[:, half:], x2, s.exp_())
            x = torch.cat([x1, x2], dim=1)
        nll = x.square().sum(dim=1).mul_(0.5).add_(const)
        out[lo:lo + block] = nll if logdet is None else nll.sub_(logdet)
    return out


def _fused_up_convt(weight: torch.Tensor) -> torch.Tensor:
    """Weights of ConvT(stride 2, k+1) equal to nearest-x2 up-sampling then ConvT(k).

    ``out[o] = sum_q x[q] (w[o - 2q] + w[o - 2q - 1])``, so the fused kernel is the 2x2 box
    sum of the original one, zero-padded: (Cin, Cout, k, k) -> (Cin, Cout, k + 1, k + 1).
    """
    w = F.pad(weight, (0, 1, 0, 1))
    return w + w.roll(1, 2) + w.roll(1, 3) + w.roll(1, 2).roll(1, 3)


def _subpixel(weight: torch.Tensor) -> torch.Tensor:
    """Conv weights (4 Cout, Cin, 3, 3) with ``pixel_shuffle(conv2d(x, g, padding=2), 2)``
    equal to ``conv_transpose2d(x, weight, stride=2)`` for a (Cin, Cout, 6, 6) kernel.

    Output pixel 2a + p gets taps k = 2i + p of inputs a - i (i = 0, 1, 2): per phase p a
    3x3 correlation with the flipped taps; the four phases become 4 Cout output channels
    (index c * 4 + 2p + q, pixel_shuffle's order).
    """
    cin, cout = weight.shape[:2]
    g = weight.reshape(cin, cout, 3, 2, 3, 2).flip(2).flip(4)   # (cin, c, i, p, j, q)
    return g.permute(1, 3, 5, 0, 2, 4).reshape(4 * cout, cin, 3, 3)


def _ae_plan(model: AnomalyModel) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                           torch.Tensor, float]:
    """Decoder weights for per-cell decoding: two GEMMs, a fused stride-2 ConvT and a
    sub-pixel convolution (the last up-sampling + ConvT, with 4x the output channels)."""
    dec = model.decoder
    assert dec is not None
    net = dec.net
    w1 = net[0].weight.detach()[:, :, 0, 0].contiguous()               # (D, 128)
    w2 = net[2].weight.detach().reshape(net[2].weight.shape[0], -1)     # (128, 64*5*5)
    w3 = _fused_up_convt(net[5].weight.detach())                        # (64, 32, 6, 6)
    w4 = _subpixel(_fused_up_convt(net[8].weight.detach()))             # (4C, 32, 3, 3)
    return (w1, w2.contiguous(), w3.contiguous(memory_format=torch.channels_last),
            w4.contiguous(memory_format=torch.channels_last), float(net[1].negative_slope))


def ae_cell_errors(model: AnomalyModel, x: torch.Tensor, y: torch.Tensor,
                   block: int = AE_BLOCK) -> torch.Tensor:
    """Per-cell patch reconstruction error of the ``ae`` head: (B, h, w).

    Every cell's embedding is decoded on its own to a 32x32 patch and compared with the
    32x32 input window of that cell: exactly ``model.score`` of the patch cut there.

    Args:
        x: (B, C, H, W) input; y: its (B, 128, h, w) encoder map.
    """
    w1, w2, w3, w4, slope = _ae_plan(model)
    b, _, hh, ww = y.shape
    vec = _vectors(y)
    # The last layer's output stays in pixel_unshuffle order (4C, 16, 16); the targets are
    # cut from the pixel-unshuffled frame, whose 16x16 windows at stride 2 are exactly the
    # unshuffled 32x32 patches at stride 4.
    xu = F.pixel_unshuffle(x[:, :, :STRIDE * (hh - 1) + PATCH, :STRIDE * (ww - 1) + PATCH], 2)
    half, step = PATCH // 2, STRIDE // 2
    windows = xu.unfold(2, half, step).unfold(3, half, step)          # (B, 4C, h, w, 16, 16)
    windows = windows.permute(0, 2, 3, 1, 4, 5).reshape(b * hh * ww, xu.shape[1], half, half)
    out = torch.empty(vec.shape[0], dtype=x.dtype, device=x.device)
    c64 = w3.shape[0]
    for lo in range(0, vec.shape[0], block):
        v = F.leaky_relu_(vec[lo:lo + block] @ w1, slope)
        v = F.leaky_relu_(v @ w2, slope).reshape(-1, c64, 5, 5)
        v = v.contiguous(memory_format=torch.channels_last)
        v = F.leaky_relu_(F.conv_transpose2d(v, w3, stride=2), slope)
        v = torch.tanh_(F.conv2d(v, w4, padding=2))
        out[lo:lo + block] = (v - windows[lo:lo + block]).square_().mean(dim=(1, 2, 3))
    return out.reshape(b, hh, ww)


def score_cells(model: AnomalyModel, x: torch.Tensor) -> torch.Tensor:
    """Cell scores (B, h, w) of a (B, C, H, W) float32 batch (H, W >= 32), fast path.

    Equal (to float32 rounding) to ``model.score`` of the 32x32 patch of every cell (for
    svdd / nvp also to ``model.score_map(x)``). Runs under ``torch.inference_mode``.
    """
    with torch.inference_mode():
        y = encode_dense(model, x)
        b, _, h, w = y.shape
        if model.decoder is not None:
            return ae_cell_errors(model, x, y)
        vec = _vectors(y)
        if model.svdd is not None:
            head = model.svdd
            dist = (vec - head.center).square_().sum(dim=1)
            if head.soft:
                dist = dist - head.radius.square()
            return dist.reshape(b, h, w)
        return flow_nll_rows(model, vec).reshape(b, h, w)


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


def infer_frames(det: Detector, sortie: Sortie, *, every: int = 1,
                 frames: Sequence[int] | None = None, valid_from: str = "depth",
                 window: int = 15, progress: bool = False
                 ) -> Iterator[tuple[int, Frame, np.ndarray]]:
    """Dense score maps of a sortie's frames, in memory: yields (position, frame, scores).

    Args:
        det: a fitted Detector (its modalities decide the stack).
        sortie: an open sortie (``read_sortie``).
        every: take every n-th frame (positions 0, n, 2n, ...), unless ``frames`` is given.
        frames: explicit frame positions (0-based) instead.
        valid_from: ``"depth"`` (default): pixels without depth are unknown (NaN);
            ``"modalities"``: also pixels where a requested modality is invalid (e.g. no
            FALS normal at a depth edge).
        window: FALS normal window in pixels (as used for the training patches).
        progress: tqdm bar.
    Yields:
        position, the frame, and its (H, W) float32 score map (higher = more anomalous,
        NaN = unknown; ``Detector.score_image``).
    """
    from tqdm import tqdm

    if not isinstance(every, int) or every < 1:
        raise InputError(f"every must be a positive integer, got {every!r}")
    positions = list(range(0, len(sortie), every)) if frames is None else [int(i) for i in
                                                                           frames]
    ms = det.modalities_

    def load(i: int) -> tuple[int, Frame, np.ndarray, np.ndarray]:
        frame = sortie.frame(i)
        stack, valid = frame_stack(ms, frame.rgb, frame.depth, sortie.K,
                                   frame.T_world_camera[:3, :3], window)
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
                yield i, frame, det.score_image(stack, mask)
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
    grid of step ``stride`` (deterministic subsampling; 2 keeps a quarter).
    """

    def __init__(self, stride: int = 2) -> None:
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.stride = stride
        self._scores: list[np.ndarray] = []
        self._hazard: list[np.ndarray] = []
        self._labelled: dict[int, int] = {}
        self._scored: dict[int, int] = {}
        self.n_frames = 0

    def add(self, scores: np.ndarray, label: np.ndarray, hazard: np.ndarray | None = None
            ) -> None:
        """One frame: (H, W) float scores (NaN = unknown), uint8 label, optional hazard."""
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
        self.n_frames += 1

    def result(self) -> dict[str, Any]:
        """Overall and per-hazard-class AUROC / TPR@5%FPR (traversable = positive).

        Returns a dict: ``overall`` (all untraversable vs traversable), ``per_class``
        (hazard class name -> that class vs all traversable), ``coverage`` (class name ->
        share of its labelled pixels that got a finite score), ``n_frames``, ``stride``.
        """
        scores = np.concatenate(self._scores) if self._scores else np.zeros(0)
        hazard = np.concatenate(self._hazard) if self._hazard else np.zeros(0, np.int32)
        pos = scores[hazard == Hazard.NONE]
        neg_mask = hazard != Hazard.NONE

        def metrics(neg: np.ndarray) -> dict[str, float | int] | None:
            if pos.size == 0 or neg.size == 0:
                return None
            return evaluate_scores(pos, neg)

        def name(c: int) -> str:
            return "untraversable" if c == 254 else HAZARD_NAMES.get(c, f"class {c}")

        per_class = {name(c): metrics(scores[hazard == c])
                     for c in sorted(set(hazard[neg_mask].tolist()))}
        coverage = {name(c): self._scored.get(c, 0) / n for c, n in sorted(self._labelled.items())}
        return {"overall": metrics(scores[neg_mask]), "per_class": per_class,
                "coverage": coverage, "n_frames": self.n_frames, "stride": self.stride}


def evaluate_pixels(det: Detector | str | Path, sortie_path: str | Path | Sortie, *,
                    every: int = 1, stride: int = 2, valid_from: str = "depth",
                    progress: bool = False) -> dict[str, Any]:
    """Pixel-level AUROC and TPR@5%FPR of a detector on a sortie with ground-truth labels.

    Every ``every``-th frame is scored densely (``infer_frames``); see ``PixelEvaluation``
    for which pixels count. Raises InputError if the sortie has no label images.
    (``infer_sortie`` computes the same metrics while it writes, without scoring again.)
    """
    det = _detector(det)
    sortie = sortie_path if isinstance(sortie_path, Sortie) else read_sortie(sortie_path)
    ev = PixelEvaluation(stride)
    for _, frame, scores in infer_frames(det, sortie, every=every, valid_from=valid_from,
                                         progress=progress):
        if frame.label is None:
            raise InputError("the sortie has no ground-truth label images", sortie.root)
        ev.add(scores, frame.label, frame.hazard)
    return ev.result()


# --------------------------------------------------------------------------------------------
# The infer stage
# --------------------------------------------------------------------------------------------

def _detector(det: Detector | str | Path) -> Detector:
    return det if isinstance(det, Detector) else Detector.load(det)


def model_record(det: Detector, run: str | Path | None = None) -> ModelRecord:
    """What the stages after infer need of a fitted detector (``ModelRecord``): its
    threshold, held-out score quantiles (the map's ramp) and training depths (its range)."""
    q = det.threshold_info_.get("score_quantiles") or {}
    depth_q = (getattr(det, "train_summary_", None) or {}).get("centre_depth_m") or {}
    return ModelRecord(method=det.method_.name, modalities=str(det.modalities_),
                       run=None if run is None else str(run), threshold=float(det.threshold_),
                       score_quantiles={k: float(q[k]) for k in ("q50", "q95") if k in q},
                       centre_depth_q99=float(depth_q["q99"]) if "q99" in depth_q else None)


def score_maps(model: Detector | str | Path, sortie_path: str | Path | Sortie, *,
               every: int = 1, progress: bool = False) -> ScoreMaps:
    """Score maps of a sortie computed on demand (``infer_frames``), for ``build_map``.

    ``model``: a fitted Detector or its folder; ``sortie_path``: a sortie folder or an open
    Sortie. The maps are produced lazily, one frame at a time, when the result's ``maps``
    is iterated (once).
    """
    det = _detector(model)
    sortie = sortie_path if isinstance(sortie_path, Sortie) else read_sortie(sortie_path)
    if not isinstance(every, int) or every < 1:
        raise InputError(f"every must be a positive integer, got {every!r}", sortie.root)
    run = model if isinstance(model, str | os.PathLike) else None
    maps = ((frame.index, scores) for _, frame, scores
            in infer_frames(det, sortie, every=every, progress=progress))
    return ScoreMaps(sortie=sortie, model=model_record(det, run), maps=maps)


def _threshold(det: Detector, threshold: float | None) -> tuple[float, dict[str, Any]]:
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


def _geometry(valid_from: str) -> dict[str, Any]:
    """How score-map pixels relate to the network's cells (recorded in infer.json)."""
    return {"stride_px": STRIDE, "receptive_field_px": PATCH,
            "cell_centre": "cell (i, j) at pixel (u, v) = (4j + 16, 4i + 16)",
            "upsampling": "bilinear between cell centres",
            "unknown": "NaN: no full 32x32 patch, or no depth"
            + (" or an invalid modality" if valid_from == "modalities" else "")}


def infer_sortie(run_dir: str | Path | Detector, sortie_path: str | Path, out: str | Path, *,
                 threshold: float | None = None, every: int = 1, valid_from: str = "depth",
                 overlays: bool = True, progress: bool = True) -> dict[str, Any]:
    """Score every frame of a sortie densely and write an infer folder (``infer``).

    The folder (``anomalynav.data.artifacts``: score maps, overlays, infer.json) is written
    atomically; an existing one is replaced only if it is an earlier infer output. Pixel
    metrics against ground-truth labels are computed from the same score maps when every
    frame has labels (``pixel_metrics``; None otherwise): nothing is scored twice.

    Args:
        run_dir: a model folder (``Detector.save``) or a fitted Detector.
        sortie_path: the sortie folder.
        out: output folder.
        threshold: anomaly threshold for the overlays; default the model's ``threshold_``
            (a quantile of held-out positive scores, recorded in model.json).
        every: score every n-th frame.
        valid_from: see ``infer_frames``.
        overlays: also write the overlay PNGs.
        progress: tqdm bar.
    Returns:
        The summary written to ``infer.json``.
    """
    det = _detector(run_dir)
    sortie_path, out = Path(sortie_path), Path(out)
    sortie = read_sortie(sortie_path)
    check_infer_out(out, sortie_path)
    thr, source = _threshold(det, threshold)
    ev = PixelEvaluation()
    per_frame = []
    has_labels = True
    t0 = time.perf_counter()
    with InferWriter.open(out, overlays) as writer:
        for i, frame, scores in infer_frames(det, sortie, every=every, valid_from=valid_from,
                                             progress=progress):
            writer.add(frame.index, scores, overlay(frame.rgb, scores, thr) if overlays
                       else None)
            per_frame.append(_shares(i, frame, scores, thr))
            if frame.label is not None and has_labels:
                ev.add(scores, frame.label, frame.hazard)
            else:
                has_labels = False
        run = run_dir if isinstance(run_dir, str | os.PathLike) else None
        summary = {
            "model": model_record(det, run).to_json(), "sortie": str(sortie_path),
            "threshold": {"value": thr, **source}, "geometry": _geometry(valid_from),
            "score": "higher = more anomalous", "frames": per_frame,
            "seconds": time.perf_counter() - t0,
            "pixel_metrics": ev.result() if has_labels and per_frame else None}
        writer.finish(summary)
    return {"format": INFER_FORMAT, "version": INFER_VERSION, **summary}
