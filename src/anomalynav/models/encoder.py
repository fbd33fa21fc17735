"""The paper's feature encoder f(x) -> y, shared by every anomaly detection method.

Three 5x5 convolution blocks with leaky ReLU (max-pool 2 after the first two) and a final
1x1 convolution; channels [c, 32, 64, 128, 128]. No bias, no batch norm and no padding (as in
the paper and Deep SVDD, where a bias would let the network map everything onto the centre),
so it is fully convolutional: a 32x32 patch gives one 128-d vector, (B, 128, 1, 1), and an
H x W image gives a (B, 128, H/4 - 7, W/4 - 7) feature map (H, W multiples of 4), one vector
per 32x32 receptive field at a stride of 4 pixels.

``Encoder.dense`` is the fast pass of the same network over a whole frame: channels-last, and
leaky ReLU applied after max-pooling (the two commute because leaky ReLU is increasing),
which halves the element-wise traffic of the first two blocks.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

#: Width of the embedding y.
FEATURE_DIM = 128
#: Slope of the leaky ReLUs (PyTorch's default, as in Deep SVDD).
NEGATIVE_SLOPE = 0.01


def feature_rows(y: torch.Tensor) -> torch.Tensor:
    """(B, D, h, w) feature map -> (B*h*w, D) rows, row-major over (b, i, j).

    Free (a view) for a channels-last map.
    """
    return y.permute(0, 2, 3, 1).reshape(-1, y.shape[1])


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

    def dense(self, x: torch.Tensor, step: int = 1) -> torch.Tensor:
        """Feature map of a (B, C, H, W) frame batch: ``self(x)[:, :, ::step, ::step]``.

        The fast form: channels-last, leaky ReLU after max-pool instead of before, and the
        last two convolutions only at every ``step``-th cell (the third at stride ``step``:
        exact, and step^2 fewer of its operations, a third of the network's).
        """
        net = self.net
        slope = float(net[1].negative_slope)
        x = x.contiguous(memory_format=torch.channels_last)
        y = F.conv2d(x, net[0].weight)
        y = F.leaky_relu_(F.max_pool2d(y, 2), slope)
        y = F.conv2d(y, net[3].weight)
        y = F.leaky_relu_(F.max_pool2d(y, 2), slope)
        y = F.leaky_relu_(F.conv2d(y, net[6].weight, stride=step), slope)
        return F.conv2d(y, net[8].weight)
