"""``AnomalyModel``: the shared encoder plus one head (ae, svdd or nvp), and its architecture.

``AnomalyModel`` is what a fitted ``Detector`` holds and saves. Its score is written once
per head, for patches and, because every part is fully convolutional or per vector, for
whole images (``score_map``, the straightforward forward used in training):

| head | score map of a (B, C, H, W) input |
|---|---|
| ``ae`` | squared reconstruction error, mean over channels: (B, H, W) |
| ``svdd`` | ||f(x) - c||^2 (soft boundary: minus R^2): (B, H/4 - 7, W/4 - 7) |
| ``nvp`` | -log p(f(x)) under the Real-NVP density: (B, H/4 - 7, W/4 - 7) |
| ``gauss`` | Mahalanobis distance of per-channel patch mean, std (no encoder): (B, h, w) as nvp |
| ``ae`` + gauss | ``ae-gauss``: log(error / e50) + log(distance / d50) per cell: (B, h, w) as nvp |

For a 32x32 patch the map is one value (ae: the mean over its pixels), so ``score`` gives
(B,). ``score_cells`` is the one dense scoring of frames: per cell of the encoder grid, the
score of the 32x32 patch of that cell, by each module's fast dense path.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from anomalynav.errors import InputError
from anomalynav.models.autoencoder import AutoEncoder, Decoder, reconstruction_error
from anomalynav.models.cells import feature_map_size
from anomalynav.models.encoder import FEATURE_DIM, NEGATIVE_SLOPE, Encoder, feature_rows
from anomalynav.models.flow import HIDDEN, SCALE_CLAMP, FlowHead
from anomalynav.models.gauss import GaussHead
from anomalynav.models.methods import HEADS, Head
from anomalynav.models.svdd import NU, SVDDHead

#: Keys of ``Architecture.to_dict`` beyond the common ones, per head (model.json content).
_HEAD_KEYS: dict[str, tuple[str, ...]] = {
    "ae": ("fuse_gauss",), "svdd": ("soft", "nu"), "nvp": ("n_couplings", "hidden", "scale_clamp"),
    "gauss": ()}
#: Keys every head records; ``gauss`` has no encoder, so only the first two.
_COMMON_KEYS = ("in_channels", "head", "feature_dim", "negative_slope")


def _common_keys(head: str | None) -> tuple[str, ...]:
    return _COMMON_KEYS[:2] if head == "gauss" else _COMMON_KEYS


def _refine_weights(n: int, m: int, step: int, like: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Along one axis: each of n cells' lower and upper scored cell (of m) and its weight."""
    t = torch.clamp(torch.arange(n, device=like.device).to(like) / step, max=m - 1.0)
    i0 = torch.clamp(torch.floor(t).long(), max=max(m - 2, 0))
    return i0, torch.clamp(i0 + 1, max=m - 1), (t - i0).clamp(0.0, 1.0)


def refine_cells(coarse: torch.Tensor, h: int, w: int, step: int) -> torch.Tensor:
    """(B, h, w) cells from (B, ceil(h / step), ceil(w / step)) scores of every ``step``-th
    cell: exact there, linear in between, the last scored cell held beyond it (TorchScript
    compiles it, for the exported graph)."""
    r0, r1, a = _refine_weights(h, coarse.shape[1], step, coarse)
    c0, c1, b = _refine_weights(w, coarse.shape[2], step, coarse)
    rows = coarse[:, r0] * (1 - a)[None, :, None] + coarse[:, r1] * a[None, :, None]
    return rows[:, :, c0] * (1 - b)[None, None, :] + rows[:, :, c1] * b[None, None, :]


def per_sample(values: torch.Tensor) -> torch.Tensor:
    """(B, ...) per-pixel or per-cell values -> (B,) their mean per sample."""
    return values.flatten(1).mean(dim=1) if values.dim() > 1 else values


@dataclass(frozen=True)
class Architecture:
    """Sizes of an ``AnomalyModel`` (recorded in model.json as ``architecture``)."""

    in_channels: int
    head: Head
    feature_dim: int = FEATURE_DIM
    negative_slope: float = NEGATIVE_SLOPE
    soft: bool = False
    nu: float = NU
    n_couplings: int = 6
    hidden: int = HIDDEN
    scale_clamp: float = SCALE_CLAMP
    #: ``ae`` only: also score with a gauss head and fuse the two (``ae-gauss``).
    fuse_gauss: bool = False

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise InputError(f"unknown head {self.head!r}; choose from {', '.join(HEADS)}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: the common sizes plus those of this head only."""
        full = asdict(self)
        keys = (*_common_keys(self.head), *_HEAD_KEYS[self.head])
        return {k: full[k] for k in keys}

    @classmethod
    def from_dict(cls, arch: dict[str, Any]) -> Architecture:
        """Inverse of ``to_dict``; InputError for a key this head does not have."""
        allowed = {*_common_keys(arch.get("head")), *_HEAD_KEYS.get(arch.get("head"), ())}
        unknown = sorted(set(arch) - allowed)
        if unknown:
            raise InputError(f"unknown architecture keys {unknown}")
        return cls(**arch)


class AnomalyModel(nn.Module):
    """Encoder + one head (``gauss``: the head alone); ``score_map`` / ``score`` are higher
    for more anomalous input."""

    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        self.head = arch.head
        self.architecture: dict[str, Any] = arch.to_dict()
        self.decoder = self.svdd = self.flow = self.gauss = None
        self.fused = arch.head == "ae" and arch.fuse_gauss
        if arch.head == "gauss" or self.fused:
            self.gauss = GaussHead(arch.in_channels)
        if arch.head == "gauss":
            return
        self.encoder = Encoder(arch.in_channels, arch.feature_dim, arch.negative_slope)
        if arch.head == "ae":
            self.decoder = Decoder(arch.in_channels, arch.feature_dim, arch.negative_slope)
            if self.fused:
                #: held-out positives' median (ae error, gauss distance): the fusion's units.
                self.register_buffer("fusion_ref", torch.ones(2))
        elif arch.head == "svdd":
            self.svdd = SVDDHead(arch.feature_dim, soft=arch.soft, nu=arch.nu)
        else:
            self.flow = FlowHead(arch.feature_dim, arch.n_couplings, arch.hidden,
                                 arch.scale_clamp)

    def autoencoder(self) -> AutoEncoder:
        """The encoder with this model's decoder (``ae`` head only)."""
        if self.decoder is None:
            raise ValueError("this model has no decoder")
        return AutoEncoder(self.encoder, self.decoder)

    def head_loss(self, y: torch.Tensor) -> torch.Tensor:
        """Per-vector training loss of the svdd / nvp head on embeddings (B, D[, h, w])."""
        if self.svdd is not None:
            return self.svdd.loss(y)
        if self.flow is not None:
            return self.flow.nll(y)
        raise ValueError("the ae head has no loss on embeddings")

    def head_score(self, y: torch.Tensor) -> torch.Tensor:
        """Per-vector anomaly score of the svdd / nvp head on embeddings (B, D[, h, w])."""
        if self.svdd is not None:
            return self.svdd.score(y)
        if self.flow is not None:
            return self.flow.nll(y)
        raise ValueError("the ae head has no score on embeddings")

    def score_map(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, h, w) anomaly scores; see the module docstring for h, w
        (``ae-gauss``: the fused cell scores, as ``score_cells``)."""
        if self.head == "gauss":
            return self.gauss.score_map(x)
        if self.fused:
            return self.score_cells(x)
        if self.decoder is not None:
            return reconstruction_error(x, self.decoder(self.encoder(x)))
        return self.head_score(self.encoder(x))

    def score(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, 32, 32) patches -> (B,) anomaly scores."""
        if self.fused:
            return self.fuse(*self.components(x))
        return per_sample(self.score_map(x))

    def components(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``ae-gauss``: the (B,) reconstruction errors and gauss distances of patches."""
        assert self.fused and self.decoder is not None
        error = per_sample(reconstruction_error(x, self.decoder(self.encoder(x))))
        return error, per_sample(self.gauss.score_map(x))

    def fuse(self, error: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        """log(error / e50) + log(distance / d50): the product of the two scores, each in
        units of its held-out positives' median, so neither dominates by its scale."""
        tiny = torch.finfo(error.dtype).tiny
        return (torch.log(error.clamp_min(tiny) / self.fusion_ref[0])
                + torch.log(distance.clamp_min(tiny) / self.fusion_ref[1]))

    def score_cells(self, x: torch.Tensor, step: int = 1) -> torch.Tensor:
        """Cell scores (B, h, w) of a (B, C, H, W) float32 frame batch (H, W >= 32).

        Cell (i, j) scores the 32x32 patch at rows 4i.., columns 4j.. and equals ``score``
        of that patch (to float32 rounding). With ``step`` > 1 the heads and the encoder's
        last two layers score only every ``step``-th cell along each axis (the rest are
        interpolated by ``refine_cells``), the head being most of the cost; ``gauss`` (two average
        pools) and the gauss half of ``ae-gauss`` always score every cell. Fast dense paths
        of the modules; runs under ``torch.inference_mode``.
        """
        with torch.inference_mode():
            if self.head == "gauss":
                return self.gauss.score_map(x)
            b, (h, w) = x.shape[0], feature_map_size(x.shape[2], x.shape[3])
            y = self.encoder.dense(x, step)
            hs, ws = y.shape[2], y.shape[3]
            if self.decoder is not None:
                coarse = self.decoder.cell_errors(x, y, step=step)
            elif self.svdd is not None:
                coarse = self.svdd.score_rows(feature_rows(y)).reshape(b, hs, ws)
            else:
                assert self.flow is not None
                coarse = self.flow.nll_rows(feature_rows(y)).reshape(b, hs, ws)
            cells = coarse if step == 1 else refine_cells(coarse, h, w, step)
            return self.fuse(cells, self.gauss.score_map(x)) if self.fused else cells
