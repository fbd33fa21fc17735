"""The Detector contract over all eight methods, quality on G+N, validation and files."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic import make_patches, make_split

from anomalynav.data.modalities import frame_stack
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError
from anomalynav.metrics import evaluate_scores
from anomalynav.models.cells import cell_centres
from anomalynav.models.detector import Detector
from anomalynav.models.methods import METHODS, parse_device

TINY = {"epochs": 2, "ae_epochs": 2}


@pytest.fixture(scope="module")
def flat() -> dict[str, tuple[PatchSet, PatchSet]]:
    """Per modality set: (200 training, 40 test) flat-ground patches."""
    train, test = make_patches(200, "flat", seed=0), make_patches(40, "flat", seed=1)
    return {m: (train.with_modalities(m), test.with_modalities(m))
            for m in ("RGB", "D", "RGB+G+N")}


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory, flat: dict) -> tuple[Detector, Path]:
    """A small fitted nvp-fixed RGB+G+N model and its folder."""
    det = Detector("nvp-fixed", "RGB+G+N", **TINY).fit(flat["RGB+G+N"][0], progress=False)
    return det, det.save(tmp_path_factory.mktemp("model") / "nvp")


@pytest.mark.parametrize("modalities", ["RGB", "D", "RGB+G+N"])
@pytest.mark.parametrize("method", list(METHODS))
def test_contract(method: str, modalities: str, flat: dict, tmp_path: Path) -> None:
    train, test = flat[modalities]
    det = Detector(method, modalities, seed=3, **TINY)
    assert det.fit(train, progress=False) is det
    scores = det.score(test)
    assert scores.shape == (len(test),) and scores.dtype == np.float64
    assert np.isfinite(scores).all()
    # Polarity (sign convention of every head): inputs far outside the training range
    # (x10; the bias-free encoder is positively homogeneous, so their embeddings are
    # scaled x10 too) must score higher. Quality is tested on G+N below.
    assert det.score(test.x * 10).mean() > scores.mean()
    pred = det.predict(test)
    assert pred.dtype == bool and pred.shape == (len(test),)
    np.testing.assert_array_equal(pred, scores > det.threshold_)
    assert det.history_ and all(np.isfinite(r["train_loss"]) for r in det.history_)
    assert_dense_equals_patch_scores(det)

    (tmp_path / "model" / "logs").mkdir(parents=True)  # save() leaves other files alone
    loaded = Detector.load(det.save(tmp_path / "model"))
    assert (tmp_path / "model" / "logs").is_dir()
    np.testing.assert_array_equal(loaded.score(test.x), scores)
    assert loaded.threshold_ == det.threshold_
    assert loaded.get_params() == det.get_params()

    again = Detector(method, modalities, seed=3, **TINY).fit(train, progress=False)
    np.testing.assert_array_equal(again.score(test), scores)


def assert_dense_equals_patch_scores(det: Detector) -> None:
    """The dense map of a frame at every cell centre equals ``score`` of the patch cut there."""
    stack = np.random.default_rng(4).uniform(
        0, 1, (det.modalities_.n_channels, 41, 47)).astype(np.float32)
    dense = det.score_image(stack)
    vs, us = np.meshgrid(*cell_centres(41, 47), indexing="ij")
    patches = np.stack([stack[:, v - 16:v + 16, u - 16:u + 16]
                        for v, u in zip(vs.ravel(), us.ravel(), strict=True)])
    expected = det.score(patches)
    np.testing.assert_allclose(dense[vs.ravel(), us.ravel()], expected, rtol=2e-4,
                               atol=1e-5 * np.abs(expected).max())


def synthetic_frame(height: int = 48, width: int = 64) -> dict[str, np.ndarray]:
    """A raw RGB-D frame: a slanted wall with a box in front, camera looking along world x."""
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:height, 0:width]
    depth = (2.0 + 0.02 * v + 0.01 * u).astype(np.float32)
    depth[15:35, 20:40] = 1.4
    depth[:3, :5] = 0.0  # no return
    return {"rgb": rng.integers(0, 256, (height, width, 3), dtype=np.uint8), "depth": depth,
            "K": np.array([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]]),
            "R": np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])}


_FRESH_PROCESS = """
import sys
import numpy as np
from anomalynav.models.detector import Detector
frame = np.load(sys.argv[2])
det = Detector.load(sys.argv[1])
stack, valid = det.frame_input(frame["rgb"], frame["depth"], frame["K"], frame["R"])
np.save(sys.argv[3], det.score_image(stack, valid), allow_pickle=False)
"""


def test_saved_model_scores_a_frame_identically_in_a_fresh_process(
        flat: dict, tmp_path: Path) -> None:
    """Pre-processing (here a non-default normals window) travels in model.json alone."""
    train = dataclasses.replace(flat["RGB+G+N"][0], normals_window=11)
    det = Detector("svdd-hard", "RGB+G+N", epochs=1).fit(train, progress=False)
    folder = det.save(tmp_path / "model")
    frame = synthetic_frame()
    np.savez(tmp_path / "frame.npz", **frame)
    expected = det.score_image(*det.frame_input(frame["rgb"], frame["depth"], frame["K"],
                                                frame["R"]))
    subprocess.run([sys.executable, "-c", _FRESH_PROCESS, str(folder),
                    str(tmp_path / "frame.npz"), str(tmp_path / "scores.npy")], check=True)
    scores = np.load(tmp_path / "scores.npy")
    assert scores.dtype == np.float32 and np.isfinite(scores).any()
    assert np.array_equal(scores, expected, equal_nan=True)
    desc = json.loads((folder / "model.json").read_text())
    assert desc["preprocessing"]["normals_window"] == 11
    default = det.score_image(*frame_stack("RGB+G+N", frame["rgb"], frame["depth"],
                                           frame["K"], frame["R"]))
    assert not np.array_equal(default, expected, equal_nan=True)


def test_training_data_brings_its_extract_window(flat: dict, tmp_path: Path) -> None:
    """load_anna reads the window and the speckle filling of an extract's summary.json (an
    older one, without the key, cut raw depth); fit records both."""
    from anomalynav.data.anna import EXTRACT_FORMAT, load_anna, write_anna

    patches = flat["D"][0].subset(slice(0, 12))
    for name, options in (("a", {"window": 11, "fill_speckles": True}), ("b", {"window": 21}),
                          ("old", {"window": 11}), ("plain", None)):
        write_anna(tmp_path / name / "pos", patches)
        if options is not None:
            (tmp_path / name / "summary.json").write_text(json.dumps(
                {"format": EXTRACT_FORMAT, "options": options}))
    loaded = load_anna(tmp_path, ["a/pos"], modalities="D", progress=False)
    assert loaded.normals_window == 11 and loaded.fill_speckles
    plain = load_anna(tmp_path, ["plain/pos"], modalities="D", progress=False)
    assert plain.normals_window == 15 and not plain.fill_speckles
    assert not load_anna(tmp_path, ["old/pos"], progress=False).fill_speckles
    with pytest.raises(InputError, match="different normals windows"):
        load_anna(tmp_path, ["a/pos", "b/pos"], progress=False)
    with pytest.raises(InputError, match="with and without filled depth speckles"):
        load_anna(tmp_path, ["a/pos", "old/pos"], progress=False)
    det = Detector("svdd-hard", "D", epochs=1).fit(loaded, progress=False)
    assert det.preprocessing_.normals_window == 11 and det.preprocessing_.fill_speckles
    old = Detector("svdd-hard", "D", epochs=1).fit(plain, progress=False)
    assert not old.preprocessing_.fill_speckles


def test_nvp_fixed_on_gn_separates_steps_and_walls_from_ground() -> None:
    train, pos, neg = make_split(300, 100, seed=0, modalities="G+N")
    det = Detector("nvp-fixed", "G+N", ae_epochs=5, epochs=20).fit(train, progress=False)
    result = evaluate_scores(det.score(pos), det.score(neg))
    assert result["auroc"] > 0.95, result


def test_threshold_is_quantile_of_heldout_training_scores(saved: tuple, flat: dict) -> None:
    det, _ = saved
    train = flat["RGB+G+N"][0]
    assert len(det.val_index_) == round(0.1 * len(train))
    heldout = det.score(train.subset(det.val_index_))
    assert det.threshold_ == pytest.approx(float(np.quantile(heldout, 0.95)), rel=1e-12)
    assert "held-out" in det.threshold_info_["rule"]
    desc = json.loads((saved[1] / "model.json").read_text())
    assert desc["threshold"]["value"] == det.threshold_
    assert desc["training_data"]["n_heldout"] == len(det.val_index_)


def test_monitor_is_logged_but_selects_nothing(flat: dict, tmp_path: Path) -> None:
    train, test = flat["RGB+G+N"]
    neg = make_patches(20, "wall", seed=2)
    plain = Detector("nvp-fixed", "RGB+G+N", **TINY).fit(train, progress=False)
    watched = Detector("nvp-fixed", "RGB+G+N", **TINY).fit(
        train, monitor=(test, neg), log_dir=tmp_path / "logs", progress=False)
    np.testing.assert_array_equal(watched.score(test), plain.score(test))
    assert watched.threshold_ == plain.threshold_
    note, *lines = [json.loads(s) for s in (tmp_path / "logs" / "train_log.jsonl").read_text()
                    .splitlines()]
    assert note["note"]["threads"] == torch.get_num_threads()  # the run's facts come first
    assert [r["stage"] for r in lines] == ["pretrain"] * 2 + ["main"] * 2
    assert all(0.0 <= r["monitor_auroc"] <= 1.0 and r["val_loss"] is not None for r in lines)
    assert list((tmp_path / "logs").glob("events.out.tfevents.*"))


def test_fit_leaves_global_rng_alone(flat: dict) -> None:
    torch.manual_seed(123)
    state = torch.get_rng_state()
    np_state = np.random.get_state()[1].copy()
    Detector("svdd-hard", "D", epochs=1).fit(flat["D"][0], progress=False)
    assert torch.equal(torch.get_rng_state(), state)
    assert np.array_equal(np.random.get_state()[1], np_state)


def test_bad_method_and_mismatched_modalities_are_refused(saved: tuple, flat: dict) -> None:
    rgb_train, rgb_test = flat["RGB"]
    with pytest.raises(InputError, match="unknown method"):
        Detector("svdd", "RGB").fit(rgb_train, progress=False)
    with pytest.raises(InputError, match="training data has modalities RGB"):
        Detector("ae", "RGB+G+N").fit(rgb_train, progress=False)
    det, _ = saved
    with pytest.raises(InputError, match=r"model expects RGB\+G\+N \(7 channels\), data has "
                                         r"RGB \(3\)"):
        det.score(rgb_test)
    with pytest.raises(InputError, match=r"7 channels.*data has 3 channels"):
        det.score(rgb_test.x)
    with pytest.raises(InputError, match="NaN"):
        det.score(np.full((1, 7, 32, 32), np.nan, dtype=np.float32))


def test_damaged_model_files_are_refused(saved: tuple, tmp_path: Path) -> None:
    _, folder = saved
    good_json = (folder / "model.json").read_text()
    good_tensors = (folder / "model.safetensors").read_bytes()

    def copy(json_text: str, tensors: bytes) -> Path:
        out = tmp_path / f"m{len(list(tmp_path.iterdir()))}"
        out.mkdir()
        (out / "model.json").write_text(json_text)
        (out / "model.safetensors").write_bytes(tensors)
        return out

    with pytest.raises(InputError, match=r"model\.json"):
        Detector.load(copy(good_json[: len(good_json) // 2], good_tensors))
    with pytest.raises(InputError, match=r"model\.safetensors.*SHA-256"):
        Detector.load(copy(good_json, good_tensors[: len(good_tensors) // 2]))
    unhashed = json.loads(good_json)
    del unhashed["tensors_sha256"]
    with pytest.raises(InputError, match=r"model\.safetensors: damaged"):
        Detector.load(copy(json.dumps(unhashed), good_tensors[: len(good_tensors) // 2]))
    desc = json.loads(good_json)
    desc["architecture"]["n_couplings"] = 4
    with pytest.raises(InputError, match=r"model\.safetensors.*do not match"):
        Detector.load(copy(json.dumps(desc), good_tensors))
    desc = json.loads(good_json)
    desc["method"] = "nope"
    desc["params"]["method"] = "nope"
    with pytest.raises(InputError, match=r"model\.json"):
        Detector.load(copy(json.dumps(desc), good_tensors))
    with pytest.raises(InputError, match=r"model\.json"):
        Detector.load(tmp_path / "missing")


def _edited_copy(folder: Path, out: Path, edit, tensors=None) -> Path:
    """A copy of a saved model with ``edit(desc)`` applied to model.json (and, if given,
    other tensors, whose hash is updated so only the edit itself can be refused)."""
    import hashlib
    import shutil

    from safetensors.torch import save_file

    shutil.copytree(folder, out)
    desc = json.loads((out / "model.json").read_text())
    if tensors is not None:
        save_file(tensors, str(out / "model.safetensors"))
        desc["tensors_sha256"] = hashlib.sha256(
            (out / "model.safetensors").read_bytes()).hexdigest()
    edit(desc)
    (out / "model.json").write_text(json.dumps(desc))
    return out


def _set(path: str, value: object):
    def edit(desc: dict) -> None:
        *parents, last = path.split(".")
        node = desc
        for key in parents:
            node = node[key]
        node[last] = value
    return edit


@pytest.mark.parametrize(("path", "value", "needle"), [
    ("threshold.value", float("nan"), "NaN"),
    ("threshold.value", "0.5", "threshold.value"),
    ("threshold.value", True, "threshold.value"),
    ("threshold.score_quantiles.q95", float("inf"), "Infinity"),
    ("method", "svdd-hard", "head"),            # another method on these tensors
    ("method", "nvp", None),                     # same head, other training: allowed
    ("modalities", "RGB+D+N+A", "channels"),     # same channel count, other meaning
    ("modalities", "RGB", "channels"),
    ("architecture.in_channels", 8, "input channels"),
    ("architecture.n_couplings", -3, "positive"),
    ("architecture.hidden", 1e300, "integer"),
    ("params.seed", "zero", "params.seed"),
    ("params.device", 10**400, "params.device"),
    ("architecture.feature_dim", 100_000, "at most"),
    ("params.bogus", 1, "unknown parameters"),
    ("params.method", "ae", "differs"),
    ("history", {"a": 1}, "history"),
    ("preprocessing.normals_window", 14, "normals_window"),
    ("preprocessing.fill_speckles", 1, "fill_speckles"),
    ("preprocessing.depth_scale_m", 5.0, "depth_scale_m"),
    ("preprocessing.modalities", "RGB", "differ"),
    ("preprocessing", None, "preprocessing"),
    ("training_data", [], "training_data"),
    ("training_data.centre_depth_m", {"q99": "abc"}, "q99 must be a finite number"),
    ("training_data.centre_depth_m", {"q99": -5.0}, "q99 must be a positive depth"),
    ("training_data.centre_depth_m", 3.0, "centre_depth_m must be a JSON object"),
])
def test_model_json_is_validated_at_load(path: str, value: object, needle: str | None,
                                         saved: tuple, tmp_path: Path) -> None:
    _, folder = saved
    out = _edited_copy(folder, tmp_path / "m", _set(path, value))
    if needle is None:
        assert Detector.load(out).method == value
        return
    with pytest.raises(InputError, match=needle) as info:
        Detector.load(out)
    assert str(info.value).startswith(str(out / "model.json"))


def test_non_finite_weights_are_a_damaged_model(saved: tuple, tmp_path: Path) -> None:
    det, folder = saved
    tensors = {k: v.detach().cpu().contiguous().clone()
               for k, v in det.model_.state_dict().items()}
    key = sorted(tensors)[0]
    tensors[key].view(-1)[0] = float("nan")
    out = _edited_copy(folder, tmp_path / "m", lambda d: None, tensors)
    with pytest.raises(InputError, match=f"{key}.*NaN") as info:
        Detector.load(out)
    assert str(info.value).startswith(str(out / "model.safetensors"))


@pytest.mark.parametrize("edit", ["out_of_range", "repeated", "inverse"])
def test_a_flow_permutation_that_is_none_is_a_damaged_model(edit: str, saved: tuple,
                                                              tmp_path: Path) -> None:
    """perm / inv_perm buffers out of range (an index error later), repeated (wrong scores
    with exit 0) or not each other's inverse are refused at load, naming the file."""
    det, folder = saved
    tensors = {k: v.detach().cpu().contiguous().clone()
               for k, v in det.model_.state_dict().items()}
    key = "flow.flow.couplings.1.perm"
    if edit == "out_of_range":
        tensors[key][0] = 10**9
    elif edit == "repeated":
        tensors[key][:] = 0
    else:
        key = key.replace("perm", "inv_perm")
        tensors[key] = tensors[key].flip(0)
    out = _edited_copy(folder, tmp_path / "m", lambda d: None, tensors)
    with pytest.raises(InputError, match=f"{key}.*not a permutation") as info:
        Detector.load(out)
    assert str(info.value).startswith(str(out / "model.safetensors"))
    assert Detector.load(folder).method == "nvp-fixed"


def test_format_1_models_still_load(saved: tuple, tmp_path: Path, flat: dict) -> None:
    """Version 1 stored method and modalities in params too; it loads and scores the same."""
    det, folder = saved

    def v1(desc: dict) -> None:
        desc["format_version"] = 1
        desc["params"].update(method=desc["method"], modalities=desc["modalities"])

    loaded = Detector.load(_edited_copy(folder, tmp_path / "m", v1))
    test = flat["RGB+G+N"][1]
    assert np.array_equal(loaded.score(test), det.score(test))
    assert loaded.get_params() == det.get_params()


def test_format_2_models_load_with_the_default_preprocessing(saved: tuple, tmp_path: Path,
                                                            flat: dict) -> None:
    """Version 2 recorded the scaling as prose and no normals window: defaults apply."""
    det, folder = saved

    def v2(desc: dict) -> None:
        desc["format_version"] = 2
        desc["scaling"] = desc.pop("preprocessing") and "RGB/255, D/10 m, ..."

    loaded = Detector.load(_edited_copy(folder, tmp_path / "m", v2))
    assert loaded.preprocessing_ == dataclasses.replace(det.preprocessing_,
                                                        fill_speckles=False)
    assert loaded.preprocessing_.normals_window == 15
    test = flat["RGB+G+N"][1]
    assert np.array_equal(loaded.score(test), det.score(test))


def test_format_3_models_score_raw_depth(saved: tuple, tmp_path: Path) -> None:
    """Version 3 had no ``fill_speckles``: such a model scores frames as it was trained,
    speckles and all; a version 4 file without the key is read the same way."""
    det, folder = saved
    assert det.preprocessing_.fill_speckles

    def v3(desc: dict) -> None:
        desc["format_version"] = 3
        del desc["preprocessing"]["fill_speckles"]

    loaded = Detector.load(_edited_copy(folder, tmp_path / "m", v3))
    assert loaded.preprocessing_ == dataclasses.replace(det.preprocessing_,
                                                        fill_speckles=False)


def test_device_specs_are_checked_in_one_place(flat: dict) -> None:
    with pytest.raises(InputError, match=r"unknown device 'gpu'"):
        Detector("svdd-hard", "D", epochs=1, device="gpu").fit(flat["D"][0], progress=False)
    for bad in ("cuda:x", "cuda:", "CPU"):
        with pytest.raises(InputError, match="unknown device"):
            parse_device(bad)
    assert [parse_device(d) for d in ("auto", "cpu", "cuda", "cuda:1", "mps")] == [
        "auto", "cpu", "cuda", "cuda:1", "mps"]
    missing = f"cuda:{torch.cuda.device_count()}"  # one past the last GPU (cuda:0 on CPU)
    with pytest.raises(InputError, match="not available"):
        Detector("svdd-hard", "D", epochs=1, device=missing).fit(flat["D"][0], progress=False)


def test_scores_are_always_finite(saved: tuple) -> None:
    """Overflowing scores read as the most anomalous value, never NaN or inf."""
    det, _ = saved
    x = np.zeros((2, 7, 32, 32), np.float32)
    x[1] = 3e38
    s = det.score(x)
    assert np.isfinite(s).all() and s[1] >= s[0]


@pytest.mark.parametrize("method", ["ae", "svdd-hard"])
def test_labelled_negatives_raise_their_scores(method: str, flat: dict) -> None:
    """Deep SAD's term: the labelled negatives score higher, relative to the positives'
    threshold, than after the same fit without them; the count is recorded."""
    train = flat["RGB+G+N"][0]
    negatives = make_patches(20, "step", seed=5, modalities="RGB+G+N")
    fits = [Detector(method, "RGB+G+N", seed=2, epochs=8, ae_epochs=8).fit(
        train, progress=False, negatives=negs) for negs in (None, negatives)]
    plain, taught = fits
    unseen = make_patches(40, "step", seed=9, modalities="RGB+G+N")
    for x in (negatives, unseen):  # the labelled ones and other steps alike
        ratio = [float(np.median(d.score(x))) / d.threshold_ for d in fits]
        assert ratio[1] > 1.5 * ratio[0]
    assert taught.train_summary_["n_negatives"] == 20
    assert plain.train_summary_["n_negatives"] == 0


def test_negatives_are_refused_by_one_class_only_methods(flat: dict) -> None:
    negatives = make_patches(10, "step", seed=5, modalities="D")
    with pytest.raises(InputError, match="positives only"):
        Detector("nvp-fixed", "D", **TINY).fit(flat["D"][0], progress=False,
                                                negatives=negatives)


def test_ae_gauss_fuses_both_scores_in_units_of_held_out_medians(flat: dict) -> None:
    train = flat["RGB+G+N"][0]
    det = Detector("ae-gauss", "RGB+G+N", seed=1, **TINY).fit(train, progress=False)
    model = det.model_
    held = torch.from_numpy(train.subset(det.val_index_).x)
    with torch.inference_mode():
        error, distance = model.components(held)
    np.testing.assert_allclose(model.fusion_ref.numpy(),
                               [float(error.median()), float(distance.median())], rtol=1e-6)
    x = torch.from_numpy(flat["RGB+G+N"][1].x)
    with torch.inference_mode():
        e, d = model.components(x)
    expected = np.log(e.numpy() / model.fusion_ref[0].item()) + np.log(
        d.numpy() / model.fusion_ref[1].item())
    np.testing.assert_allclose(det.score(flat["RGB+G+N"][1]), expected, rtol=1e-4, atol=1e-5)
