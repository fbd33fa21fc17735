"""Networks of the eight methods: the shared encoder plus one head (ae, svdd or nvp).

``AnomalyModel`` is what a fitted ``Detector`` holds and saves. Its score is written once
per head, for patches and, because every part is fully convolutional or per vector, for
whole images:

| head | score map of a (B, C, H, W) input |
|---|---|
| ``ae`` | squared reconstruction error, mean over channels: (B, H, W) |
| ``svdd`` | ||f(x) - c||^2 (soft boundary: minus R^2): (B, H/4 - 7, W/4 - 7) |
| ``nvp`` | -log p(f(x)) under the Real-NVP density: (B, H/4 - 7, W/4 - 7) |

For a 32x32 patch the map is one value (ae: the mean over its pixels), so ``score`` gives
(B,).
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import nn

from anomalynav.models.autoencoder import AutoEncoder, Decoder, reconstruction_error
from anomalynav.models.encoder import FEATURE_DIM, NEGATIVE_SLOPE, Encoder
from anomalynav.models.flow import HIDDEN, SCALE_CLAMP, FlowHead, RealNVP
from anomalynav.models.svdd import NU, SVDDHead

Head = Literal["ae", "svdd", "nvp"]
HEADS: tuple[Head, ...] = ("ae", "svdd", "nvp")

__all__ = ["HEADS", "AnomalyModel", "AutoEncoder", "Decoder", "Encoder", "FlowHead", "Head",
           "RealNVP", "SVDDHead", "per_sample"]


def per_sample(values: torch.Tensor) -> torch.Tensor:
    """(B, ...) per-pixel or per-cell values -> (B,) their mean per sample."""
    return values.flatten(1).mean(dim=1) if values.dim() > 1 else values


class AnomalyModel(nn.Module):
    """Encoder + one head; ``score_map`` / ``score`` are higher for more anomalous input."""

    def __init__(self, in_channels: int, head: Head, *, feature_dim: int = FEATURE_DIM,
                 negative_slope: float = NEGATIVE_SLOPE, soft: bool = False, nu: float = NU,
                 n_couplings: int = 6, hidden: int = HIDDEN,
                 scale_clamp: float = SCALE_CLAMP) -> None:
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose from {HEADS}")
        self.head = head
        self.architecture: dict[str, Any] = {
            "in_channels": in_channels, "head": head, "feature_dim": feature_dim,
            "negative_slope": negative_slope}
        self.encoder = Encoder(in_channels, feature_dim, negative_slope)
        self.decoder = self.svdd = self.flow = None
        if head == "ae":
            self.decoder = Decoder(in_channels, feature_dim, negative_slope)
        elif head == "svdd":
            self.svdd = SVDDHead(feature_dim, soft=soft, nu=nu)
            self.architecture.update(soft=soft, nu=nu)
        else:
            self.flow = FlowHead(feature_dim, n_couplings, hidden, scale_clamp)
            self.architecture.update(n_couplings=n_couplings, hidden=hidden,
                                     scale_clamp=scale_clamp)

    @classmethod
    def from_architecture(cls, arch: dict[str, Any]) -> AnomalyModel:
        """Rebuild an (untrained) model from its ``architecture`` dict."""
        kwargs = dict(arch)
        return cls(kwargs.pop("in_channels"), kwargs.pop("head"), **kwargs)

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
        """(B, C, H, W) -> (B, h, w) anomaly scores; see the module docstring for h, w."""
        if self.decoder is not None:
            return reconstruction_error(x, self.decoder(self.encoder(x)))
        return self.head_score(self.encoder(x))

    def score(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, 32, 32) patches -> (B,) anomaly scores."""
        return per_sample(self.score_map(x))
