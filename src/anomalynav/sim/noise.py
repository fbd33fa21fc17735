"""Deterministic random fields for terrain, textures and sensor artefacts."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtr


def smooth_noise(shape: tuple[int, int], rng: np.random.Generator, scale: float) -> np.ndarray:
    """(H, W) float32 smooth noise, about unit standard deviation, feature size ``scale`` px.

    A coarse grid of normal samples (one per ``scale`` pixels) upsampled bicubically.
    """
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / scale)) + 3), max(2, int(np.ceil(w / scale)) + 3)
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(coarse, (round(gw * scale), round(gh * scale)),
                     interpolation=cv2.INTER_CUBIC)
    oy, ox = int(scale), int(scale)
    out = big[oy:oy + h, ox:ox + w]
    return (out / (out.std() + 1e-6)).astype(np.float32)


def periodic_noise(size: int, rng: np.random.Generator, beta: float = 2.0,
                   aspect: float = 1.0) -> np.ndarray:
    """(size, size) float32 tileable noise with a 1/f^beta spectrum, zero mean, unit std.

    ``aspect`` > 1 stretches features along the rows' axis (vertical grain, e.g. bark).
    """
    fy = np.fft.fftfreq(size)[:, None] * aspect
    fx = np.fft.fftfreq(size)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    spectrum = (rng.standard_normal((size, size)) + 1j * rng.standard_normal((size, size)))
    spectrum /= f ** (beta / 2.0)
    spectrum[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spectrum))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def seamless(img: np.ndarray) -> np.ndarray:
    """Make a square image tile without seams by blending it with its half-shifted copy."""
    n = img.shape[0]
    ramp = 1.0 - np.abs(np.linspace(-1.0, 1.0, n, dtype=np.float32))
    w = np.minimum(ramp[:, None], ramp[None, :])
    w = w[..., None] if img.ndim == 3 else w
    shifted = np.roll(img, (n // 2, n // 2), axis=(0, 1))
    return (w * img + (1.0 - w) * shifted).astype(np.float32)


def uniform_field(shape: tuple[int, int], rng: np.random.Generator, blob: float) -> np.ndarray:
    """(H, W) float32 spatially correlated field with uniform [0, 1] marginals (blobs ~ px)."""
    g = smooth_noise(shape, rng, max(blob, 1.0))
    return ndtr(g).astype(np.float32)
