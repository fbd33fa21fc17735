"""Time the modality stack of one 848x480 frame (D435-like) for several modality sets.

Run: .venv/bin/python benchmarks/bench_modalities.py [--repeats 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from anomalynav.camera import R_LINK_OPTICAL, intrinsics, pixel_rays
from anomalynav.cores import thread_limit
from anomalynav.data.modalities import frame_stack


def synthetic_frame(width: int = 848, height: int = 480, seed: int = 0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy ground plane seen by a camera 0.6 m up, pitched 30 degrees down; some holes."""
    rng = np.random.default_rng(seed)
    K = intrinsics(425.0, 425.0, width / 2, height / 2 - 2)
    pitch = np.deg2rad(30.0)
    c, s = np.cos(pitch), np.sin(pitch)
    R_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    R_oc = R_pitch @ R_LINK_OPTICAL
    rays = pixel_rays(K, height, width) @ R_oc.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays[..., 2] < -1e-6, -0.6 / rays[..., 2], 0.0)
    depth = t.astype(np.float32)  # ray z component in the optical frame is 1
    depth[depth > 10] = 0
    depth += (rng.standard_normal(depth.shape) * 0.0038 * depth**2).astype(np.float32)
    depth[rng.random(depth.shape) < 0.02] = 0
    rgb = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    return rgb, depth, K, R_oc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1,
                    help="threads for everything (OpenCV, numba, the FALS bands)")
    args = ap.parse_args()
    rgb, depth, K, R_oc = synthetic_frame()
    print(f"modality stack, 848x480, {args.threads} thread(s), median of {args.repeats}")
    print(f"{'modalities':<10} {'ms/frame':>9}")
    with thread_limit(args.threads):
        for spec in ("RGB", "D", "RGB+G", "RGB+G+N", "RGB+D+A", "RGB+G+N+A"):
            frame_stack(spec, rgb, depth, K, R_oc)  # warm-up
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                frame_stack(spec, rgb, depth, K, R_oc)
                times.append(time.perf_counter() - t0)
            print(f"{spec:<10} {1e3 * float(np.median(times)):>9.1f}")


if __name__ == "__main__":
    main()
