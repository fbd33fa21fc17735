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
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

__all__ = ["SPECKLE_DIFF_M", "SPECKLE_PX", "despeckled", "speckles_filled"]

#: Depth blobs of at most this many pixels that stand apart from their surroundings by
#: more than ``SPECKLE_DIFF_M`` are speckles. A pole 0.1 m wide at 3 m is 14 pixels across
#: and far taller; a simulated rain drop is at most 7 pixels across.
SPECKLE_PX = 60
SPECKLE_DIFF_M = 0.1


def despeckled(depth: np.ndarray) -> np.ndarray:
    """(H, W) float64 z-depth (m, 0 invalid) with small isolated blobs (``SPECKLE_PX``)
    set to 0; NaN and infinite depth count as invalid."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.clip(np.rint(d * 1000.0), 0, 32767).astype(np.int16)
    cv2.filterSpeckles(mm, 0, SPECKLE_PX, int(SPECKLE_DIFF_M * 1000))
    return np.where(mm > 0, d, 0.0)


def speckles_filled(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 z-depth (m, 0 invalid): ``despeckled``, then each speckle pixel takes
    the depth of the nearest pixel left valid (exact Euclidean distance transform). Pixels
    invalid in ``depth`` stay 0, and so do speckles in a frame with no valid depth left."""
    d = np.asarray(depth)
    clean = despeckled(d)
    speckle = (clean == 0) & (np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) > 0)
    if not speckle.any() or not (clean > 0).any():
        return clean.astype(np.float32)
    rows, cols = ndimage.distance_transform_edt(clean == 0, return_distances=False,
                                                return_indices=True)
    clean[speckle] = clean[rows[speckle], cols[speckle]]
    return clean.astype(np.float32)
