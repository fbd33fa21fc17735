"""Geometry of a dense score map: where the encoder's cells lie in the frame, and upsampling.

The encoder is fully convolutional without padding, so an H x W frame gives an h x w grid
of cells, ``h = feature_map_size(H)`` (about H/4 - 7), one per 32x32 receptive field at a
stride of 4 pixels (paper Sec. III-E): cell (i, j) sees rows ``4i .. 4i + 31`` and columns
``4j .. 4j + 31``. Its value is exactly the score of the 32x32 patch cut there, and it is
placed at the pixel ``(u, v) = (4j + 16, 4i + 16)``, the centre pixel of that patch under
the convention of ``anomalynav.pipeline.extract.cut_patches`` (a patch cut "at centre
(u, v)" spans ``v - 16 .. v + 15``), so a dense value equals the patch score at the same
centre, as the training patches were cut. The cell grid is upsampled to pixels by bilinear
interpolation between cell centres (``cells_to_pixels``). Pixels without a full 32x32 patch
around them (the 16 rows / columns at the top and left, the 15 at the bottom and right, plus
up to 3 more where H or W is not a multiple of 4) are NaN: unknown.
"""

from __future__ import annotations

import numpy as np

#: Side of the training patches; the encoder's receptive field.
PATCH = 32
#: Total down-sampling of the encoder (two max-pools of 2).
STRIDE = 4
#: Pixel offset of a cell's centre from the top-left corner of its receptive field.
CENTRE_OFFSET = PATCH // 2

__all__ = ["CENTRE_OFFSET", "PATCH", "STRIDE", "cell_centres", "cells_to_pixels",
           "feature_map_size"]


def _cells_along(n: int) -> int:
    """Cells of the encoder's output along an axis of n pixels."""
    return ((n - 4) // 2 - 4) // 2 - 4


def feature_map_size(height: int, width: int) -> tuple[int, int]:
    """Size (h, w) of the encoder's output (its cell grid) for an H x W input (TorchScript
    compiles it, for the exported graph)."""
    return _cells_along(height), _cells_along(width)


def cell_centres(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rows (h,) and columns (w,) of the cell centres of an H x W frame (int64)."""
    h, w = feature_map_size(height, width)
    return (np.arange(max(h, 0)) * STRIDE + CENTRE_OFFSET,
            np.arange(max(w, 0)) * STRIDE + CENTRE_OFFSET)


def _axis_weights(n_pixels: int, n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray]:
    """Pixels with a full patch along one axis, their lower cell and interpolation weight."""
    pix = np.arange(CENTRE_OFFSET, n_pixels - CENTRE_OFFSET + 1)
    t = np.clip((pix - CENTRE_OFFSET) / STRIDE, 0.0, n_cells - 1.0)
    i0 = np.minimum(np.floor(t).astype(np.intp), max(n_cells - 2, 0))
    i1 = np.minimum(i0 + 1, n_cells - 1)
    return pix, i0, i1, (t - i0).astype(np.float32)


def cells_to_pixels(cells: np.ndarray, height: int, width: int) -> np.ndarray:
    """Upsample an (h, w) cell map to an (H, W) float32 pixel map aligned with the frame.

    Bilinear between cell centres ``(4j + 16, 4i + 16)``; pixels ``v`` with a full patch
    (``16 <= v <= H - 16``) beyond the last centre take the nearest cell (at most 3 px);
    pixels without a full patch are NaN. ``cells`` must be ``feature_map_size(H, W)``.
    """
    cells = np.asarray(cells, dtype=np.float32)
    h, w = feature_map_size(height, width)
    if cells.shape != (h, w) or h < 1 or w < 1:
        raise ValueError(f"cells of shape {cells.shape} do not fit a {height}x{width} frame "
                         f"(expected {(h, w)})")
    rows, r0, r1, a = _axis_weights(height, h)
    cols, c0, c1, b = _axis_weights(width, w)
    top = cells[r0] * (1 - a)[:, None] + cells[r1] * a[:, None]
    out = np.full((height, width), np.nan, dtype=np.float32)
    out[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = (top[:, c0] * (1 - b)[None, :]
                                                      + top[:, c1] * b[None, :])
    return out

