"""What a detector accepts and returns, checked once for every backend (torch or ONNX).

No torch here: the torch ``Detector`` and the torch-free ``anomalynav.deploy.runtime``
validate patches and frame stacks, make scores finite and place cell scores on pixels the
same way, so both backends answer alike.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from anomalynav.data.modalities import ModalitySet, Preprocessing
from anomalynav.data.patchset import PATCH_SIZE, PatchSet
from anomalynav.errors import InputError
from anomalynav.models.cells import cells_to_pixels
from anomalynav.models.methods import Method

__all__ = ["MAX_CELL_STEP", "ScoringModel", "checked_cell_step", "checked_patches", "checked_stack",
           "finite_scores", "frame_scores"]


class ScoringModel(Protocol):
    """What the stages after training use of a fitted model: a torch ``Detector`` or an
    ``OnnxDetector`` (``anomalynav.deploy.runtime``) answer it alike."""

    method_: Method
    modalities_: ModalitySet
    preprocessing_: Preprocessing
    threshold_: float
    threshold_info_: dict[str, Any]

    def score(self, x: PatchSet | np.ndarray) -> np.ndarray:
        """(N,) float64 anomaly scores of patches (higher = more anomalous)."""
        ...

    def score_image(self, stack: np.ndarray, valid: np.ndarray | None = None, *,
                    cell_step: int = 1) -> np.ndarray:
        """(H, W) float32 per-pixel anomaly scores of a frame stack, NaN = unknown."""
        ...

    def frame_input(self, rgb: np.ndarray | None, depth: np.ndarray | None,
                    K: np.ndarray | None, R_world_camera: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(C, H, W) float32 stack and (H, W) validity of a raw frame."""
        ...

#: Largest ``cell_step`` of dense scoring.
MAX_CELL_STEP = 8


def checked_cell_step(value: object, name: str = "cell_step") -> int:
    """``value`` as a dense-scoring cell step, an integer 1..MAX_CELL_STEP; InputError
    naming ``name`` otherwise (the one rule for the API, the CLI, navigate and ONNX files)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not (
            1 <= value <= MAX_CELL_STEP):
        raise InputError(f"{name} must be an integer from 1 to {MAX_CELL_STEP}, got "
                         f"{value!r}")
    return int(value)


def checked_patches(x: PatchSet | np.ndarray, ms: ModalitySet) -> np.ndarray:
    """(N, C, 32, 32) float32 finite patches of modalities ``ms``; InputError otherwise."""
    expects = f"model expects {ms} ({ms.n_channels} channels)"
    if isinstance(x, PatchSet):
        if x.modalities != ms:
            raise InputError(f"{expects}, data has {x.modalities} "
                             f"({x.modalities.n_channels}); use "
                             f"patches.with_modalities({str(ms)!r})")
        arr = x.x
    else:
        arr = np.asarray(x, dtype=np.float32)
        if arr.ndim != 4 or arr.shape[2:] != (PATCH_SIZE, PATCH_SIZE):
            raise InputError(f"{expects}: an (N, {ms.n_channels}, {PATCH_SIZE}, "
                             f"{PATCH_SIZE}) array, data has shape {arr.shape}")
        if arr.shape[1] != ms.n_channels:
            raise InputError(f"{expects} ({', '.join(ms.channel_names)}), data has "
                             f"{arr.shape[1]} channels")
    if not np.isfinite(arr).all():
        raise InputError("data contains NaN or infinite values (invalid pixels must be 0)")
    return arr


def checked_stack(stack: np.ndarray, ms: ModalitySet, valid: np.ndarray | None,
                  cell_step: int) -> np.ndarray:
    """(C, H, W) float32 finite frame stack of ``ms`` (H, W >= 32), with ``valid`` (H, W)
    or None and an integer ``cell_step`` in 1..8; InputError otherwise."""
    arr = np.asarray(stack, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[0] != ms.n_channels:
        raise InputError(f"model expects a ({ms.n_channels}, H, W) stack of {ms}, got "
                         f"shape {arr.shape}")
    _, height, width = arr.shape
    if height < PATCH_SIZE or width < PATCH_SIZE:
        raise InputError(f"frame of {width}x{height} px is smaller than one "
                         f"{PATCH_SIZE}x{PATCH_SIZE} patch")
    if valid is not None and np.shape(valid) != (height, width):
        raise InputError(f"valid mask has shape {np.shape(valid)}, expected "
                         f"{(height, width)}")
    if not np.isfinite(arr).all():
        raise InputError("stack contains NaN or infinite values (invalid pixels must be 0)")
    checked_cell_step(cell_step)
    return arr


def finite_scores(scores: np.ndarray) -> np.ndarray:
    """(N,) float64 patch scores; one that overflowed (NaN, +inf) is the most anomalous."""
    big = np.finfo(np.float64).max
    return np.nan_to_num(np.asarray(scores, dtype=np.float64).reshape(-1), nan=big,
                         posinf=big, neginf=-big)


def frame_scores(cells: np.ndarray, shape: tuple[int, int], valid: np.ndarray | None
                 ) -> np.ndarray:
    """(H, W) float32 pixel scores of an (h, w) cell map; NaN where ``valid`` is False."""
    out = cells_to_pixels(cells, *shape)
    if valid is not None:
        out[~np.asarray(valid, dtype=bool)] = np.nan
    return out
