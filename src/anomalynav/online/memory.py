"""Bounded memory of the online learner: the recent frames and the positive samples.

``RecentFrames`` keeps the last few frames a new touchdown can be seen in (the foothold
horizon of ``anomalynav.pipeline.footholds`` is 3 m of travel: about 10 frames at 2 Hz and
0.6 m/s); ``SamplePool`` keeps the positive feature rows the model is fitted on: every new
row, a reservoir of older ones (replay, so ground walked long ago is not forgotten) and a
held-out share for the threshold. Both have a fixed capacity, whatever the stream's length.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["FrameMemory", "RecentFrames", "SamplePool"]


@dataclass(frozen=True, eq=False)
class FrameMemory:
    """What a frame leaves for later touchdowns.

    Attributes:
        stamp: seconds; pose: (4, 4) float64 T_world_camera.
        depth: (H, W) float32 measured z-depth, metres, 0 = invalid (the occlusion test).
        rows: (D, h, w) float32 the model's feature row of every cell of the frame's dense
            grid (``anomalynav.models.cells``: cell (i, j) is the patch at rows 4i..).
    """

    stamp: float
    pose: np.ndarray
    depth: np.ndarray
    rows: np.ndarray


class RecentFrames:
    """The last ``capacity`` frames, oldest first (``deque`` with a bound)."""

    def __init__(self, capacity: int) -> None:
        self.frames: deque[FrameMemory] = deque(maxlen=capacity)

    def add(self, frame: FrameMemory) -> None:
        """Append a frame; the oldest is dropped when full."""
        self.frames.append(frame)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 poses, oldest first."""
        return np.stack([f.pose for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    @property
    def stamps(self) -> np.ndarray:
        """(N,) float64 stamps, oldest first."""
        return np.array([f.stamp for f in self.frames], dtype=np.float64)


class SamplePool:
    """Positive feature rows: the newest ``recent`` rows, a seeded reservoir of
    ``replay`` rows that left them, and ``heldout`` rows for the threshold (newest kept).

    ``add(rows, heldout)`` files (n, D) rows; ``training`` gives the recent and replay rows
    together, ``heldout_rows`` the held-out ones. Memory: (recent + replay + heldout) x D.
    """

    def __init__(self, dim: int, recent: int, replay: int, heldout: int, seed: int = 0) -> None:
        self.dim = dim
        self._recent: deque[np.ndarray] = deque(maxlen=recent)
        self._heldout: deque[np.ndarray] = deque(maxlen=heldout)
        self._replay = np.zeros((replay, dim), dtype=np.float32)
        self._n_replay = 0
        self._seen_old = 0
        self._rng = np.random.default_rng([seed, 0x0417])

    def add(self, rows: np.ndarray, heldout: bool) -> None:
        """File (n, D) rows of one foothold; a row pushed out of ``recent`` goes to replay."""
        for row in np.asarray(rows, dtype=np.float32).reshape(-1, self.dim):
            if heldout:
                self._heldout.append(row)
                continue
            if len(self._recent) == self._recent.maxlen:
                self._to_replay(self._recent[0])
            self._recent.append(row)

    def _to_replay(self, row: np.ndarray) -> None:
        """Reservoir sampling (Vitter's algorithm R): every old row equally likely kept."""
        cap = len(self._replay)
        self._seen_old += 1
        if self._n_replay < cap:
            self._replay[self._n_replay] = row
            self._n_replay += 1
        elif cap:
            k = int(self._rng.integers(self._seen_old))
            if k < cap:
                self._replay[k] = row

    @property
    def training(self) -> np.ndarray:
        """(n, D) float32: the recent rows, then the replay rows."""
        recent = np.array(self._recent, dtype=np.float32).reshape(-1, self.dim)
        return np.concatenate([recent, self._replay[:self._n_replay]])

    @property
    def heldout_rows(self) -> np.ndarray:
        """(m, D) float32 held-out rows, oldest first."""
        return np.array(self._heldout, dtype=np.float32).reshape(-1, self.dim)

    def sizes(self) -> dict[str, int]:
        """Rows held: recent, replay, held-out."""
        return {"recent": len(self._recent), "replay": self._n_replay,
                "heldout": len(self._heldout)}
