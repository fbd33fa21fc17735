"""``GaussHead``: the trivial baseline, a Gaussian over per-channel patch statistics.

A patch is described by the mean and the standard deviation of each channel over its 32x32
pixels (2C numbers); the score is the squared Mahalanobis distance of that vector to the
training patches' mean under a Ledoit-Wolf shrunk covariance (scikit-learn). It has no
encoder and trains in a second, so every learned method is compared against it: a network
that does not beat ten lines of statistics is not worth shipping.

The statistics of every 32x32 window at stride 4 come from two average pools, so the dense
map of a frame equals ``score`` of the patch cut at each cell, like the other heads.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.covariance import LedoitWolf
from torch import nn

from anomalynav.models.cells import PATCH, STRIDE


def _window_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean of every 32x32 window at stride 4, as a column pool then a row pool (the same
    mean; 16x fewer additions than one 32x32 pool, 4x faster on a frame)."""
    return F.avg_pool2d(F.avg_pool2d(x, (PATCH, 1), (STRIDE, 1)), (1, PATCH), (1, STRIDE))


def patch_statistics(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 2C, H/4 - 7, W/4 - 7): per-channel mean, then standard deviation,
    of each 32x32 window at stride 4 (for a 32x32 patch: (B, 2C, 1, 1))."""
    mean = _window_mean(x)
    square = _window_mean(x * x)
    std = (square - mean * mean).clamp_min(0.0).sqrt()
    return torch.cat([mean, std], dim=1)


class GaussHead(nn.Module):
    """Squared Mahalanobis distance of ``patch_statistics`` to the training distribution.

    Buffers: ``mean`` (2C,) and ``precision`` (2C, 2C), the inverse of the Ledoit-Wolf
    covariance; both are zero / identity until ``fit``.
    """

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        dim = 2 * in_channels
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("precision", torch.eye(dim))

    def fit(self, features: torch.Tensor) -> GaussHead:
        """Set mean and precision from (N, 2C) training statistics (float64 estimate)."""
        est = LedoitWolf().fit(features.detach().double().cpu().numpy())
        self.mean.copy_(torch.from_numpy(est.location_))
        self.precision.copy_(torch.from_numpy(np.asarray(est.precision_)))
        return self

    def score_rows(self, rows: torch.Tensor) -> torch.Tensor:
        """(N, 2C) statistics -> (N,) squared Mahalanobis distances."""
        d = rows - self.mean
        return ((d @ self.precision) * d).sum(dim=1)

    def score_map(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) frames or patches -> (B, H/4 - 7, W/4 - 7) scores."""
        stats = patch_statistics(x)
        b, d, h, w = stats.shape
        rows = stats.permute(0, 2, 3, 1).reshape(-1, d)
        return self.score_rows(rows).reshape(b, h, w)


__all__ = ["GaussHead", "patch_statistics"]
