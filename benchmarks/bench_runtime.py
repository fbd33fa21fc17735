"""Frame rate end to end on this CPU: torch vs ONNX Runtime, per stage (issue 15).

A simulated D435 frame (848x480, site world, sun) goes in as RGB + depth; out come the
dense score map and the map update. Per method (random weights of the paper's sizes: the
weights do not change the speed) and per backend, with 1 and 2 threads, the median over
``--reps`` frames of each stage (after two warm-ups):

- modalities: RGB+G+N stack from RGB, depth, K and the camera's attitude (FALS normals;
  the same code for both backends, torch-free);
- network: the dense cell scores (torch: ``AnomalyModel.score_cells``; ONNX: the exported
  graph, ``OnnxDetector.score_cells``);
- upsampling: cells to pixels (``cells_to_pixels``);
- projection + fusion: the score ramp, back-projection and one ``FusionGrid.add_frame``;
- whole frame: the four in a row.

``--cell-steps 1,2`` also times the graphs that score every 2nd cell along each axis and
interpolate the rest (``export-model --cell-step``; torch: ``score_cells(x, step)``).

A float32 matrix product measured in the same run tells how fast this CPU was meanwhile.

    .venv/bin/python benchmarks/bench_runtime.py [--methods nvp-fixed,ae,...] [--reps 5]
        [--threads 1,2] [--cell-steps 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from bench_inference import matmul_gflops, random_model, timed, wrap

from anomalynav.data.grid import GridGeometry
from anomalynav.data.sortie import read_sortie
from anomalynav.deploy.export import export_onnx
from anomalynav.deploy.runtime import OnnxDetector
from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.cells import cells_to_pixels
from anomalynav.models.methods import METHODS
from anomalynav.pipeline.mapping import FusionGrid, ScoreRamp
from anomalynav.sim import SimSettings, simulate_sortie

STAGES = ("modalities", "network", "upsampling", "projection + fusion")


def median_ms(fn: Callable[[], object], reps: int) -> float:
    """Median wall time of ``reps`` calls after two warm-ups, in ms."""
    return 1e3 * timed(fn, reps)[0]


def fitted(method: str) -> Any:
    """A Detector of ``method`` (paper sizes, random weights; ae-gauss: untrained fusion
    units, which do not change the speed)."""
    spec = METHODS[method]
    if spec.fuse_gauss:
        return wrap(AnomalyModel(Architecture(7, "ae", fuse_gauss=True)).eval(), method)
    return wrap(random_model(spec.head), method)


def stage_times(det: Any, network: Callable[[np.ndarray], np.ndarray], frame: Any, K: np.ndarray,
                reps: int) -> dict[str, float]:
    """Median ms of each stage for one frame and one backend's ``network``."""
    R = frame.T_world_camera[:3, :3]
    stack, _ = det.frame_input(frame.rgb, frame.depth, K, R)
    x = np.ascontiguousarray(stack[None])
    cells = network(x)
    scores = cells_to_pixels(cells, *stack.shape[1:])
    ramp = ScoreRamp(threshold=float(np.nanmedian(scores)), scale=1.0)
    centre = frame.T_world_camera[:2, 3]
    origin = tuple(float(v) for v in np.floor(centre / 0.1 - 100) * 0.1)

    def fuse() -> None:
        grid = FusionGrid(GridGeometry(origin, 0.1, (200, 200)), K)
        grid.add_frame(frame.depth, ramp.logit(scores), frame.T_world_camera)

    times = {
        "modalities": median_ms(lambda: det.frame_input(frame.rgb, frame.depth, K, R), reps),
        "network": median_ms(lambda: network(x), reps),
        "upsampling": median_ms(lambda: cells_to_pixels(cells, *stack.shape[1:]), reps),
        "projection + fusion": median_ms(fuse, reps)}
    times["whole frame"] = sum(times[s] for s in STAGES)
    return times


def torch_network(det: Any, step: int) -> Callable[[np.ndarray], np.ndarray]:
    model = det.model_

    def run(x: np.ndarray) -> np.ndarray:
        t = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
        return model.score_cells(t, step)[0].numpy()
    return run


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| method | cell step | backend | threads | "
             + " | ".join(f"{s} ms" for s in STAGES) + " | whole frame ms | frames/s |",
             "|---" * (len(STAGES) + 6) + "|"]
    for r in rows:
        t = r["ms"]
        lines.append(f"| {r['method']} | {r['cell_step']} | {r['backend']} | {r['threads']} | "
                     + " | ".join(f"{t[s]:.1f}" for s in STAGES)
                     + f" | {t['whole frame']:.0f} | {1e3 / t['whole frame']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="gauss,svdd-hard,nvp-fixed,ae,ae-gauss")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cell-steps", default="1", help="comma-separated cell steps")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        sortie = read_sortie(simulate_sortie(Path(tmp) / "sortie", SimSettings(
            world="site", condition="sun", frames=3, seed=0), progress=False))
        frame = sortie.frame(2)
        gflops = {}
        dets = {m: fitted(m) for m in args.methods.split(",")}
        for (method, det), step in itertools.product(
                dets.items(), (int(k) for k in args.cell_steps.split(","))):
            path = export_onnx(det, Path(tmp) / f"{method}_{step}.onnx", cell_step=step)
            for threads in (int(t) for t in args.threads.split(",")):
                torch.set_num_threads(threads)
                gflops[threads] = matmul_gflops()
                rt = OnnxDetector.load(path, threads=threads)
                for backend, network in (("torch", torch_network(det, step)),
                                         ("onnxruntime", rt.score_cells)):
                    ms = stage_times(det, network, frame, sortie.K, args.reps)
                    rows.append({"method": method, "cell_step": step, "backend": backend,
                                 "threads": threads, "ms": ms,
                                 "matmul_gflops": gflops[threads]})
                    print(f"  {method:<10} step {step} {backend:<11} {threads} threads: "
                          f"whole frame {ms['whole frame']:.0f} ms (network "
                          f"{ms['network']:.0f})", flush=True)
    print(markdown(rows))
    print("float32 matmul in the same run: " + ", ".join(
        f"{t} thread{'s' if t > 1 else ''} {g:.0f} GFLOP/s" for t, g in gflops.items()))
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "width": 848, "height": 480},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
