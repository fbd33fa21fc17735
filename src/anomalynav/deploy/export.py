"""Export a fitted ``Detector`` as one ONNX graph that scores patches and whole frames.

The graph takes the stacked, scaled modality image ``x`` (1, C, H, W) float32 (what
``Detector.frame_input`` makes; H, W >= 32, any size) and returns ``cells`` (1, h, w): the
anomaly score of the 32x32 patch of every cell of the encoder grid (stride 4,
``anomalynav.models.cells``), exactly what ``AnomalyModel.score_cells`` gives. A 32x32 input
is one cell, so the same graph scores patches (call it once per patch, or on a frame).

| head | in the graph |
|---|---|
| ``gauss`` | window mean and std by separable average pools, Mahalanobis distance |
| ``svdd``, ``nvp`` | the encoder's map, then ``||y - c||^2 (- R^2)`` per cell, or ``-log p(y)``
  with the cells' vectors as columns (``FlowColumns``) |
| ``ae`` (+ gauss) | the encoder's map, then ``AE_CHUNKS`` chunks of rows of cells: each cell's
  embedding decoded to its own 32x32 patch and compared with the frame's window there, so
  memory stays that of one chunk (the fused score adds ``log(d / d50)`` of the gauss head) |

Exported with ``cell_step`` N > 1, the graph scores only every N-th cell along each axis (the
encoder's third convolution at stride N, the head on those cells) and interpolates the
rest linearly (``refine_cells``), as ``score_cells(x, N)`` does in torch; the gauss half of
``ae-gauss`` still scores every cell.

Everything a user needs beside the graph travels in its metadata (key ``anomalynav``, JSON):
the model description of model.json (method, modalities, pre-processing, threshold and the
held-out score quantiles that set the map's probability ramp, training depths), the input
and output names and the cell geometry; ``anomalynav.deploy.runtime`` reads it without
torch. The export checks itself: the ONNX Runtime scores of a few patches and of a small
frame must equal torch's, or nothing is written.
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anomalynav.atomic import atomic_file
from anomalynav.deploy.runtime import (
    ONNX_FORMAT,
    ONNX_FORMAT_VERSION,
    ONNX_META_KEY,
    onnx_runtime,
)
from anomalynav.errors import InputError
from anomalynav.models.anomaly import AnomalyModel, refine_cells
from anomalynav.models.autoencoder import subpixel
from anomalynav.models.cells import CENTRE_OFFSET, PATCH, STRIDE, feature_map_size
from anomalynav.models.detector import Detector
from anomalynav.models.flow import FlowHead
from anomalynav.models.inputs import checked_cell_step

__all__ = ["OPSET", "DenseScores", "FlowColumns", "export_onnx", "metadata"]

OPSET = 18
INPUT, OUTPUT = "x", "cells"
#: Keys of model.json's description not carried into the graph (the training curves).
_NOT_CARRIED = ("history",)
#: Largest relative score difference, ONNX Runtime vs torch, the export accepts.
PARITY_RTOL = 1e-4


#: Chunks of rows of cells in the autoencoder's per-cell decoding, unrolled in the graph
#: (``_cell_errors``): an 848x480 frame peaks at ~400 MB at cell step 1 (~190 MB at step 2;
#: the former row ``Loop`` ~285 MB), and the graph loads in ~0.5 s (64 chunks: ~270 MB,
#: 1.2 s).
AE_CHUNKS = 32


def _cell_errors(x: torch.Tensor, y: torch.Tensor, plan: tuple[torch.Tensor, ...],
                 slope: float, step: int) -> torch.Tensor:
    """(1, h, w) per-cell reconstruction errors of ``Decoder.cell_errors``, traced into the
    graph as ``AE_CHUNKS`` chunks of rows of cells, unrolled (empty when the grid has fewer
    rows). An ONNX ``Loop`` would bound memory the same way, but ONNX Runtime leaves the
    convolutions inside a loop body in plain NCHW (its blocked-layout rewrite does not
    reach them): they ran ~3x slower. The computation is ``Decoder.cell_errors``'s, with
    both up-sampling convolutions in their sub-pixel form (torch runs the first one
    transposed) and ONNX's own ``Tanh``, compared in pixel-unshuffled space with windows
    cut by strided slices (no gather). ``y`` holds every ``step``-th cell, ``4 step`` px
    apart.
    """
    w1, w2, s3, s4 = plan
    h, w = y.shape[2], y.shape[3]
    xu = F.pixel_unshuffle(x[:, :, :4 * step * (h - 1) + 32, :4 * step * (w - 1) + 32], 2)
    cu, cols = xu.shape[1], step * (w - 1) + 8
    rows = (h + AE_CHUNKS - 1) // AE_CHUNKS
    errors: list[torch.Tensor] = []
    for i in range(AE_CHUNKS):
        cells = y[0, :, i * rows:(i + 1) * rows, :]                       # (D, n, w)
        n = cells.shape[1]
        top = 2 * step * i * rows
        # xu rows 2m + p, columns 2m' + q; the window of cell (t, j) is m = step t + 0..7,
        # m' = step j + 0..7: eight strided slices per axis (ends never negative, so an
        # empty chunk stays empty).
        band = xu[0, :, top:top + 2 * step * n + 16, :].reshape(cu, -1, 2, xu.shape[3])
        win = torch.stack([band[:, k:k + step * n:step] for k in range(8)], dim=2)
        win = win.reshape(cu, n, 16, cols, 2)                           # (cu, t, 16, m', q)
        win = torch.stack([win[:, :, :, k:k + step * w:step] for k in range(8)], dim=4)
        v = F.leaky_relu(cells.reshape(cells.shape[0], -1).t() @ w1, slope)
        v = F.leaky_relu(v @ w2, slope).reshape(-1, 64, 5, 5)
        v = F.leaky_relu(F.pixel_shuffle(F.conv2d(v, s3, padding=2), 2), slope)
        v = torch.tanh(F.conv2d(v, s4, padding=2)).reshape(n, w, cu, 16, 16)
        d = v.permute(2, 0, 3, 1, 4) - win.reshape(cu, n, 16, w, 16)
        # short sums axis by axis: one ReduceMean over the scattered axes adds up the
        # 7,168 squares of a cell in a long serial chain (~1e-4 off torch's)
        errors.append(d.square().sum(dim=4).sum(dim=2).sum(dim=0) / (cu * 256))
    return torch.cat(errors).unsqueeze(0)


def _refined_eager(coarse: torch.Tensor, x: torch.Tensor, step: int) -> torch.Tensor:
    """(1, h, w) cells of frame ``x`` from the scores of every ``step``-th one
    (``refine_cells``; the frame's grid size is computed in the graph)."""
    h, w = feature_map_size(x.shape[2], x.shape[3])
    return refine_cells(coarse, h, w, step)


with warnings.catch_warnings():  # torch 2.13 marks TorchScript deprecated; its exporter
    warnings.simplefilter("ignore", DeprecationWarning)  # still needs it for the grid size
    _refined = torch.jit.script(_refined_eager)


class FlowColumns(nn.Module):
    """``FlowHead.nll`` of a (1, D, h, w) feature map -> (1, h, w), the vectors as columns.

    The (D, h*w) view of an NCHW map is free, and each coupling's permutation then gathers
    whole rows (contiguous); on (h*w, D) rows ONNX Runtime's ``Gather`` along the last axis
    took ~40 ms per coupling of an 848x480 frame, a quarter of the flow's time. The GEMMs
    run as W @ X with the weights as ``AffineCoupling.plan`` lays them out, transposed.
    """

    def __init__(self, head: FlowHead) -> None:
        super().__init__()
        inv_std = 1.0 / head.std.detach()
        self.register_buffer("scale", inv_std[:, None].clone())
        self.register_buffer("shift", (-head.mean.detach() * inv_std)[:, None].clone())
        self.const = float(0.5 * head.flow.dim * math.log(2 * math.pi)
                           + head.std.log().sum())
        self.layout: list[tuple[bool, int, float]] = []  # (permuted, split, clamp)
        for k, coupling in enumerate(head.flow.couplings):
            c = coupling.plan()
            if c.perm is not None:
                self.register_buffer(f"perm{k}", c.perm.clone())
            for name, w, b in (("1", c.w1, c.b1), ("2", c.w2, c.b2), ("3", c.w3, c.b3)):
                self.register_buffer(f"w{name}_{k}", w.t().contiguous())
                self.register_buffer(f"b{name}_{k}", b[:, None].clone())
            self.layout.append((c.perm is not None, c.split, c.clamp))

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        """(1, D, h, w) embeddings -> (1, h, w) -log p(y)."""
        d, h, w = y.shape[1], y.shape[2], y.shape[3]
        x = y.reshape(d, h * w) * self.scale + self.shift
        logdet = torch.zeros_like(x[0])
        for k, (permuted, split, clamp) in enumerate(self.layout):
            if permuted:
                x = x.index_select(0, getattr(self, f"perm{k}"))
            x1, x2 = x[:split], x[split:]
            hid = torch.relu(getattr(self, f"w1_{k}") @ x1 + getattr(self, f"b1_{k}"))
            hid = torch.relu(getattr(self, f"w2_{k}") @ hid + getattr(self, f"b2_{k}"))
            st = getattr(self, f"w3_{k}") @ hid + getattr(self, f"b3_{k}")
            s = clamp * torch.tanh(st[: d - split] / clamp)
            logdet = logdet + s.sum(dim=0)
            x = torch.cat([x1, x2 * torch.exp(s) + st[d - split:]], dim=0)
        nll = 0.5 * x.square().sum(dim=0) + self.const - logdet
        return nll.reshape(1, h, w)


class DenseScores(nn.Module):
    """The exported graph: (1, C, H, W) float32 -> (1, h, w) cell scores of ``model``, as
    ``model.score_cells(x, step)``: the encoder's last layers and the head at every
    ``step``-th cell, linear in between."""

    def __init__(self, model: AnomalyModel, step: int = 1) -> None:
        super().__init__()
        self.model = model
        self.step = step
        if model.decoder is not None:
            w1, w2, w3, s4, self.slope = model.decoder.cell_plan()
            self.register_buffer("w1", w1.clone())
            self.register_buffer("w2", w2.clone())
            self.register_buffer("s3", subpixel(w3.contiguous()))
            self.register_buffer("s4", s4.contiguous())
        self.flow = None if model.flow is None else FlowColumns(model.flow)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Cell scores of a frame (or of one 32x32 patch: (1, 1, 1))."""
        m = self.model
        if m.head == "gauss":
            return m.gauss.score_map(x)
        y = m.encoder.dense(x, self.step)
        if self.flow is not None:
            cells = self.flow(y)
        elif m.decoder is None:
            cells = m.head_score(y)
        else:
            cells = _cell_errors(x, y, (self.w1, self.w2, self.s3, self.s4), self.slope,
                                 self.step)
        if self.step > 1:
            cells = _refined(cells, x, self.step)
        return m.fuse(cells, m.gauss.score_map(x)) if m.fused else cells


def metadata(det: Detector, cell_step: int = 1) -> dict[str, Any]:
    """The JSON carried in the graph: model.json's description and the graph's interface."""
    description = {k: v for k, v in det.description().items() if k not in _NOT_CARRIED}
    return {
        "format": ONNX_FORMAT, "format_version": ONNX_FORMAT_VERSION,
        "input": {"name": INPUT, "shape": ["1", "C", "H", "W"], "dtype": "float32",
                  "what": "the stacked, scaled modalities of one frame or patch "
                          "(Preprocessing.frame_input), invalid pixels 0; H, W >= 32"},
        "output": {"name": OUTPUT, "shape": ["1", "h", "w"], "dtype": "float32",
                   "what": "anomaly score (higher = more anomalous) of the 32x32 patch of "
                           "each cell: rows 4i..4i+31, columns 4j..4j+31, centre pixel "
                           "(4j + 16, 4i + 16); with cell_step > 1 every cell_step-th "
                           "cell along each axis is scored and the rest interpolated "
                           "linearly"},
        "cells": {"patch": PATCH, "stride": STRIDE, "centre_offset": CENTRE_OFFSET,
                  "cell_step": cell_step},
        "model": description}


def _export_graph(graph: DenseScores, channels: int, path: Path) -> None:
    """torch.onnx (TorchScript exporter: it compiles the scripted grid-size arithmetic of
    ``refine_cells``)."""
    example = torch.zeros(1, channels, 2 * PATCH, 2 * PATCH)
    with warnings.catch_warnings():
        # torch 2.13 marks this exporter deprecated in favour of the dynamo one; the
        # scripted refine_cells (a TorchScript function) needs this one.
        warnings.simplefilter("ignore", (DeprecationWarning, FutureWarning, UserWarning))
        torch.onnx.export(graph, (example,), str(path), dynamo=False, opset_version=OPSET,
                          input_names=[INPUT], output_names=[OUTPUT],
                          dynamic_axes={INPUT: {2: "H", 3: "W"}, OUTPUT: {1: "h", 2: "w"}})


def _parity_inputs(channels: int, seed: int = 0) -> list[np.ndarray]:
    """Three random patches and one small odd-sized frame (7 x 12 cells: an odd and an even
    count, for a cell step), values in the stack's range."""
    rng = np.random.default_rng(seed)
    shapes = [(PATCH, PATCH)] * 3 + [(PATCH + 27, PATCH + 45)]
    return [rng.uniform(-1, 1, (1, channels, h, w)).astype(np.float32) for h, w in shapes]


def _check_parity(graph: DenseScores, written: Path, to: Path, channels: int) -> float:
    """Largest difference of ONNX Runtime's cell scores (graph file ``written``) from
    torch's, relative to the spread of torch's scores; InputError naming ``to`` above
    ``PARITY_RTOL``."""
    session = onnx_runtime().InferenceSession(str(written), providers=["CPUExecutionProvider"])
    pairs = []
    for x in _parity_inputs(channels):
        expected = graph.model.score_cells(torch.from_numpy(x), graph.step).numpy()
        got = session.run([OUTPUT], {INPUT: x})[0]
        if got.shape != expected.shape:
            raise InputError(f"exported graph gives cells of shape {got.shape}, torch "
                             f"{expected.shape}", to)
        pairs.append((got.ravel(), expected.ravel()))
    got, expected = (np.concatenate(v) for v in zip(*pairs, strict=True))
    spread = max(float(np.ptp(expected)), 1e-6 * max(float(np.abs(expected).max()), 1.0))
    worst = float(np.abs(got - expected).max()) / spread
    if worst > PARITY_RTOL:
        raise InputError(f"exported graph differs from torch by {worst:.2g} of the scores' "
                         f"spread, more than {PARITY_RTOL:g}", to)
    return worst


def export_onnx(det: Detector, to: str | Path, cell_step: int = 1) -> Path:
    """Write ``det`` as one ONNX graph with its metadata to ``to`` (atomically); returns it.

    ``cell_step`` > 1: the graph scores every ``cell_step``-th cell along each axis and
    interpolates the rest (``AnomalyModel.score_cells``; about step^2 fewer operations in
    the head, a patch is still one exact cell). The graph is checked against torch before
    it is renamed into place (``PARITY_RTOL``).
    """
    import onnx

    cell_step = checked_cell_step(cell_step)
    meta = metadata(det, cell_step)
    to = Path(to)
    model = copy.deepcopy(det.model_).to("cpu", memory_format=torch.contiguous_format).eval()
    graph = DenseScores(model, cell_step).eval()
    channels = det.modalities_.n_channels
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "graph.onnx"
        _export_graph(graph, channels, raw)
        proto = onnx.load(str(raw))
        entry = proto.metadata_props.add()
        entry.key, entry.value = ONNX_META_KEY, json.dumps(meta, allow_nan=False)
        proto.producer_name = "anomalynav"
        with atomic_file(to) as out:
            onnx.save(proto, str(out))
            _check_parity(graph, out, to, channels)
    return to
