"""The paper's feature encoder f(x) -> y, shared by every anomaly detection method.

Three 5x5 convolution blocks with leaky ReLU (max-pool 2 after the first two) and a final
1x1 convolution; channels [c, 32, 64, 128, 128]. No bias, no batch norm and no padding (as in
the paper and Deep SVDD, where a bias would let the network map everything onto the centre),
so it is fully convolutional: a 32x32 patch gives one 128-d vector, (B, 128, 1, 1), and an
H x W image gives a (B, 128, H/4 - 7, W/4 - 7) feature map (H, W multiples of 4), one vector
per 32x32 receptive field at a stride of 4 pixels.
"""

from __future__ import annotations

import torch
from torch import nn

#: Width of the embedding y.
FEATURE_DIM = 128
#: Slope of the leaky ReLUs (PyTorch's default, as in Deep SVDD).
NEGATIVE_SLOPE = 0.01
#: Side of the training patches; the encoder's receptive field.
PATCH = 32
#: Total down-sampling of the encoder (two max-pools of 2).
STRIDE = 4


def feature_map_size(height: int, width: int) -> tuple[int, int]:
    """Size (h, w) of the encoder's output for an H x W input."""
    def one(n: int) -> int:
        return ((n - 4) // 2 - 4) // 2 - 4
    return one(height), one(width)


class Encoder(nn.Module):
    """(B, C, H, W) float32 -> (B, 128, H/4 - 7, W/4 - 7); a 32x32 patch -> (B, 128, 1, 1)."""

    def __init__(self, in_channels: int, feature_dim: int = FEATURE_DIM,
                 negative_slope: float = NEGATIVE_SLOPE) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.feature_dim = feature_dim
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 32, 5, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 5, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.MaxPool2d(2),
            nn.Conv2d(64, 128, 5, bias=False),
            nn.LeakyReLU(negative_slope),
            nn.Conv2d(128, feature_dim, 1, bias=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Embed patches or images; see the module docstring for shapes."""
        return self.net(x)
