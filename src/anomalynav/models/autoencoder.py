"""Convolutional autoencoder: the paper's encoder plus a mirrored decoder.

The decoder mirrors the encoder with transposed convolutions (no bias, no padding) and
nearest-neighbour x2 up-sampling in place of the max-pools, ending in tanh. It undoes the
encoder's shapes exactly: (B, 128, 1, 1) -> (B, C, 32, 32), and a (B, 128, H/4 - 7, W/4 - 7)
map -> (B, C, H, W) when H and W are multiples of 4. It is used as the `ae` method
(reconstruction error is the anomaly score) and to pretrain the encoder of the `-pre`
methods and of `nvp-fixed`.

``Decoder.cell_errors`` is the dense form of the ``ae`` score over a frame: every cell's
embedding is decoded on its own (as in training, so each cell's value is its patch's
reconstruction error), with each "nearest x2 up-sampling + 5x5 transposed convolution" pair
folded into one stride-2 6x6 transposed convolution (exact; ~4x fewer operations), the last
one run as a sub-pixel 3x3 convolution with 4x the output channels (a 7-channel transposed
convolution is slow) compared with the pixel-unshuffled input.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from anomalynav.models.cells import PATCH, STRIDE
from anomalynav.models.encoder import FEATURE_DIM, NEGATIVE_SLOPE, Encoder, feature_rows

#: Cells decoded per block by ``Decoder.cell_errors`` (whole rows of cells, at least one).
AE_BLOCK = 256


def fused_up_convt(weight: torch.Tensor) -> torch.Tensor:
    """Weights of ConvT(stride 2, k+1) equal to nearest-x2 up-sampling then ConvT(k).

    ``out[o] = sum_q x[q] (w[o - 2q] + w[o - 2q - 1])``, so the fused kernel is the 2x2 box
    sum of the original one, zero-padded: (Cin, Cout, k, k) -> (Cin, Cout, k + 1, k + 1).
    """
    w = F.pad(weight, (0, 1, 0, 1))
    return w + w.roll(1, 2) + w.roll(1, 3) + w.roll(1, 2).roll(1, 3)


def subpixel(weight: torch.Tensor) -> torch.Tensor:
    """Conv weights (4 Cout, Cin, 3, 3) with ``pixel_shuffle(conv2d(x, g, padding=2), 2)``
    equal to ``conv_transpose2d(x, weight, stride=2)`` for a (Cin, Cout, 6, 6) kernel.

    Output pixel 2a + p gets taps k = 2i + p of inputs a - i (i = 0, 1, 2): per phase p a
    3x3 correlation with the flipped taps; the four phases become 4 Cout output channels
    (index c * 4 + 2p + q, pixel_shuffle's order).
    """
    cin, cout = weight.shape[:2]
    g = weight.reshape(cin, cout, 3, 2, 3, 2).flip(2).flip(4)   # (cin, c, i, p, j, q)
    return g.permute(1, 3, 5, 0, 2, 4).reshape(4 * cout, cin, 3, 3)


def tanh_by_sigmoid_(v: torch.Tensor) -> torch.Tensor:
    """``tanh`` in place, as ``2 sigmoid(2 v) - 1`` (equal to 1.2e-7): torch's CPU tanh (a
    1-ulp vector kernel) is ~2.5x slower, and the per-cell decoding of an 848x480 frame
    spent ~0.3 s of its ~2.4 s in it."""
    return torch.sigmoid_(v.mul_(2.0)).mul_(2.0).sub_(1.0)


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
        """Decode an embedding (map); see the class docstring for shapes.

        The same map as ``self.net(y)`` (to float rounding), with each "nearest x2
        up-sampling + 5x5 transposed convolution" pair run as one stride-2 6x6 transposed
        convolution: ~2.8x fewer operations there, ~1.5x faster training steps on a CPU.
        """
        net = self.net
        slope = net[1].negative_slope
        v = F.leaky_relu(net[2](F.leaky_relu(net[0](y), slope)), slope)
        v = F.leaky_relu(F.conv_transpose2d(v, fused_up_convt(net[5].weight), stride=2), slope)
        return torch.tanh(F.conv_transpose2d(v, fused_up_convt(net[8].weight), stride=2))

    def cell_plan(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                                  float]:
        """Weights for per-cell decoding: two GEMMs, a fused stride-2 ConvT and a sub-pixel
        convolution (the last up-sampling + ConvT, with 4x the output channels)."""
        net = self.net
        w1 = net[0].weight.detach()[:, :, 0, 0].contiguous()               # (D, 128)
        w2 = net[2].weight.detach().reshape(net[2].weight.shape[0], -1)     # (128, 64*5*5)
        w3 = fused_up_convt(net[5].weight.detach())                        # (64, 32, 6, 6)
        w4 = subpixel(fused_up_convt(net[8].weight.detach()))             # (4C, 32, 3, 3)
        return (w1, w2.contiguous(), w3.contiguous(memory_format=torch.channels_last),
                w4.contiguous(memory_format=torch.channels_last), float(net[1].negative_slope))

    def cell_errors(self, x: torch.Tensor, y: torch.Tensor, block: int = AE_BLOCK,
                    step: int = 1) -> torch.Tensor:
        """Per-cell patch reconstruction error (B, h, w), the dense form of the ``ae`` score.

        Every cell's embedding is decoded on its own to a 32x32 patch and compared with the
        32x32 input window of that cell: the score of the patch cut there, to float rounding
        (the last layer's tanh here is ``tanh_by_sigmoid_``, within 1.2e-7). Call without
        autograd.

        Args:
            x: (B, C, H, W) float32 input; y: its (B, 128, h, w) encoder map, or every
                ``step``-th cell of it along each axis (``y[:, :, ::step, ::step]``).
            step: the cell step of ``y``: its cells lie ``4 step`` px apart in ``x``.
            block: cells decoded at once, as whole rows of cells (at least one row).
        """
        w1, w2, w3, w4, slope = self.cell_plan()
        b, _, hh, ww = y.shape
        vec = feature_rows(y).reshape(b, hh, ww, -1)
        # The last layer's output stays in pixel_unshuffle order (4C, 16, 16); the targets
        # are cut from the pixel-unshuffled frame, whose 16x16 windows at stride 2 step are
        # exactly the unshuffled 32x32 patches at stride 4 step. The windows stay a view
        # until a group of rows is compared: all of a frame's would be ~660 MB (848x480).
        stride = STRIDE * step
        xu = F.pixel_unshuffle(x[:, :, :stride * (hh - 1) + PATCH, :stride * (ww - 1) + PATCH],
                               2)
        half = PATCH // 2
        windows = xu.unfold(2, half, stride // 2).unfold(3, half, stride // 2)  # (B,4C,h,w,16,16)
        out = torch.empty(b, hh, ww, dtype=x.dtype, device=x.device)
        group = max(1, block // ww)
        c64 = w3.shape[0]
        for i in range(b):
            for r0 in range(0, hh, group):
                r1 = min(r0 + group, hh)
                v = F.leaky_relu_(vec[i, r0:r1].reshape(-1, vec.shape[3]) @ w1, slope)
                v = F.leaky_relu_(v @ w2, slope).reshape(-1, c64, 5, 5)
                v = v.contiguous(memory_format=torch.channels_last)
                v = F.leaky_relu_(F.conv_transpose2d(v, w3, stride=2), slope)
                v = tanh_by_sigmoid_(F.conv2d(v, w4, padding=2))
                target = windows[i, :, r0:r1].permute(1, 2, 0, 3, 4).reshape(v.shape)
                out[i, r0:r1] = (v - target).square_().mean(dim=(1, 2, 3)).reshape(r1 - r0, ww)
        return out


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
