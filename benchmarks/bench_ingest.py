"""Benchmark: ingest a 2,000-frame 848x480 bag into a sortie (acceptance: >= 50 frames/s).

Writes a bag (ROS2 sqlite3 by default) of raw rgb8 colour and 16UC1 depth at 30 Hz, made by
repeating a few simulated 848x480 frames with new stamps, CameraInfo per frame, /tf
(odom -> base_link at 200 Hz) + /tf_static (base_link -> camera optical frame) and
PointStamped footholds; then times ``ingest_bag`` on it (once) and prints frames/s.

    .venv/bin/python benchmarks/bench_ingest.py [--frames 2000] [--fmt ros2|ros1|mcap]

Needs ~7 GB of free disk under the temporary folder (a 4 GB bag and a 2.3 GB sortie);
both are deleted at the end unless --keep is given.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from anomalynav import camera
from anomalynav.data.sortie import read_sortie
from anomalynav.ros import messages
from anomalynav.ros.bag import BAG_FORMATS, BagWriter
from anomalynav.ros.ingest import ingest_bag
from anomalynav.ros.messages import Transform
from anomalynav.sim import SimSettings, simulate_sortie

NS = 1_000_000_000
CAM = "camera_color_optical_frame"


def write_bench_bag(path: Path, sim: Path, frames: int, fmt: str) -> float:
    """Write the benchmark bag; returns seconds taken."""
    t0 = time.perf_counter()
    s = read_sortie(sim)
    src = [s.frame(i) for i in range(len(s))]
    start = 1_700_000_000 * NS
    period = NS // 30
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = camera.R_LINK_OPTICAL
    T_base_cam[:3, 3] = (0.3, 0.0, 0.4)
    q_cam = Rotation.from_matrix(T_base_cam[:3, :3]).as_quat()
    with BagWriter(path, fmt) as bag:
        ts = bag.ts
        bag.write("/tf_static", start, messages.tf_msg(
            ts, [Transform("base_link", CAM, start, T_base_cam[:3, 3], q_cam)]))
        tf_next = start - NS // 10
        for k in range(frames):
            stamp = start + k * period
            while tf_next <= stamp + NS // 10:  # TF at 200 Hz, 0.1 s ahead of the images
                x = 0.6 * (tf_next - start) / NS
                q = Rotation.from_euler("z", 0.05 * x).as_quat()
                bag.write("/tf", tf_next, messages.tf_msg(
                    ts, [Transform("odom", "base_link", tf_next, np.array([x, 0, 0]), q)]))
                tf_next += NS // 200
            f = src[k % len(src)]
            mm = np.rint(f.depth.astype(np.float64) * 1000).astype(np.uint16)
            bag.write("/camera/color/camera_info", stamp,
                      messages.camera_info_msg(ts, stamp, CAM, s.K, s.width, s.height))
            bag.write("/camera/color/image_raw", stamp,
                      messages.image_msg(ts, stamp, CAM, f.rgb, "rgb8"))
            bag.write("/camera/aligned_depth_to_color/image_raw", stamp + 2_000_000,
                      messages.image_msg(ts, stamp + 2_000_000, CAM, mm, "16UC1"))
            if k % 10 == 0:
                bag.write("/footholds", stamp, messages.point_stamped_msg(
                    ts, stamp, "odom", np.array([0.6 * k * period / NS, 0.2, 0.0])))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--fmt", choices=BAG_FORMATS, default="ros2")
    ap.add_argument("--dir", type=Path, default=None, help="work folder (default: a temp one)")
    ap.add_argument("--keep", action="store_true", help="keep the bag and the sortie")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_ingest_", dir=args.dir))
    try:
        sim = simulate_sortie(work / "sim", SimSettings(world="site", condition="sun",
                                                        frames=4, seed=0), progress=False)
        bag = work / ("bench.bag" if args.fmt == "ros1" else "bench")
        secs = write_bench_bag(bag, sim, args.frames, args.fmt)
        size = sum(p.stat().st_size for p in ([bag] if bag.is_file() else bag.rglob("*")))
        print(f"wrote {args.frames}-frame 848x480 {args.fmt} bag ({size / 1e9:.2f} GB) "
              f"in {secs:.1f} s")
        cfg = work / "topics.yaml"
        cfg.write_text(yaml.safe_dump({
            "colour": "/camera/color/image_raw",
            "depth": "/camera/aligned_depth_to_color/image_raw",
            "camera_info": "/camera/color/camera_info", "odom_frame": "odom",
            "camera_frame": CAM, "footholds": {"source": "points",
                                               "topics": {"foot": "/footholds"}}}))
        t, cpu = time.perf_counter(), time.process_time()
        summary = ingest_bag(bag, cfg, work / "sortie", progress=True)
        secs, cpu = time.perf_counter() - t, time.process_time() - cpu
        fps = summary["frames"] / secs
        verdict = "PASS" if fps >= 50 else "FAIL"
        print(f"ingest: {summary['frames']} frames in {secs:.1f} s = {fps:.1f} frames/s "
              f"(acceptance >= 50: {verdict}); footholds {summary['footholds']}, "
              f"unpaired {summary['unpaired_colour']}/{summary['unpaired_depth']}, "
              f"TF gaps {summary['tf_gap_skipped']}")
        written = sum(p.stat().st_size for p in (work / "sortie").rglob("*") if p.is_file())
        print(f"sortie: {written / 1e9:.2f} GB ({written / summary['frames'] / 1e6:.2f} MB "
              "per frame)")
        print(f"CPU {1000 * cpu / summary['frames']:.1f} ms/frame over all threads "
              f"(wall/CPU = {secs / cpu:.2f}; on a shared machine compare CPU)")
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
