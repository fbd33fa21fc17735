"""Input modalities of the paper (RGB, D, G, N, A) and how they are stacked for the networks.

Raw values (colour, z-depth, gravity-aligned points and normals) are kept as they are
stored in the ANNA dataset; ``stack`` scales them exactly as the authors' loader did, so
models trained on ANNA patches run on frames computed by this package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anomalynav.errors import InputError

#: Modalities in canonical stack order, with their channel counts.
CHANNELS: dict[str, int] = {"RGB": 3, "D": 1, "G": 2, "N": 2, "A": 1}
CHANNEL_NAMES: dict[str, tuple[str, ...]] = {
    "RGB": ("R", "G", "B"),
    "D": ("depth",),
    "G": ("g_horz", "g_vert"),
    "N": ("n_horz", "n_vert"),
    "A": ("angle",),
}
#: Depth and gravity-aligned distances are divided by this (metres) before the network.
DEPTH_SCALE_M = 10.0


@dataclass(frozen=True)
class ModalitySet:
    """An ordered set of modalities, e.g. ``RGB+G+N``; always in canonical order."""

    names: tuple[str, ...]

    @classmethod
    def parse(cls, spec: str | ModalitySet) -> ModalitySet:
        """Parse ``"RGB+G+N"`` (any order, case-insensitive); raise InputError if unknown."""
        if isinstance(spec, ModalitySet):
            return spec
        parts = [p.strip().upper() for p in str(spec).split("+") if p.strip()]
        unknown = [p for p in parts if p not in CHANNELS]
        if not parts or unknown:
            raise InputError(
                f"unknown modality {'+'.join(unknown) or repr(spec)!s} in {spec!r}; "
                f"choose from {', '.join(CHANNELS)} joined by '+', e.g. RGB+G+N")
        if len(set(parts)) != len(parts):
            raise InputError(f"modality listed twice in {spec!r}")
        return cls(tuple(m for m in CHANNELS if m in parts))

    @property
    def n_channels(self) -> int:
        """Number of stacked channels."""
        return sum(CHANNELS[m] for m in self.names)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Name of every stacked channel, in order."""
        return tuple(c for m in self.names for c in CHANNEL_NAMES[m])

    @property
    def needs_geometry(self) -> bool:
        """Whether any channel comes from depth."""
        return any(m != "RGB" for m in self.names)

    def __str__(self) -> str:
        return "+".join(self.names)


def _horz_vert(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (..., 3) gravity-frame vectors into horizontal norm and vertical component."""
    return np.hypot(v[..., 0], v[..., 1]), v[..., 2]


def stack(modalities: str | ModalitySet, *, rgb: np.ndarray | None = None,
          depth: np.ndarray | None = None, points: np.ndarray | None = None,
          normals: np.ndarray | None = None) -> np.ndarray:
    """Stack raw values into the network input, scaled as the ANNA loader did.

    Args:
        rgb: (..., H, W, 3) uint8 in R,G,B order.
        depth: (..., H, W) float32 z-depth in metres, 0 = invalid.
        points: (..., H, W, 3) float32 gravity-aligned camera-centred points, metres.
        normals: (..., H, W, 3) float32 gravity-aligned unit normals towards the camera.
    Returns:
        (..., C, H, W) float32, channels in canonical order; only the raw arrays the
        modality set needs are required.
    """
    ms = ModalitySet.parse(modalities)
    chans: list[np.ndarray] = []
    needed = {"RGB": rgb, "D": depth, "G": points, "N": normals, "A": normals}
    for m in ms.names:
        if needed[m] is None:
            raise ValueError(f"modality {m} needs its raw array")
    for m in ms.names:
        if m == "RGB":
            chans.extend(np.moveaxis(np.asarray(rgb, dtype=np.float32) / 255.0, -1, 0))
        elif m == "D":
            chans.append(np.asarray(depth, dtype=np.float32) / DEPTH_SCALE_M)
        elif m == "G":
            horz, vert = _horz_vert(np.asarray(points, dtype=np.float32) / DEPTH_SCALE_M)
            keep = (horz <= 1.0) & (horz >= 0.0) & (vert <= 1.0)
            chans.extend([np.where(keep, horz, 0.0), np.where(keep, vert, 0.0)])
        elif m == "N":
            chans.extend(_horz_vert(np.asarray(normals, dtype=np.float32)))
        else:  # "A"
            horz, vert = _horz_vert(np.asarray(normals, dtype=np.float32))
            chans.append(np.arctan2(vert, horz) / np.pi)
    out = np.stack(chans, axis=-3).astype(np.float32, copy=False)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
