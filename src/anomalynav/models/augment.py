"""Photometric augmentation of training patches: exposure, colour cast and sensor noise.

A robot learns its terrain on the days it walked, usually in one light; the same ground at
twilight or in rain is tinted and noisier, and its camera's auto-exposure and white balance
miss their targets by a few tens of per cent from frame to frame. Training on patches whose
RGB channels are randomly re-exposed (gain 0.7-1.4), tinted and noised teaches the models
that light is not terrain. Geometric channels (D, G, N, A) are never touched: they do not
change with the light.

The gain range was 0.15-1.3 while the simulator's twilight had no auto-exposure (frames a
fifth as bright as the sun's). On the validation set rebuilt with auto-exposure
(docs/quality.md) that range taught the autoencoder that ground at a fifth of its brightness
is normal, dark mud and ash included: ae, seed 0, mean AUROC 0.908 with it, 0.934 with
0.7-1.4.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class Photometric:
    """Random re-exposure of the RGB channels (0..2) of a (B, C, H, W) batch in [0, 1].

    Attributes:
        gain: range of the exposure factor, drawn log-uniformly per patch.
        cast: per-channel colour factor drawn uniformly from 1 +- cast.
        noise: largest standard deviation of added Gaussian noise (drawn per patch).
        copies: augmented copies of the training set beside the originals for a head
            trained on cached features (nvp-fixed's flow).
    """

    gain: tuple[float, float] = (0.7, 1.4)
    cast: float = 0.15
    noise: float = 0.03
    copies: int = 4

    def __post_init__(self) -> None:
        lo, hi = self.gain
        if not (0 < lo <= hi and 0 <= self.cast < 1 and self.noise >= 0 and self.copies >= 0):
            raise ValueError(f"bad photometric augmentation {self}")

    def __call__(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """A re-exposed copy of ``x`` (RGB channels 0..2 only); draws from ``generator``."""
        b = x.shape[0]
        lo, hi = (math.log(v) for v in self.gain)
        u = torch.rand((b, 5), generator=generator)
        gain = torch.exp(lo + (hi - lo) * u[:, :1])
        factor = (gain * (1 + self.cast * (2 * u[:, 1:4] - 1))).to(x)
        sigma = (self.noise * u[:, 4]).to(x)
        noise = torch.randn(x[:, :3].shape, generator=generator).to(x)
        rgb = x[:, :3] * factor.view(b, 3, 1, 1) + sigma.view(b, 1, 1, 1) * noise
        return torch.cat([rgb.clamp(0.0, 1.0), x[:, 3:]], dim=1).contiguous(
            memory_format=torch.channels_last)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (recorded in model.json with the training settings)."""
        return asdict(self)


__all__ = ["Photometric"]
