"""PatchSet: raw 32x32 patch arrays plus the modality set they are stacked with."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from anomalynav.data.modalities import DEFAULT_WINDOW, ModalitySet, stack

PATCH_SIZE = 32


@dataclass(frozen=True, eq=False)
class PatchSet:
    """N patches of raw values (see docs/design.md) and a modality set.

    Attributes:
        rgb: (N, 32, 32, 3) uint8, R,G,B.
        depth: (N, 32, 32) float32 metres.
        points: (N, 32, 32, 3) float32 gravity-aligned points, metres.
        normals: (N, 32, 32, 3) float32 gravity-aligned unit normals.
        names: N sample names (prefix paths relative to the data root).
        modalities: what ``x`` stacks.
        normals_window: FALS window (px) the normals were computed with (recorded by a
            model trained on these patches, which then computes frames' normals alike).
        fill_speckles: whether the frames' depth speckles were filled before the patches
            were cut (``data.depthclean``; recorded by the model alike).
    """

    rgb: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    names: tuple[str, ...]
    modalities: ModalitySet = field(default_factory=lambda: ModalitySet.parse("RGB+G+N"))
    normals_window: int = DEFAULT_WINDOW
    fill_speckles: bool = True

    def __post_init__(self) -> None:
        n = len(self.names)
        shapes = {"rgb": (n, PATCH_SIZE, PATCH_SIZE, 3), "depth": (n, PATCH_SIZE, PATCH_SIZE),
                  "points": (n, PATCH_SIZE, PATCH_SIZE, 3),
                  "normals": (n, PATCH_SIZE, PATCH_SIZE, 3)}
        for name, shape in shapes.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"PatchSet.{name} has shape {arr.shape}, expected {shape}")
        if self.rgb.dtype != np.uint8:
            raise ValueError("PatchSet.rgb must be uint8")
        object.__setattr__(self, "modalities", ModalitySet.parse(self.modalities))

    def __len__(self) -> int:
        return len(self.names)

    @functools.cached_property
    def x(self) -> np.ndarray:
        """(N, C, 32, 32) float32 network input for ``modalities``."""
        return stack(self.modalities, rgb=self.rgb, depth=self.depth, points=self.points,
                     normals=self.normals)

    @property
    def centre_depth(self) -> np.ndarray:
        """(N,) float32 depth (m) at each patch's centre pixel (row and column 16, where
        extraction puts the labelled pixel); 0 where the depth is invalid."""
        return self.depth[:, PATCH_SIZE // 2, PATCH_SIZE // 2].copy()

    def with_modalities(self, modalities: str | ModalitySet) -> PatchSet:
        """The same patches stacked with another modality set."""
        return replace(self, modalities=ModalitySet.parse(modalities))

    def subset(self, index: np.ndarray | Sequence[int] | slice) -> PatchSet:
        """Patches at ``index`` (indices, boolean mask or slice)."""
        idx = np.arange(len(self))[index]
        return replace(self, rgb=self.rgb[idx], depth=self.depth[idx], points=self.points[idx],
                       normals=self.normals[idx], names=tuple(self.names[i] for i in idx))

    @classmethod
    def concat(cls, sets: Sequence[PatchSet]) -> PatchSet:
        """Concatenate patch sets (the modality set of the first is kept)."""
        if not sets:
            raise ValueError("nothing to concatenate")
        return cls(rgb=np.concatenate([s.rgb for s in sets]),
                   depth=np.concatenate([s.depth for s in sets]),
                   points=np.concatenate([s.points for s in sets]),
                   normals=np.concatenate([s.normals for s in sets]),
                   names=tuple(n for s in sets for n in s.names), modalities=sets[0].modalities,
                   normals_window=sets[0].normals_window,
                   fill_speckles=sets[0].fill_speckles)
