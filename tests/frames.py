"""Small hand-made inputs for the dense, infer and mapping tests: detectors around given
weights, random models of each head, and a sortie of a pitched camera over level ground."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from anomalynav.camera import R_LINK_OPTICAL, intrinsics, pixel_rays
from anomalynav.data.modalities import Preprocessing
from anomalynav.data.sortie import Hazard, SortieWriter, WorldTruth
from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.detector import Detector, FittedState
from anomalynav.models.methods import METHODS

MODS = "RGB+G+N"


def wrap(model: AnomalyModel, method: str, modalities: str = MODS,
         threshold: float = 1.0) -> Detector:
    """A Detector around given weights, as if fitted."""
    state = FittedState(model, METHODS[method], Preprocessing(modalities), threshold,
                        {"score_quantiles": {"q50": 0.0, "q95": threshold}})
    return Detector.from_fitted(state, device="cpu")


def random_model(head: str, channels: int = 7, seed: int = 0, **arch: bool) -> AnomalyModel:
    """A model of the given head with small random weights and random head state
    (``arch``: ``soft``, ``fuse_gauss`` of its ``Architecture``)."""
    torch.manual_seed(seed)
    m = AnomalyModel(Architecture(channels, head, n_couplings=3, **arch))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        if m.flow is not None:
            m.flow.mean.normal_()
            m.flow.std.uniform_(0.5, 2.0)
        if m.svdd is not None:
            m.svdd.center.normal_()
    return m


def write_sortie(root: Path, n_frames: int = 2, width: int = 96, height: int = 64,
                 footholds: np.ndarray | None = None, world: WorldTruth | None = None) -> Path:
    """A small sortie of a camera 0.6 m above level ground, pitched 25 deg down.

    Pixels above the horizon (and a hole) have no depth; the right third is labelled as a
    wall, the rest traversable. ``world``: ground truth stored under world/.
    """
    K = intrinsics(60.0, 60.0, (width - 1) / 2, (height - 1) / 2)
    pitch = np.radians(25.0)
    R_pitch = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0],
                        [-np.sin(pitch), 0, np.cos(pitch)]])
    R = R_pitch @ R_LINK_OPTICAL
    rays = pixel_rays(K, height, width) @ R.T
    with np.errstate(divide="ignore"):
        depth = np.where(rays[..., 2] < -1e-3, -0.6 / rays[..., 2], 0.0)
    depth[depth > 8] = 0
    depth[40:44, 10:20] = 0
    rng = np.random.default_rng(0)
    label = np.where(depth > 0, 1, 0).astype(np.uint8)
    label[:, 2 * width // 3:][depth[:, 2 * width // 3:] > 0] = 2
    hazard = np.where(label == 2, Hazard.WALL, np.where(label == 1, 0, 255)).astype(np.uint8)
    with SortieWriter(root, K=K, width=width, height=height) as w:
        for i in range(n_frames):
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = [0.5 * i, 0.0, 0.6]
            rgb = rng.integers(60, 200, (height, width, 3), dtype=np.uint8)
            w.add_frame(float(i), rgb, depth.astype(np.float32), T, label=label,
                        hazard=hazard)
        if footholds is not None:  # (M, 3) world points, touched down during the walk
            w.set_footholds(np.linspace(0.0, n_frames - 1, len(footholds)),
                            ["LF"] * len(footholds), footholds)
        if world is not None:
            w.set_world(world)
    return root
