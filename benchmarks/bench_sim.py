"""Time the simulator: world building, and each stage of rendering one frame, on one core.

Run: .venv/bin/python benchmarks/bench_sim.py [--repeats 10] [--frames 20]

Prints a table (median of ``--repeats``, after a warm-up that also compiles the numba
kernels or loads them from their cache): per-sortie costs (world, shadow map), the stages of
one frame at each world's camera resolution (848x480 D435-like for site, 640x480 ZR300-like
for base) and the whole frame, plus a short sortie end to end including PNG writing.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from anomalynav.sim import SimSettings, fire, simulate_sortie
from anomalynav.sim.canvas import sun_visibility
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.materials import texture_bank
from anomalynav.sim.raycast import CameraRays
from anomalynav.sim.render import FLAME_TEXTURE, gbuffer, render
from anomalynav.sim.robot import Robot, walk
from anomalynav.sim.sensor import D435, ZR300, DepthCues, measure_depth
from anomalynav.sim.shading import shade
from anomalynav.sim.world import build_world


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of fn() in milliseconds, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def once_ms(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--frames", type=int, default=20, help="frames of the end-to-end sortie")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rows: list[tuple[str, str, float]] = []
    for kind, cam in (("site", D435), ("base", ZR300)):
        build_world.cache_clear()
        rows.append((kind, "build world (per sortie)", once_ms(lambda k=kind: build_world(k, 0))))
        world = build_world(kind, 0)
        for cname in ("sun", "fire") if kind == "site" else ("sun",):
            cond = CONDITIONS[cname]
            sun = cond.sun_direction(world.sun_azimuth)
            rows.append((kind, f"shadow map, {cname} (per sortie)",
                         once_ms(lambda w=world, s=sun: sun_visibility(w.truth, s))))
            shadow = world.shadow(sun)
            path = walk(world.truth, world.route, Robot(pitch_deg=20.0), 40,
                        np.random.default_rng(0))
            T = path.true_T_world_camera[8]
            size = f"{cam.width}x{cam.height}"
            rays = CameraRays.of(cam, T)
            gb = gbuffer(world, world.truth, rays, shadow)
            rows.append((kind, f"{cname}: ray cast {size}",
                         median_ms(lambda w=world, r=rays, s=shadow:
                                   gbuffer(w, w.truth, r, s), args.repeats)))
            rows.append((kind, f"{cname}: shading",
                         median_ms(lambda g=gb, c=cond, s=sun, r=rays, w=world:
                                   shade(g, c, s, r, w.tint.reshape(-1, 3), texture_bank()),
                                   args.repeats)))
            if cond.fire:
                H, W = cam.height, cam.width
                bufs = [np.empty((H, W), np.float32), np.empty((H, W, 3), np.float32),
                        *(np.empty((H, W), np.float32) for _ in range(3))]
                rows.append((kind, f"{cname}: flames and smoke",
                             median_ms(lambda g=gb, r=rays, w=world, b=bufs:
                                       fire.fire_volumes(r.origin, r.R, r.xs, r.ys, g.depth,
                                                         w.fires, w.wind, FLAME_TEXTURE, 0.0,
                                                         *b), args.repeats)))
            cues = DepthCues(luminance=np.full(gb.depth.shape, 0.5, np.float32),
                             sunlit=np.ones(gb.depth.shape, np.float32),
                             specular=np.zeros(gb.depth.shape, np.float32),
                             water=np.zeros(gb.depth.shape, bool))
            rows.append((kind, f"{cname}: depth sensor model",
                         median_ms(lambda g=gb, k=cam, c=cues, d=cond:
                                   measure_depth(g.depth, k, c, hole_rate=d.depth_holes,
                                                 false_returns=d.false_returns,
                                                 rng=np.random.default_rng(0)), args.repeats)))
            rows.append((kind, f"{cname}: WHOLE FRAME {size}",
                         median_ms(lambda w=world, k=cam, t=T, c=cond:
                                   render(w, w.truth, k, t, c, np.random.default_rng(0)),
                                   args.repeats)))
    with tempfile.TemporaryDirectory() as tmp:
        total = once_ms(lambda: simulate_sortie(Path(tmp) / "s",
                                                SimSettings(frames=args.frames),
                                                progress=False))
    rows.append(("site", f"sortie of {args.frames} frames, end to end, per frame",
                 total / args.frames))

    print(f"simulator on one core (NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}), "
          f"median of {args.repeats}")
    print(f"{'world':<6} {'stage':<46} {'ms':>8}")
    for kind, stage, ms in rows:
        print(f"{kind:<6} {stage:<46} {ms:>8.1f}")


if __name__ == "__main__":
    main()
