"""The gauss head's distribution, refitted from a stream: Ledoit-Wolf on the pool's rows,
blended with the starting model's Gaussian.

Why the gauss head learns online: its whole state is a mean and a covariance, so a refit
from a few hundred rows is exact and takes milliseconds, and its score (a squared
Mahalanobis distance, about chi-square with D degrees of freedom on ground it knows) keeps
its units from one update to the next. A starting model is not thrown away: its Gaussian
counts as ``weight`` rows, and the blend is the moment-matched mixture of the two, so what
it knew still counts while the robot's own footholds take over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from sklearn.covariance import LedoitWolf

from anomalynav.models.gauss import GaussHead

__all__ = ["Gaussian", "blend", "fit_rows", "from_head", "set_head"]


@dataclass(frozen=True, eq=False)
class Gaussian:
    """A mean (D,), a covariance (D, D), both float64, and how many rows it stands for."""

    mean: np.ndarray
    cov: np.ndarray
    weight: float


def from_head(head: GaussHead, weight: float) -> Gaussian:
    """The Gaussian a fitted head scores with, counted as ``weight`` rows."""
    precision = head.precision.detach().double().cpu().numpy()
    return Gaussian(head.mean.detach().double().cpu().numpy(), np.linalg.inv(precision),
                    float(weight))


def fit_rows(rows: np.ndarray) -> Gaussian:
    """Ledoit-Wolf estimate of (n, D) rows (n >= 2), weight n."""
    est = LedoitWolf().fit(np.asarray(rows, dtype=np.float64))
    return Gaussian(est.location_, np.asarray(est.covariance_), float(len(rows)))


def blend(prior: Gaussian | None, fitted: Gaussian) -> Gaussian:
    """The moment-matched mixture of ``prior`` and ``fitted``, in proportion to their
    weights (``fitted`` alone when there is no prior)."""
    if prior is None or prior.weight <= 0:
        return fitted
    total = prior.weight + fitted.weight
    w = fitted.weight / total
    d = fitted.mean - prior.mean
    mean = prior.mean + w * d
    cov = (1 - w) * prior.cov + w * fitted.cov + w * (1 - w) * np.outer(d, d)
    return Gaussian(mean, cov, total)


def set_head(head: GaussHead, g: Gaussian) -> None:
    """Make ``head`` score with ``g`` (its mean and the inverse covariance, in place)."""
    precision = np.linalg.inv(0.5 * (g.cov + g.cov.T))
    head.mean.copy_(torch.from_numpy(g.mean))
    head.precision.copy_(torch.from_numpy(0.5 * (precision + precision.T)))
