"""Depth speckles: small isolated blobs of false returns (rain drops, spray, flying pixels).

A rain drop in front of the lens returns a depth of 0.25-1.2 m over a few pixels. Left in
the frame, it does harm in two places. The fusion projects it onto the ground just in
front of the feet, where nothing else is measured. And the model's geometry channels
(gravity-aligned points, FALS normals over a 15 px window) are spoilt around every drop:
on the rain validation sortie (world 10) the ae-gauss model called 25 % of the free pixels
within 2 m anomalous on raw depth, and 6.7 % once the drops were filled; in sun nothing
changed (3.8 %). Like RealSense's post-processing, ``despeckled`` drops them
(``cv2.filterSpeckles``) and ``speckles_filled`` also fills them from the nearest valid
depth, so the network input keeps no holes where the ground behind the drop was measured.
Blobs are told apart in inverse depth (a stereo camera's noise is constant in disparity),
so the noisy far ground is never taken for speckles.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

__all__ = ["FILL_REACH_PX", "SPECKLE_DIFF_M", "SPECKLE_PX", "despeckled", "speckles_filled"]

#: Depth blobs of at most this many pixels that stand apart from their surroundings by
#: more than ``SPECKLE_DIFF_M`` at 1 m are speckles. A pole 0.1 m wide at 3 m is 14 pixels
#: across and far taller; a simulated rain drop is at most 7 pixels across.
SPECKLE_PX = 60
#: The apart-ness is measured in inverse depth, as a stereo camera's noise is constant in
#: disparity: 0.1 m at 1 m, 0.4 m at 2 m, 2.5 m at 5 m (|1/z1 - 1/z2| > 0.1 / m). An
#: absolute 0.1 m cut the noisy ground beyond ~4.5 m into "speckles" (a D435's depth
#: noise is 0.0038 z^2 m), and filling them made far ground a wall of the nearest depth.
SPECKLE_DIFF_M = 0.1
#: A speckle pixel is filled from valid depth at most this far away (pixels): a rain drop
#: is at most 7 px across, so its pixels are within 4 px of the ground around it.
FILL_REACH_PX = 8
#: Inverse depth in units of 1 / (this many metres): 0.25 m maps to 32,000, near the top
#: of the int16 image ``cv2.filterSpeckles`` takes; nearer returns are clipped to it.
_INVERSE_SCALE = 8000.0


def despeckled(depth: np.ndarray) -> np.ndarray:
    """(H, W) float64 z-depth (m, 0 invalid) with small isolated blobs (``SPECKLE_PX``)
    set to 0; NaN and infinite depth count as invalid."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    with np.errstate(divide="ignore"):
        inverse = np.where(d > 0, _INVERSE_SCALE / d, 0.0)
    q = np.clip(np.rint(inverse), 0, 32767).astype(np.int16)  # 0 stays invalid
    cv2.filterSpeckles(q, 0, SPECKLE_PX, round(_INVERSE_SCALE * SPECKLE_DIFF_M))
    return np.where(q > 0, d, 0.0)


def speckles_filled(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 z-depth (m, 0 invalid): ``despeckled``, then each speckle pixel takes
    the depth of the nearest pixel left valid (exact Euclidean distance transform) when
    that pixel is at most ``FILL_REACH_PX`` away, and is left invalid otherwise: an island
    of depth among holes (low-texture ground) is never given the depth of ground metres
    away. Pixels invalid in ``depth`` stay 0."""
    d = np.asarray(depth)
    clean = despeckled(d)
    speckle = (clean == 0) & (np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) > 0)
    if not speckle.any() or not (clean > 0).any():
        return clean.astype(np.float32)
    dist, (rows, cols) = ndimage.distance_transform_edt(clean == 0, return_indices=True)
    fill = speckle & (dist <= FILL_REACH_PX)
    clean[fill] = clean[rows[fill], cols[fill]]
    return clean.astype(np.float32)
