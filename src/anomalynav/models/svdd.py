"""Deep SVDD (Ruff et al., ICML 2018): one-class hypersphere around the embeddings.

The centre c is the mean embedding of an initial forward pass, with entries |c_i| < 0.1
pushed to +-0.1 (a centre at zero is trivially reachable by a bias-free network that
shrinks its weights). Hard boundary: loss ||y - c||^2. Soft boundary: loss
R^2 + (1/nu) max(0, ||y - c||^2 - R^2), with R not learned by gradient but set after every
batch (once the warm-up is over) to the (1 - nu) quantile of the batch's distances, as in
the authors' code. Score: ||y - c||^2, minus R^2 for the soft boundary.

Centre and radius are buffers, so they are saved with the weights.
"""

from __future__ import annotations

import torch
from torch import nn

#: Share of training samples allowed outside the soft boundary.
NU = 0.1
#: Centre entries closer to zero than this are pushed to +-EPS.
CENTER_EPS = 0.1


class SVDDHead(nn.Module):
    """Centre c (D,) and radius R (scalar) buffers; distances per vector."""

    def __init__(self, dim: int, soft: bool, nu: float = NU) -> None:
        super().__init__()
        self.soft = soft
        self.nu = nu
        self.register_buffer("center", torch.zeros(dim))
        self.register_buffer("radius", torch.zeros(()))

    @torch.no_grad()
    def set_center(self, y: torch.Tensor, eps: float = CENTER_EPS) -> None:
        """c = mean of (N, D) embeddings, entries with |c_i| < eps pushed to +-eps."""
        c = y.mean(dim=0)
        small = c.abs() < eps
        c[small & (c < 0)] = -eps
        c[small & (c >= 0)] = eps
        self.center.copy_(c)

    def distance(self, y: torch.Tensor) -> torch.Tensor:
        """||y - c||^2: (B, D) -> (B,), or a (B, D, h, w) map -> (B, h, w)."""
        return (y.movedim(1, -1) - self.center).square().sum(dim=-1)

    def loss(self, y: torch.Tensor) -> torch.Tensor:
        """Per-sample training loss; its batch mean is the paper's L_Hard or L_Soft."""
        dist = self.distance(y)
        if not self.soft:
            return dist
        r2 = self.radius.square()
        return r2 + torch.relu(dist - r2) / self.nu

    def score(self, y: torch.Tensor) -> torch.Tensor:
        """Anomaly score per vector: ||y - c||^2 (soft boundary: minus R^2)."""
        dist = self.distance(y)
        return dist - self.radius.square() if self.soft else dist

    def score_rows(self, rows: torch.Tensor) -> torch.Tensor:
        """``score`` of (N, D) embedding rows -> (N,), the dense form (in-place square)."""
        dist = (rows - self.center).square_().sum(dim=1)
        return dist - self.radius.square() if self.soft else dist

    @torch.no_grad()
    def update_radius(self, dist: torch.Tensor) -> None:
        """R = (1 - nu) quantile of sqrt(distances) of a batch (soft boundary only)."""
        if self.soft:
            q = torch.quantile(dist.detach().flatten().sqrt().double(), 1.0 - self.nu)
            self.radius.copy_(q.to(self.radius.dtype))
