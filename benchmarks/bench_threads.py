"""Thread counts on an idle and on a busy machine: train and dense scoring (issue 18).

For each load (``idle``; ``busy``: one CPU-bound process beside, started first) and each
setting of ``--threads`` (1, 2, auto), a fresh process runs ``anomalynav train DATA --train
train/pos --threads S`` with the defaults (timed end to end: what a user waits for), and
another fresh process applies the same setting and times the trained model's dense scoring
of one 848x480 RGB+G+N frame (``Detector.score_image``, median of ``--reps`` after one
warm-up). ``auto`` resolves in each fresh process, so it sees the load. The table goes to
docs/benchmarks.md; the acceptance (issue 18): busy, auto at most 1.2x the time of 1
thread; idle, auto at most 1.1x the best fixed count.

    .venv/bin/python benchmarks/bench_threads.py --data /tmp/valset [--reps 3]
        [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SETTINGS = ("1", "2", "auto")
LOADS = ("idle", "busy")


def spinner() -> subprocess.Popen[bytes]:
    """A CPU-bound process: one core busy until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def train(data: Path, out: Path, threads: str) -> float:
    """Wall seconds of ``anomalynav train`` with ``--threads threads``."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "anomalynav.apps.cli", "train", str(data),
                    "--train", "train/pos", "--out", str(out), "--threads", threads,
                    "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def score(run: Path, threads: str, reps: int) -> dict[str, Any]:
    """Median seconds of one frame's dense scoring in a fresh process (``--child``)."""
    out = subprocess.run([sys.executable, __file__, "--child", str(run), threads, str(reps)],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def child(run: Path, threads: str, reps: int) -> None:
    """In a fresh process: apply ``--threads``, time ``score_image`` of a simulated frame."""
    from anomalynav.apps.threads import use_threads

    n = use_threads(threads, load_torch=True)
    from anomalynav.data.sortie import read_sortie
    from anomalynav.models.detector import Detector
    from anomalynav.sim import SimSettings, simulate_sortie

    det = Detector.load(run)
    with tempfile.TemporaryDirectory() as tmp:
        sortie = read_sortie(simulate_sortie(Path(tmp) / "s", SimSettings(
            world="site", frames=1, seed=0, resolution=(848, 480)), progress=False))
        frame = sortie.frame(0)
    stack, valid = det.frame_input(frame.rgb, frame.depth, sortie.K,
                                   frame.T_world_camera[:3, :3])
    det.score_image(stack, valid)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        det.score_image(stack, valid)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"threads": n, "seconds": statistics.median(times)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("build/validation"))
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(Path(args.child[0]), args.child[1], int(args.child[2]))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for load in LOADS:
            beside = spinner() if load == "busy" else None
            try:
                time.sleep(1.0 if beside else 0.0)
                for s in SETTINGS:
                    run = Path(tmp) / f"{load}-{s}"
                    train_s = train(args.data, run, s)
                    recorded = json.loads((run / "model.json").read_text())
                    scored = score(run, s, args.reps)
                    rows.append({"load": load, "setting": s,
                                 "threads": recorded["training_data"]["threads"],
                                 "train_s": train_s, "score_s": scored["seconds"]})
                    print(f"{load:5s} --threads {s:4s} ({rows[-1]['threads']} threads): "
                          f"train {train_s:6.1f} s, one frame {scored['seconds']:.2f} s",
                          flush=True)
            finally:
                if beside is not None:
                    beside.kill()
                    beside.wait()
    print("\n| load | --threads | threads used | train s | dense frame s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['load']} | {r['setting']} | {r['threads']} | {r['train_s']:.1f} | "
              f"{r['score_s']:.2f} |")
    by = {(r["load"], r["setting"]): r for r in rows}
    for key, what in (("train_s", "train"), ("score_s", "dense frame")):
        busy = by["busy", "auto"][key] / by["busy", "1"][key]
        best = min(by["idle", "1"][key], by["idle", "2"][key])
        print(f"{what}: busy auto / 1 thread = {busy:.2f} (<= 1.2); idle auto / best fixed "
              f"= {by['idle', 'auto'][key] / best:.2f} (<= 1.1)")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
