"""Convolutional autoencoder: the paper's encoder plus a mirrored decoder.

The decoder mirrors the encoder with transposed convolutions (no bias, no padding) and
nearest-neighbour x2 up-sampling in place of the max-pools, ending in tanh. It undoes the
encoder's shapes exactly: (B, 128, 1, 1) -> (B, C, 32, 32), and a (B, 128, H/4 - 7, W/4 - 7)
map -> (B, C, H, W) when H and W are multiples of 4. It is used as the `ae` method
(reconstruction error is the anomaly score) and to pretrain the encoder of the `-pre`
methods and of `nvp-fixed`.
"""

from __future__ import annotations

import torch
from torch import nn

from anomalynav.models.encoder import FEATURE_DIM, NEGATIVE_SLOPE, Encoder


class Decoder(nn.Module):
    """(B, 128, h, w) -> (B, C, 4h + 28, 4w + 28) reconstruction in [-1, 1]."""

    def __init__(self, out_channels: int, feature_dim: int = FEATURE_DIM,
                 negative_slope: float = NEGATIVE_SLOPE) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.net = nn.Sequential(
            nn.ConvTranspose2d(feature_dim, 128, 1, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.ConvTranspose2d(128, 64, 5, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.ConvTranspose2d(64, 32, 5, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.ConvTranspose2d(32, out_channels, 5, bias=False),
            nn.Tanh(),
        )

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        """Decode an embedding (map); see the class docstring for shapes."""
        return self.net(y)


def reconstruction_error(x: torch.Tensor, x_hat: torch.Tensor) -> torch.Tensor:
    """Squared error averaged over channels: (B, C, H, W) x2 -> (B, H, W)."""
    return (x_hat - x).square().mean(dim=1)


class AutoEncoder(nn.Module):
    """Encoder + decoder; ``error_map(x)`` is the per-pixel anomaly score of the `ae` method."""

    def __init__(self, encoder: Encoder, decoder: Decoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> reconstruction of the same shape (H, W multiples of 4)."""
        return self.decoder(self.encoder(x))

    def error_map(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, H, W) squared reconstruction error, mean over channels."""
        return reconstruction_error(x, self(x))

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B,) per-sample mean squared error (the paper's L_AE = C_AE)."""
        return self.error_map(x).flatten(1).mean(dim=1)
