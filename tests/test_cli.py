"""End-to-end CLI: train -> evaluate on a generated ANNA-layout dataset, and every bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from frames import random_model, wrap, write_sortie
from synthetic import make_patches

from anomalynav.apps.cli import main
from anomalynav.data.anna import write_anna
from anomalynav.data.patchset import PatchSet

FAST = ["--epochs", "3", "--ae-epochs", "3", "--no-progress"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ANNA-layout dataset: train/ (flat ground), val/sun_pos, val/sun_neg (steps)."""
    root = tmp_path_factory.mktemp("anna")
    write_anna(root / "train", make_patches(240, "flat", seed=1))
    write_anna(root / "val" / "sun_pos", make_patches(60, "flat", seed=2))
    neg = PatchSet.concat([make_patches(30, "step", seed=3), make_patches(30, "wall", seed=4)])
    write_anna(root / "val" / "sun_neg", neg)
    return root


@pytest.fixture(scope="module")
def run_dir(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "nvp"
    rc = main(["train", str(dataset), "--train", "train", "--modalities", "RGB+G+N",
               "--method", "nvp-fixed", "--out", str(run), "--seed", "0", *FAST])
    assert rc == 0
    return run


def test_train_writes_model_and_curves(run_dir: Path) -> None:
    meta = json.loads((run_dir / "model.json").read_text())
    assert meta["method"] == "nvp-fixed"
    assert meta["modalities"] == "RGB+G+N"
    assert (run_dir / "model.safetensors").stat().st_size > 0
    assert list((run_dir / "logs").rglob("events.out.tfevents.*")), "no TensorBoard curves"
    assert not [p for p in run_dir.parent.iterdir() if p.name.startswith(".")], "temp left"


def test_evaluate_prints_and_writes_metrics(run_dir: Path, dataset: Path,
                                            capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    out = tmp_path / "sun.json"
    rc = main(["evaluate", str(run_dir), str(dataset), "--pos", "val/sun_pos", "--neg",
               "val/sun_neg", "--json", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert {"auroc", "tpr_at_5fpr", "n_pos", "n_neg", "method", "modalities"} <= res.keys()
    assert (res["n_pos"], res["n_neg"]) == (60, 60)
    assert res["auroc"] > 0.9, res
    printed = capsys.readouterr().out
    assert f"AUROC {res['auroc']:.4f}" in printed
    assert (tmp_path / "sun_roc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The rates at the model's own threshold, counted by hand from the scores (issue 17).
    from anomalynav.data.anna import load_anna
    from anomalynav.models.detector import Detector

    det = Detector.load(run_dir)
    pos = load_anna(dataset, ["val/sun_pos"], progress=False)
    neg = load_anna(dataset, ["val/sun_neg"], progress=False)
    s_pos, s_neg = det.score(pos), det.score(neg)
    rejected = sum(1 for v in s_pos if v > det.threshold_) / 60
    accepted = sum(1 for v in s_neg if v <= det.threshold_) / 60
    assert res["threshold"] == pytest.approx(det.threshold_)
    assert res["traversable_rejected"] == pytest.approx(rejected)
    assert res["untraversable_accepted"] == pytest.approx(accepted)
    assert (f"traversable rejected {100 * rejected:.1f} %, untraversable accepted "
            f"{100 * accepted:.1f} %") in printed
    # ... and per band of the patches' centre depths, which together hold every patch.
    bands = res["by_depth"]
    assert sum(b["n_pos"] for b in bands.values()) == 60
    assert sum(b["n_neg"] for b in bands.values()) == 60
    z = pos.centre_depth
    near = [v for v, d in zip(s_pos, z, strict=True) if 1.0 <= d < 2.0]
    assert bands["1-2 m"]["n_pos"] == len(near) > 0


def test_evaluate_by_hazard_class_of_an_extract(run_dir: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """On an extract output (pos/, neg/, patches.csv) evaluate also reports each hazard
    class's negatives against all positives, pairing classes with scores by sample name;
    a patches.csv that does not list every negative gives no per-class metrics."""
    from anomalynav.data.anna import load_anna
    from anomalynav.metrics import evaluate_scores
    from anomalynav.models.detector import Detector

    ext = tmp_path / "ext"
    write_anna(ext / "pos", make_patches(40, "flat", seed=2))
    # names 00000-00019 are walls (class 1), 00020-00039 steps (class 3)
    write_anna(ext / "neg", PatchSet.concat([make_patches(20, "wall", seed=4),
                                             make_patches(20, "step", seed=3)]))
    head = "sample,class,source,frame,u,v,foothold,hazard,gt_label,z_proj,z_measured\n"
    rows = [f"pos/{i:05d},pos,foothold,0,1,1,{i},0,1,," for i in range(40)]
    rows += [f"neg/{i:05d},neg,gt,0,1,1,-1,{1 if i < 20 else 3},2,," for i in range(40)]
    (ext / "patches.csv").write_text(head + "\n".join(rows[::-1]) + "\n")  # order-free
    out = tmp_path / "m.json"
    assert main(["evaluate", str(run_dir), str(ext), "--pos", "pos", "--neg", "neg",
                 "--json", str(out), "--no-progress"]) == 0
    by = json.loads(out.read_text())["by_class"]
    det = Detector.load(run_dir)
    s_pos = det.score(load_anna(ext, ["pos"], progress=False))
    s_neg = det.score(load_anna(ext, ["neg"], progress=False))
    assert list(by) == ["wall/building", "step/curb"]
    for name, part in (("wall/building", s_neg[:20]), ("step/curb", s_neg[20:])):
        assert by[name]["n_neg"] == 20
        assert by[name]["auroc"] == pytest.approx(evaluate_scores(s_pos, part)["auroc"])
    assert "by hazard class of the negatives" in capsys.readouterr().out
    (ext / "patches.csv").write_text(head + "\n".join(rows[:-1]) + "\n")
    assert main(["evaluate", str(run_dir), str(ext), "--pos", "pos", "--neg", "neg",
                 "--json", str(out), "--no-progress"]) == 0
    assert "by_class" not in json.loads(out.read_text())


def test_same_seed_same_model(run_dir: Path, dataset: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    assert main(["train", str(dataset), "--train", "train", "--modalities", "RGB+G+N",
                 "--method", "nvp-fixed", "--out", str(again), "--seed", "0", *FAST]) == 0
    a = (run_dir / "model.safetensors").read_bytes()
    assert a == (again / "model.safetensors").read_bytes()


def _expect_error(argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


def _train_argv(root: Path, out: Path, folder: str = "train", **opts: str) -> list[str]:
    args = ["train", str(root), "--train", folder, "--out", str(out), *FAST]
    for key, value in opts.items():
        args += [f"--{key.replace('_', '-')}", value]
    return args


def _copy_dataset(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src / "train", dst / "train")
    return dst


@pytest.mark.parametrize("case", ["missing", "empty", "corrupt", "truncated", "missing_file",
                                  "wrong_size"])
def test_bad_data_is_one_line_exit_2(case: str, dataset: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    root = _copy_dataset(dataset, tmp_path / "data")
    sample = sorted((root / "train").glob("*_rgb.png"))[3]
    prefix = sample.name[: -len("_rgb.png")]
    folder, needle = "train", sample.name
    if case == "missing":
        folder, needle = "nope", "nope"
    elif case == "empty":
        (root / "empty").mkdir()
        folder, needle = "empty", "empty"
    elif case == "corrupt":
        sample.write_bytes(b"this is not a png")
    elif case == "truncated":
        data = sample.read_bytes()
        sample.write_bytes(data[: len(data) // 2])
    elif case == "missing_file":
        (root / "train" / f"{prefix}_normals_y.png").unlink()
        needle = f"{prefix}_normals_y.png"
    else:
        cv2.imwrite(str(sample), np.zeros((16, 16, 3), np.uint8))
    out = tmp_path / "run"
    _expect_error(_train_argv(root, out, folder), capsys, needle)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_unknown_method_and_modality(dataset: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(_train_argv(dataset, tmp_path / "a", method="nvp-magic"), capsys, "nvp-magic")
    _expect_error(_train_argv(dataset, tmp_path / "b", modalities="RGB+IR"), capsys, "IR")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("damage", ["json", "tensors", "missing"])
def test_damaged_model_folder(damage: str, run_dir: Path, dataset: Path, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    if damage == "json":
        target = run / "model.json"
        target.write_text(target.read_text()[:40])
    elif damage == "tensors":
        target = run / "model.safetensors"
        target.write_bytes(target.read_bytes()[:100])
    else:
        target = run / "model.safetensors"
        target.unlink()
    out = tmp_path / "res.json"
    _expect_error(["evaluate", str(run), str(dataset), "--pos", "val/sun_pos", "--neg",
                   "val/sun_neg", "--json", str(out)], capsys, target.name)
    assert not out.exists()


def test_model_refuses_other_modalities(run_dir: Path) -> None:
    from anomalynav.errors import InputError
    from anomalynav.models.detector import Detector

    det = Detector.load(run_dir)
    rgb_only = make_patches(4, "flat", seed=5).with_modalities("RGB")
    with pytest.raises(InputError, match="RGB"):
        det.score(rgb_only)
    with pytest.raises(InputError, match="channel"):
        det.score(rgb_only.x)


def test_infer_and_map_on_a_sortie(run_dir: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    from anomalynav.data.artifacts import load_map

    sortie = tmp_path / "sortie"
    assert main(["simulate", "--world", "site", "--frames", "3", "--resolution", "160x120",
                 "--out", str(sortie), "--no-progress"]) == 0
    assert main(["infer", str(run_dir), str(sortie), "--out", str(tmp_path / "inf"),
                 "--no-progress"]) == 0
    maps = sorted((tmp_path / "inf" / "scores").glob("*.npy"))
    assert len(maps) == 3
    scores = np.load(maps[0], allow_pickle=False)
    assert scores.shape == (120, 160) and np.isfinite(scores).any()
    assert main(["infer", str(run_dir), str(sortie), "--out", str(tmp_path / "inf2"),
                 "--cell-step", "2", "--no-progress"]) == 0
    infer_json = json.loads((tmp_path / "inf2" / "infer.json").read_text())
    assert infer_json["geometry"]["cell_step"] == 2
    capsys.readouterr()
    assert main(["infer", str(run_dir), str(sortie), "--out", str(tmp_path / "inf3"),
                 "--cell-step", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and "--cell-step must be an integer from 1 to 8" in err
    assert not (tmp_path / "inf3").exists()
    assert main(["map", str(run_dir), str(sortie), "--out", str(tmp_path / "map"),
                 "--no-progress"]) == 0
    tmap = load_map(tmp_path / "map")
    assert (tmap.count > 0).any() and np.isnan(tmap.prob[tmap.count == 0]).all()
    # a simulated sortie: the map's two error rates against the world's truth are printed
    errors = tmap.meta["errors"]
    assert (f"traversable rejected {100 * errors['free_untraversable']:.1f} % of free cells"
            in capsys.readouterr().out)


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes: equal trees are byte-identical."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("target", ["notes", "data_root", "train_folder", "dot"])
def test_train_refuses_an_out_folder_that_is_not_a_run(target: str, dataset: Path,
                                                       tmp_path: Path, monkeypatch,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    root = _copy_dataset(dataset, tmp_path / "data")
    (root / "notes.txt").write_text("my notes\n")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me\n")
    out = {"notes": notes, "data_root": root, "train_folder": root / "train",
           "dot": Path(".")}[target]
    monkeypatch.chdir(notes if target == "dot" else tmp_path)
    before = {p: _tree(p) for p in (root, notes)}
    _expect_error(_train_argv(root, out), capsys, str(out))
    assert {p: _tree(p) for p in (root, notes)} == before
    assert not [p for p in tmp_path.rglob(".*")], "temporary left"


def test_train_replaces_its_own_earlier_run(dataset: Path, run_dir: Path, tmp_path: Path
                                            ) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    assert main(_train_argv(dataset, run, method="svdd-hard")) == 0
    assert json.loads((run / "model.json").read_text())["method"] == "svdd-hard"


@pytest.mark.parametrize("method", ["nvp", "nvp-fixed", "ae", "svdd-soft"])
def test_too_few_training_patches_is_one_line(method: str, dataset: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    from anomalynav.models.detector import MIN_TRAIN_PATCHES

    root = tmp_path / "few"
    write_anna(root / "train", make_patches(2, "flat", seed=7))
    err = _expect_error(_train_argv(root, tmp_path / "run", method=method), capsys,
                        str(root), f"at least {MIN_TRAIN_PATCHES}")
    assert "has 2 patches" in err
    assert not (tmp_path / "run").exists()


def test_divergence_is_one_line_naming_the_data(dataset: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(_train_argv(dataset, tmp_path / "run", method="nvp", lr="1e30"), capsys,
                  str(dataset), "diverged", "--lr")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("value", [1e30, 3e38, -5.0])
def test_values_outside_the_physical_range_are_invalid(value: float, dataset: Path,
                                                       run_dir: Path, tmp_path: Path,
                                                       caplog: pytest.LogCaptureFixture
                                                       ) -> None:
    """A huge finite or negative depth in a patch is treated like NaN: the files round-trip
    bit for bit, the network sees 0, a warning names the sample; evaluate and train run."""
    from anomalynav.data.anna import load_anna

    root = _copy_dataset(dataset, tmp_path / "data")
    ps = make_patches(12, "flat", seed=8)
    ps.depth[3, 5, 5] = value
    ps.points[4, 1, 1, 2] = 2e4 if abs(value) < 1e3 else value  # negative points are fine
    ps.normals[5, 2, 2, 0] = 7.0
    write_anna(root / "odd", ps)
    with caplog.at_level("WARNING"):
        loaded = load_anna(root, "odd", modalities="RGB+D+G+N", progress=False)
    assert loaded.depth[3, 5, 5] == np.float32(value)
    x = loaded.x  # channels R, G, B, D, g_horz, g_vert, n_horz, n_vert
    assert x[3, 3, 5, 5] == 0 and (x[4, 4:6, 1, 1] == 0).all()
    assert (x[5, 6:8, 2, 2] == 0).all() and np.isfinite(x).all()
    assert np.array_equal(x[0], ps.with_modalities("RGB+D+G+N").x[0])
    assert "00003" in caplog.text and "3 float values" in caplog.text
    assert main(["evaluate", str(run_dir), str(root), "--pos", "odd", "--neg", "train",
                 "--no-progress"]) == 0
    assert main(_train_argv(root, tmp_path / "run", folder="odd", method="nvp")) == 0


def test_train_leaves_nothing_when_terminated(dataset: Path, tmp_path: Path) -> None:
    """SIGTERM mid-training: exit 143, no run folder, no temporary; a later run clears the
    temporary a SIGKILLed run left."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "anomalynav.apps.cli", *_train_argv(dataset, out)]
    argv[argv.index("3")] = "2000"  # --epochs: long enough to be killed mid-way
    for sig in (signal.SIGTERM, signal.SIGKILL):
        proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".run.*.tmp/logs/*")) and time.monotonic() < deadline:
            time.sleep(0.1)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        assert not out.exists()
        if sig == signal.SIGTERM:
            assert proc.returncode == 128 + signal.SIGTERM, err
            assert "Traceback" not in err and "terminated" in err
            assert not list(tmp_path.glob(".run*")), "temporary left"
        else:
            assert list(tmp_path.glob(".run.*.tmp")), "SIGKILL should leave its temporary"
    assert main(_train_argv(dataset, out)) == 0
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert os.listdir(out)


@pytest.mark.parametrize(("opts", "needle"), [
    ({"lr": "inf"}, "lr a finite number"),
    ({"lr": "nan"}, "lr a finite number"),
    ({"seed": "-1"}, "seed must be"),
    ({"seed": str(10**30)}, "seed must be"),
    ({"epochs": str(10**12)}, "at most"),
])
def test_bad_training_options_are_one_line(opts: dict, needle: str, dataset: Path,
                                           tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(_train_argv(dataset, tmp_path / "run", **opts), capsys, needle)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("target", ["file", "notes"])
def test_demo_refuses_an_out_folder_that_is_not_its_own(target: str, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    out = tmp_path / target
    if target == "file":
        out.write_text("keep")
    else:
        out.mkdir()
        (out / "thesis.tex").write_text("keep")
    before = _tree(tmp_path)
    _expect_error(["demo", "--out", str(out), "--no-progress"], capsys, str(out))
    assert _tree(tmp_path) == before


def test_demo_accepts_its_own_earlier_folder(tmp_path: Path) -> None:
    """A second `make demo` must not be refused by what the first one wrote, the ONNX
    export included (it was: its folder was missing from the demo's own entries)."""
    from anomalynav.apps.demo import DEMO_ENTRIES, ONNX_FOLDER, check_out_folder
    from anomalynav.errors import InputError

    out = tmp_path / "demo-output"
    for name in DEMO_ENTRIES:
        (out / name).mkdir(parents=True)
    (out / ONNX_FOLDER / "nvp-fixed_RGB+G+N.onnx").write_bytes(b"onnx")
    check_out_folder(out)
    (out / "thesis.tex").write_text("keep")
    with pytest.raises(InputError, match=r"thesis\.tex"):
        check_out_folder(out)


def test_train_with_negatives_records_them_and_one_class_methods_refuse(
        dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "svdd"
    assert main(_train_argv(dataset, run, method="svdd-hard", negatives="val/sun_neg")) == 0
    desc = json.loads((run / "model.json").read_text())
    assert desc["training_data"]["n_negatives"] == 60
    _expect_error(_train_argv(dataset, tmp_path / "nvp", method="nvp-fixed",
                              negatives="val/sun_neg"), capsys, "positives only")
    assert not (tmp_path / "nvp").exists()
    for negatives in ("train", "."):  # the training patches, or a folder holding them
        _expect_error(_train_argv(dataset, tmp_path / "ae2", method="ae",
                                  negatives=negatives), capsys, "overlaps the training folder")
    assert not (tmp_path / "ae2").exists()


# ------------------------------------------------------------- outputs that feed the next command

@pytest.fixture(scope="module")
def walked(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 3-frame simulated sortie, its infer folder and its map (made from the infer folder)."""
    root = tmp_path_factory.mktemp("walked")
    paths = {"sortie": root / "sortie", "infer": root / "inf", "map": root / "map"}
    assert main(["simulate", "--world", "site", "--frames", "3", "--resolution", "160x120",
                 "--out", str(paths["sortie"]), "--no-progress"]) == 0
    assert main(["infer", str(run_dir), str(paths["sortie"]), "--out", str(paths["infer"]),
                 "--no-progress"]) == 0
    assert main(["map", str(paths["infer"]), "--out", str(paths["map"]), "--resolution",
                 "0.2", "--no-progress"]) == 0
    return paths


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_a_write_error_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """A full disk or a read-only folder (OSError) is reported like bad input."""
    import anomalynav.apps.cli as cli

    def full(args: list[str]) -> None:
        raise OSError(28, "No space left on device", "/robot/logs/map")

    monkeypatch.setattr(cli, "app", full)
    assert main(["map"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "anomalynav: error: /robot/logs/map: No space left on device"


def test_a_write_error_names_the_output_not_its_temporary(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A read-only folder while writing --out names --out and the file in it, not the
    hidden temporaries atomic_file and atomic_dir write first."""
    import anomalynav.apps.cli as cli

    def denied(args: list[str]) -> None:
        raise PermissionError(13, "Permission denied",
                              "/robot/ro/.o.17991.mxjoy9x0.tmp/scores/000001.npy",
                              None, "/robot/ro/.m.onnx.55.abcdefgh.tmp.onnx")

    monkeypatch.setattr(cli, "app", denied)
    assert main(["infer"]) == 2
    assert capsys.readouterr().err.strip() == ("anomalynav: error: /robot/ro/o/scores/"
                                               "000001.npy -> /robot/ro/m.onnx: "
                                               "Permission denied")


def test_a_saved_model_is_readable_by_others_as_the_umask_says(tmp_path: Path) -> None:
    """safetensors writes its file anew (0600): atomic_file gives it the umask's mode last."""
    old = os.umask(0o022)
    try:
        folder = wrap(random_model("gauss"), "gauss").save(tmp_path / "run")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in folder.iterdir() if p.is_file()}
    assert modes == {"model.json": 0o644, "model.safetensors": 0o644}


@pytest.mark.parametrize("command", ["infer", "map", "navigate"])
def test_an_output_folder_holding_the_model_is_refused(command: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    """Replacing --out would delete the model that scores (an .onnx or a run inside it)."""
    out = tmp_path / "out"
    run = wrap(random_model("gauss"), "gauss").save(out / "model")
    sortie = tmp_path / "sortie"
    sortie.mkdir()
    argv = {"infer": ["infer", str(run), str(sortie)], "map": ["map", str(run), str(sortie)],
            "navigate": ["navigate", str(run)]}[command]
    if command == "navigate":  # an earlier run of navigate --online: its adapted model/
        from anomalynav.navigation.navigate import NAVIGATE_FORMAT

        (out / "navigate.json").write_text(json.dumps({"format": NAVIGATE_FORMAT}))
    else:  # a sortie to score: read past the model check
        write_sortie(sortie, n_frames=1)
    _expect_error([*argv, "--out", str(out), "--no-progress"], capsys,
                  str(out), "must not be the model or hold it")
    assert (run / "model.safetensors").is_file()


def test_a_path_with_a_line_break_gives_a_one_line_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(["show", str(tmp_path / "my\nsortie"), "--out", str(tmp_path / "s.png")],
                  capsys, "my\\nsortie")


def test_an_output_inside_a_file_is_one_line(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "f.txt").write_text("mine\n")
    _expect_error(["simulate", "--frames", "1", "--resolution", "64x48", "--out",
                   str(tmp_path / "f.txt" / "s"), "--no-progress"], capsys,
                  "f.txt", "not a folder")
    assert (tmp_path / "f.txt").read_text() == "mine\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


@pytest.mark.parametrize("case", ["evaluate_json", "evaluate_roc", "show", "study_report"])
def test_a_file_output_never_replaces_an_input(case: str, run_dir: Path, dataset: Path,
                                               walked: dict[str, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """--out / --json / --roc naming one of the command's own input files is refused, the
    file untouched (it was overwritten with exit 0); a new file beside the inputs is fine."""
    evaluate = ["evaluate", str(run_dir), str(dataset), "--pos", "val/sun_pos", "--neg",
                "val/sun_neg", "--no-progress"]
    sortie = _copy(walked["sortie"], tmp_path / "sortie")
    study = tmp_path / "study"
    study.mkdir()
    (study / "results.sqlite").write_bytes(b"SQLite format 3\0 results")
    target, argv, what = {
        "evaluate_json": (run_dir / "model.json", [*evaluate, "--json"], "model"),
        "evaluate_roc": (sorted((dataset / "val" / "sun_pos").iterdir())[0],
                         [*evaluate, "--roc"], "data root"),
        "show": (sortie / "sortie.json", ["show", str(sortie), "--out"], "sortie"),
        "study_report": (study / "results.sqlite", ["study", "report", str(study), "--out"],
                         "study")}[case]
    before = target.read_bytes()
    _expect_error([*argv, str(target)], capsys, str(target), f"would replace a file of the "
                  f"{what}")
    assert target.read_bytes() == before
    if case == "show":
        assert main([*argv, str(sortie / "sheet.png")]) == 0
        assert (sortie / "sheet.png").stat().st_size > 0


def test_infer_evaluate_without_labels_writes_nothing(walked: dict[str, Path], run_dir: Path,
                                                      tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    sortie = _copy(walked["sortie"], tmp_path / "nolabels")
    for label in (sortie / "frames").glob("*_label.png"):
        label.unlink()
    earlier = _copy(walked["infer"], tmp_path / "inf")
    before = _tree(earlier)
    _expect_error(["infer", str(run_dir), str(sortie), "--out", str(earlier), "--evaluate",
                   "--no-progress"], capsys, "000000_label.png", "--evaluate")
    assert _tree(earlier) == before
    _expect_error(["infer", str(run_dir), str(sortie), "--out", str(tmp_path / "new"),
                   "--evaluate", "--no-progress"], capsys, "label")
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(("option", "value"), [("--max-step", "1e308"),
                                              ("--decisive-range", "nan"),
                                              ("--full-confidence-m", "-1")])
def test_map_option_errors_name_the_option(option: str, value: str, walked: dict[str, Path],
                                           tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(["map", str(walked["infer"]), "--out", str(tmp_path / "m"), option, value,
                   "--no-progress"], capsys, f"{option} must be")
    assert not (tmp_path / "m").exists()


def test_a_failed_plan_leaves_the_earlier_plan_whole(walked: dict[str, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    from anomalynav.data.artifacts import load_map

    tmap = load_map(walked["map"])
    rows, cols = np.nonzero(tmap.count > 0)
    a, b = tmap.grid.centre_of(rows[:1], cols[:1])[0], tmap.grid.centre_of(rows[-1:],
                                                                         cols[-1:])[0]
    out = tmp_path / "plan"
    argv = ["plan", str(walked["map"]), "--start", f"{a[0]},{a[1]}", "--goal",
            f"{b[0]},{b[1]}", "--allow-unknown", "--out", str(out)]
    assert main(argv) == 0
    (out / "plan.png").unlink()
    (out / "plan.png").mkdir()
    before = _tree(out)
    argv[argv.index("--goal") + 1] = f"{a[0]},{a[1]}"
    _expect_error(argv, capsys, "plan.png", "folder")
    assert _tree(out) == before


def test_map_refuses_an_infer_folder_missing_a_score_map(walked: dict[str, Path],
                                                         tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    inf = _copy(walked["infer"], tmp_path / "inf")
    (inf / "scores" / "000001.npy").unlink()
    _expect_error(["map", str(inf), "--out", str(tmp_path / "map"), "--no-progress"], capsys,
                  "000001.npy", "missing")
    assert not (tmp_path / "map").exists()


def test_an_infer_folder_maps_from_any_working_folder(run_dir: Path, walked: dict[str, Path],
                                                      tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """infer.json records the sortie so that map finds it from elsewhere (it was given as a
    path relative to where infer ran)."""
    _copy(walked["sortie"], tmp_path / "here" / "s")
    monkeypatch.chdir(tmp_path / "here")
    assert main(["infer", str(run_dir), "s", "--out", "inf", "--no-progress"]) == 0
    monkeypatch.chdir(tmp_path)
    assert main(["map", "here/inf", "--out", "map", "--resolution", "0.2",
                 "--no-progress"]) == 0
    assert (tmp_path / "map" / "map.json").is_file()


@pytest.mark.parametrize("kind", ["grey", "rgba", "16-bit"])
def test_a_colour_frame_that_is_not_8_bit_rgb_is_refused(kind: str, walked: dict[str, Path],
                                                         run_dir: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    import cv2

    sortie = _copy(walked["sortie"], tmp_path / "s")
    png = sortie / "frames" / "000001_rgb.png"
    bgr = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    img = {"grey": cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY),
           "rgba": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
           "16-bit": bgr.astype(np.uint16) * 257}[kind]
    assert cv2.imwrite(str(png), img)
    _expect_error(["infer", str(run_dir), str(sortie), "--out", str(tmp_path / "inf"),
                   "--no-progress"], capsys, "000001_rgb.png", "(120, 160, 3)")
    assert not (tmp_path / "inf").exists()


def test_a_poses_file_with_a_byte_order_mark_reads_as_without(walked: dict[str, Path],
                                                              tmp_path: Path) -> None:
    """Spreadsheet programs save CSV with a UTF-8 byte order mark."""
    from anomalynav.data.sortie import read_sortie

    sortie = _copy(walked["sortie"], tmp_path / "s")
    for name in ("poses.csv", "footholds.csv"):
        path = sortie / name
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    got, want = read_sortie(sortie), read_sortie(walked["sortie"])
    assert np.array_equal(got.poses, want.poses)
    assert np.array_equal(got.footholds.xyz, want.footholds.xyz)


def test_simulate_does_not_replace_an_ingested_sortie(walked: dict[str, Path], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    """A robot's log turned into a sortie may be all its owner has; a simulated one can be
    simulated again."""
    sortie = _copy(walked["sortie"], tmp_path / "s")
    meta = json.loads((sortie / "sortie.json").read_text())
    (sortie / "sortie.json").write_text(json.dumps({**meta, "source": "rosbag"}))
    before = _tree(sortie)
    _expect_error(["simulate", "--frames", "1", "--resolution", "64x48", "--out", str(sortie),
                   "--no-progress"], capsys, "'rosbag'", "refusing to replace")
    assert _tree(sortie) == before
    (sortie / "sortie.json").write_text(json.dumps(meta))
    assert main(["simulate", "--frames", "1", "--resolution", "64x48", "--out", str(sortie),
                 "--no-progress"]) == 0
