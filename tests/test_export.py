"""ONNX export and the torch-free runtime: every method's graph scores patches and frames as
torch does, its metadata makes it a complete model, and the runtime path never imports torch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from frames import random_model, wrap, write_sortie
from synthetic import make_patches

from anomalynav.apps.cli import main
from anomalynav.data.anna import write_anna
from anomalynav.deploy.export import export_onnx
from anomalynav.deploy.runtime import ONNX_META_KEY, OnnxDetector, load_model
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector
from anomalynav.models.methods import METHODS

#: Scored on a whole 848x480 frame too: one method per distinct graph (the others share one
#: of these; ae-gauss is ae's graph plus gauss's, ~15 s more on a frame).
FULL_FRAME = ("gauss", "svdd-soft", "svdd-hard", "nvp-fixed", "ae")


def fitted(method: str, seed: int = 0) -> Detector:
    """A Detector of ``method`` with small random weights and a non-trivial head state."""
    spec = METHODS[method]
    model = random_model(spec.head, seed=seed, soft=spec.soft, fuse_gauss=spec.fuse_gauss)
    with torch.no_grad():
        if model.svdd is not None:
            model.svdd.radius.fill_(0.4)
        if model.gauss is not None:
            a = torch.randn(14, 14) * 0.3
            model.gauss.precision.copy_(a @ a.T + torch.eye(14))
            model.gauss.mean.normal_(0.0, 0.2)
        if model.fused:
            model.fusion_ref.copy_(torch.tensor([0.3, 12.0]))
    return wrap(model, method)


def _decisions_agree(a: np.ndarray, b: np.ndarray, threshold: float) -> float:
    ok = np.isfinite(a)
    assert (ok == np.isfinite(b)).all()
    return float(np.mean((a[ok] > threshold) == (b[ok] > threshold)))


@pytest.mark.parametrize("method", list(METHODS))
def test_exported_graph_scores_patches_and_frames_as_torch(method: str, tmp_path: Path) -> None:
    det = fitted(method)
    path = export_onnx(det, tmp_path / "model.onnx")
    onnx.checker.check_model(str(path))
    rt = OnnxDetector.load(path, threads=1)
    assert (rt.method, rt.modalities, rt.threshold_) == (method, "RGB+G+N", det.threshold_)
    rng = np.random.default_rng(3)
    patches = rng.uniform(-1, 1, (6, 7, 32, 32)).astype(np.float32)
    expected = det.score(patches)
    np.testing.assert_allclose(rt.score(patches), expected, rtol=0,
                               atol=1e-4 * np.ptp(expected))
    size = (480, 848) if method in FULL_FRAME else (75, 93)
    stack = rng.uniform(-1, 1, (7, *size)).astype(np.float32)
    valid = np.ones(size, bool)
    valid[:40, :60] = False
    ref, got = det.score_image(stack, valid), rt.score_image(stack, valid)
    finite = np.isfinite(ref)
    assert np.abs(got[finite] - ref[finite]).max() <= 1e-4 * np.ptp(ref[finite])
    assert _decisions_agree(got, ref, float(np.median(ref[finite]))) >= 0.9999


@pytest.mark.parametrize("method", ["gauss", "svdd-hard", "nvp-fixed", "ae-gauss"])
def test_graph_at_a_cell_step_scores_as_torch_at_that_step(method: str, tmp_path: Path) -> None:
    det = fitted(method)
    path = export_onnx(det, tmp_path / "model.onnx", cell_step=2)
    rt = OnnxDetector.load(path, threads=1)
    assert rt.cell_step_ == 2
    rng = np.random.default_rng(4)
    patches = rng.uniform(-1, 1, (3, 7, 32, 32)).astype(np.float32)
    expected = det.score(patches)
    np.testing.assert_allclose(rt.score(patches), expected, rtol=0,
                               atol=1e-4 * np.ptp(expected))
    stack = rng.uniform(-1, 1, (7, 91, 113)).astype(np.float32)  # 15 x 21 cells
    ref = det.score_image(stack, cell_step=2)
    got = rt.score_image(stack)
    finite = np.isfinite(ref)
    assert np.abs(got[finite] - ref[finite]).max() <= 1e-4 * np.ptp(ref[finite])
    if method != "gauss":  # it scores every cell at any step; the others interpolate
        assert np.abs(ref[finite] - det.score_image(stack)[finite]).max() > 1e-3 * np.ptp(
            ref[finite])
    with pytest.raises(InputError, match="cell_step"):
        export_onnx(det, tmp_path / "bad.onnx", cell_step=0)


def test_metadata_makes_the_graph_a_complete_model(tmp_path: Path) -> None:
    det = fitted("nvp-fixed")
    det.threshold_info_ = {"score_quantiles": {"q50": -1.0, "q95": 2.5}}
    path = export_onnx(det, tmp_path / "m.onnx")
    meta = json.loads({p.key: p.value for p in onnx.load(str(path)).metadata_props}
                      [ONNX_META_KEY])
    assert meta["cells"] == {"patch": 32, "stride": 4, "centre_offset": 16, "cell_step": 1}
    assert meta["model"]["preprocessing"] == det.preprocessing_.to_dict()
    rt = load_model(path)
    assert isinstance(rt, OnnxDetector)
    assert rt.threshold_info_["score_quantiles"] == {"q50": -1.0, "q95": 2.5}
    assert rt.preprocessing_ == det.preprocessing_
    with pytest.raises(InputError, match="CPU"):
        load_model(path, device="cuda")


def test_bad_onnx_files_are_one_line_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a graph")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        OnnxDetector.load(junk)
    plain = tmp_path / "plain.onnx"
    path = export_onnx(fitted("gauss"), tmp_path / "g.onnx")
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(plain))
    with pytest.raises(InputError, match="no anomalynav metadata"):
        OnnxDetector.load(plain)
    with pytest.raises(InputError, match="missing"):
        OnnxDetector.load(tmp_path / "absent.onnx")
    meta = json.loads(next(p.value for p in onnx.load(str(path)).metadata_props))
    for value, needle in ((json.dumps([1, 2]), "not an object"),
                          (json.dumps({**meta, "cells": {**meta["cells"], "stride": 8}}),
                           "cell geometry"),
                          (json.dumps({**meta, "model": {**meta["model"], "modalities": "RGB",
                                                         "preprocessing": {
                                                             **meta["model"]["preprocessing"],
                                                             "modalities": "RGB"}}}),
                           "graph input has shape")):
        proto = onnx.load(str(path))
        proto.metadata_props[0].value = value
        onnx.save(proto, str(plain))
        with pytest.raises(InputError, match=needle):
            OnnxDetector.load(plain)


def _with_metadata(path: Path, out: Path, model: dict[str, object]) -> Path:
    """A copy of the exported graph ``path`` whose metadata's ``model`` has these keys."""
    proto = onnx.load(str(path))
    meta = json.loads(proto.metadata_props[0].value)
    proto.metadata_props[0].value = json.dumps({**meta, "model": {**meta["model"], **model}})
    onnx.save(proto, str(out))
    return out


def test_damaged_graphs_and_metadata_are_refused_at_load(tmp_path: Path) -> None:
    """As Detector.load refuses the same edits of model.json: a training depth that is not a
    positive number (the map's range), pre-processing of other modalities, NaN or infinite
    weights; and a graph that fails at run time is one line naming the file."""
    path = export_onnx(fitted("gauss"), tmp_path / "g.onnx")
    meta = json.loads(onnx.load(str(path)).metadata_props[0].value)["model"]
    depth = {"q50": 1.8, "q99": 3.1}  # a fitted run's record
    ok = _with_metadata(path, tmp_path / "ok.onnx", {"training_data": {
        **meta["training_data"], "centre_depth_m": depth}})
    assert OnnxDetector.load(ok).train_summary_["centre_depth_m"] == depth
    for q99, needle in (("abc", "q99 must be a finite number"),
                        (-5.0, "q99 must be a positive depth"),
                        (float("nan"), "q99 must be a finite number")):
        bad = _with_metadata(path, tmp_path / "q.onnx", {"training_data": {
            **meta["training_data"], "centre_depth_m": {**depth, "q99": q99}}})
        with pytest.raises(InputError, match=needle) as err:
            OnnxDetector.load(bad)
        assert err.value.path == bad
    bad = _with_metadata(path, tmp_path / "d.onnx", {"preprocessing": {
        **meta["preprocessing"], "modalities": "D"}})
    with pytest.raises(InputError, match=r"preprocessing\.modalities D differ"):
        OnnxDetector.load(bad)
    for name, value in (("mean", np.nan), ("precision", np.inf)):
        proto = onnx.load(str(path))
        init = next(t for t in proto.graph.initializer if t.name.endswith(name))
        arr = onnx.numpy_helper.to_array(init).copy()
        arr.flat[0] = value
        init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
        onnx.save(proto, str(tmp_path / "w.onnx"))
        with pytest.raises(InputError, match="scores a blank patch as NaN or infinity"):
            OnnxDetector.load(tmp_path / "w.onnx")
    proto = onnx.load(str(path))  # a Reshape that only fails when the graph runs
    reshape = next(n for n in proto.graph.node if n.op_type == "Reshape")
    proto.graph.initializer.append(onnx.numpy_helper.from_array(
        np.array([5, -1], np.int64), "bad_shape"))
    reshape.input[1] = "bad_shape"
    onnx.save(proto, str(tmp_path / "r.onnx"))
    with pytest.raises(InputError, match="ONNX Runtime could not score") as err:
        OnnxDetector.load(tmp_path / "r.onnx")
    assert err.value.path == tmp_path / "r.onnx" and "\n" not in str(err.value)


def test_cli_exports_a_run_and_refuses_bad_targets(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    run = fitted("svdd-soft").save(tmp_path / "run")
    assert main(["export-model", str(run), "--to", str(tmp_path / "m.onnx")]) == 0
    assert OnnxDetector.load(tmp_path / "m.onnx").method == "svdd-soft"
    assert OnnxDetector.load(tmp_path / "m.onnx").cell_step_ == 1
    assert main(["export-model", str(run), "--to", str(tmp_path / "s2.onnx"),
                 "--cell-step", "2"]) == 0
    assert OnnxDetector.load(tmp_path / "s2.onnx").cell_step_ == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp left"
    for argv, needle in (([str(run), "--to", str(tmp_path / "m.txt")], "must end in .onnx"),
                         ([str(run), "--to", str(tmp_path / ".onnx")], "needs a name before"),
                         ([str(run), "--to", str(tmp_path / "x.onnx"), "--cell-step", "9"],
                          "--cell-step must be an integer from 1 to 8"),
                         ([str(tmp_path / "nope"), "--to", str(tmp_path / "x.onnx")],
                          "does not exist")):
        capsys.readouterr()
        assert main(["export-model", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err


#: Makes the train extra (torch, safetensors, tensorboard, onnx) look not installed: what a
#: runtime install is.
BLOCK_TORCH = """
import importlib.abc, sys
class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.partition(".")[0] in ("torch", "safetensors", "tensorboard", "onnx"):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
sys.meta_path.insert(0, _NoTorch())
"""


def test_runtime_path_never_imports_torch(tmp_path: Path) -> None:
    det = fitted("ae-gauss")
    model = export_onnx(det, tmp_path / "m.onnx")
    det.save(tmp_path / "run")
    sortie = write_sortie(tmp_path / "sortie", n_frames=2)
    write_anna(tmp_path / "anna" / "pos", make_patches(12, "flat", seed=1))
    write_anna(tmp_path / "anna" / "neg", make_patches(12, "step", seed=2))
    script = BLOCK_TORCH + textwrap.dedent(f"""
        from anomalynav.apps.cli import main
        rc = main(["evaluate", {str(model)!r}, {str(tmp_path / "anna")!r}, "--pos", "pos",
                   "--neg", "neg", "--no-progress"])
        assert rc == 0, rc
        rc = main(["infer", {str(model)!r}, {str(sortie)!r}, "--out", {str(tmp_path / "inf")!r},
                   "--no-progress"])
        assert rc == 0, rc
        rc = main(["map", {str(tmp_path / "inf")!r}, "--out", {str(tmp_path / "map")!r},
                   "--no-progress"])
        assert rc == 0, rc
        assert "torch" not in sys.modules
        rc = main(["export-model", {str(tmp_path / "run")!r}, "--to",
                   {str(tmp_path / "x.onnx")!r}])
        assert rc == 2, rc
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    # A command that needs torch says what to install, in one line.
    assert done.stderr.strip().splitlines()[-1].endswith("pip install 'anomalynav[train]'")
    assert (tmp_path / "map" / "map.json").is_file()
    from anomalynav.data.sortie import read_sortie
    from anomalynav.pipeline.infer import infer_frames

    _, _, ref = next(infer_frames(det, read_sortie(sortie), frames=[1]))
    got = np.load(tmp_path / "inf" / "scores" / "000001.npy", allow_pickle=False)
    finite = np.isfinite(ref)
    assert (finite == np.isfinite(got)).all()
    np.testing.assert_allclose(got[finite], ref[finite], rtol=1e-4,
                               atol=1e-4 * np.abs(ref[finite]).max())


def test_demo_export_check_gives_torchs_pixel_auroc(tmp_path: Path) -> None:
    from anomalynav.apps.demo import export_check

    run = fitted("nvp-fixed").save(tmp_path / "run")
    sortie = write_sortie(tmp_path / "sortie", n_frames=2)
    result = export_check(run, sortie, tmp_path / "onnx" / "m.onnx", every=1)
    assert (tmp_path / "onnx" / "m.onnx").is_file()
    assert 0.0 < result["pixel_auroc"]["torch"] < 1.0
    assert result["difference"] <= 1e-4


def test_onnx_runtime_telemetry_is_off_unless_asked_for(tmp_path: Path) -> None:
    # ONNX Runtime >= 1.29 uploads usage events from Linux by default and leaves a device id
    # in $TMPDIR/.ses at import; loading a model through anomalynav must do neither
    code = ("import os\nfrom anomalynav.deploy.runtime import OnnxDetector\n"
            "try:\n    OnnxDetector.load('missing.onnx')\nexcept Exception:\n    pass\n"
            "print(os.environ['ORT_DISABLE_TELEMETRY'])\n")
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    for user in (None, "0"):
        tmp = tmp_path / f"tmp{user}"
        tmp.mkdir()
        extra = {} if user is None else {"ORT_DISABLE_TELEMETRY": user}
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**env, **extra, "TMPDIR": str(tmp)}, check=True, timeout=120)
        # a user who set the variable is obeyed; otherwise it is off and nothing is left
        assert run.stdout.strip() == (user or "1")
        if user is None:
            assert sorted(p.name for p in tmp.iterdir()) == []
