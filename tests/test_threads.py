"""Thread counts that fit the cores actually free (``anomalynav.cores``, ``--threads``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from synthetic import make_patches
from threadpoolctl import threadpool_info

from anomalynav import cores
from anomalynav.apps.cli import main
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector


def test_resolve_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    """auto = usable cores minus the busy ones (rounded), at least 1; N as given; the
    environment variable when no option is given; anything else is one clear error."""
    monkeypatch.setattr(cores, "usable_cores", lambda: 4)
    monkeypatch.setattr(cores, "busy_cores", lambda interval_s=0.2: 1.4)
    assert cores.resolve_threads("auto") == 3
    monkeypatch.setattr(cores, "busy_cores", lambda interval_s=0.2: 7.0)
    assert cores.resolve_threads("AUTO") == 1
    assert cores.resolve_threads("3") == 3 and cores.resolve_threads(5) == 5
    monkeypatch.setenv(cores.ENV_THREADS, "6")
    assert cores.resolve_threads(None) == 6
    monkeypatch.delenv(cores.ENV_THREADS)
    assert cores.resolve_threads(None) == 1  # auto, everything busy
    for bad in ("0", "-1", "two", "1.5", "", "1025"):
        with pytest.raises(InputError, match="threads must be 'auto' or an integer"):
            cores.resolve_threads(bad)


def test_busy_cores_sees_a_busy_core() -> None:
    """A CPU-bound process beside this one shows as about one busy core."""
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert cores.busy_cores(0.5) >= 0.7
    finally:
        spin.kill()
        spin.wait()


def _pools() -> dict[str, int]:
    """Threads of each loaded OpenMP / BLAS library, by file."""
    return {i["filepath"]: i["num_threads"] for i in threadpool_info()}


def test_thread_limit_applies_everywhere_and_restores() -> None:
    before = (torch.get_num_threads(), cv2.getNumThreads(), cores.current_threads())
    pools = _pools()
    with cores.thread_limit(1):
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        assert set(_pools().values()) == {1} and cores.current_threads() == 1
    assert (torch.get_num_threads(), cv2.getNumThreads(), cores.current_threads()) == before
    assert {k: v for k, v in _pools().items() if k in pools} == pools


def test_same_seed_same_threads_same_scores(tmp_path: Path) -> None:
    """Determinism is per thread count: two fits with the same seed and threads score the
    same to the bit, and the count is recorded in model.json and the training log."""
    train = make_patches(120, "flat", seed=1, modalities="RGB+G+N")
    test = make_patches(30, "step", seed=2, modalities="RGB+G+N")
    scores = []
    for k in range(2):
        with cores.thread_limit(1):
            det = Detector("svdd-hard", "RGB+G+N", epochs=2, seed=3, device="cpu")
            det.fit(train, log_dir=tmp_path / f"logs{k}", progress=False)
        scores.append(det.score(test))
        assert det.train_summary_["threads"] == 1
    np.testing.assert_array_equal(scores[0], scores[1])
    run = det.save(tmp_path / "run")
    assert json.loads((run / "model.json").read_text())["training_data"]["threads"] == 1
    notes = [json.loads(line)["note"] for line in
             (tmp_path / "logs1" / "train_log.jsonl").read_text().splitlines()
             if "note" in json.loads(line)]
    assert notes and notes[0]["threads"] == 1


def test_threads_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--threads`` is applied for the command and undone after it; a bad value is one
    line and exit code 2."""
    from anomalynav.data.anna import write_anna

    write_anna(tmp_path / "data" / "train", make_patches(80, "flat", seed=1))
    before = torch.get_num_threads()
    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "data"), "--train", "train", "--method", "gauss",
                 "--out", str(out), "--threads", "1", "--no-progress"]) == 0
    assert json.loads((out / "model.json").read_text())["training_data"]["threads"] == 1
    assert torch.get_num_threads() == before
    capsys.readouterr()
    assert main(["train", str(tmp_path / "data"), "--train", "train", "--out",
                 str(tmp_path / "r2"), "--threads", "zero", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "threads must be 'auto' or an integer" in err
