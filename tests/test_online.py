"""The online learner (issue 16): it adapts to new ground from footholds alone, its memory
stays bounded on a long stream, and ``anomalynav online`` writes an infer folder that the
later stages read unchanged."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from frames import random_model, wrap

from anomalynav.apps.cli import main
from anomalynav.camera import R_LINK_OPTICAL, intrinsics, pixel_rays
from anomalynav.data.artifacts import INFER_FORMAT
from anomalynav.data.sortie import read_sortie
from anomalynav.errors import InputError
from anomalynav.models.detector import Detector
from anomalynav.online import OnlineLearner, OnlineSettings
from anomalynav.online.evaluate import auroc_curves, recovery, window_auroc
from anomalynav.online.memory import SamplePool
from anomalynav.sim import SimSettings, simulate_sortie


@dataclass(frozen=True, eq=False)
class Scene:
    """A camera 0.6 m above level ground, pitched 35 degrees down: K, size, rotation, depth."""

    K: np.ndarray
    width: int
    height: int
    R: np.ndarray
    depth: np.ndarray


def scene(width: int = 96, height: int = 72) -> Scene:
    K = intrinsics(60.0 * width / 96, 60.0 * width / 96, (width - 1) / 2, (height - 1) / 2)
    pitch = np.radians(35.0)
    R = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0],
                  [-np.sin(pitch), 0, np.cos(pitch)]]) @ R_LINK_OPTICAL
    rays = pixel_rays(K, height, width) @ R.T
    with np.errstate(divide="ignore"):
        depth = np.where(rays[..., 2] < -1e-3, -0.6 / rays[..., 2], 0.0).astype(np.float32)
    depth[depth > 6] = 0
    return Scene(K, width, height, R, depth)


SCENE = scene()


def ground_frame(sc: Scene, x: float, colour: tuple[int, int, int], seed: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_camera, rgb) of the camera at x over level ground of one noisy colour."""
    T = np.eye(4)
    T[:3, :3] = sc.R
    T[:3, 3] = [x, 0.0, 0.6]
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 12, (sc.height, sc.width, 3))
    return T, np.clip(np.array(colour) + noise, 0, 255).astype(np.uint8)


def feed(learner: OnlineLearner, sc: Scene, start: int, n: int,
         colour: tuple[int, int, int]) -> None:
    """n frames 0.25 m apart; after each, touchdowns 1.0-1.6 m ahead of the frame before."""
    for k in range(start, start + n):
        T, rgb = ground_frame(sc, 0.25 * k, colour, k)
        learner.score_frame(float(k), rgb, sc.depth, T)
        if k > start:
            ahead = np.array([[0.25 * (k - 1) + dx, dy, 0.0] for dx in (1.0, 1.3, 1.6)
                              for dy in (-0.2, 0.2)])
            learner.learn(ahead, np.full(6, k - 0.5), 6 * k + np.arange(6))


def ground_score(learner: OnlineLearner, colour: tuple[int, int, int], seed: int) -> float:
    """Median score of ground of one colour at the footholds' depths (1-2 m) in a fresh
    frame, scored by the learner's model as a Detector (the frame is not remembered)."""
    T, rgb = ground_frame(SCENE, 0.0, colour, seed)
    depth = SCENE.depth
    stack, _ = learner.preprocessing.frame_input(rgb, depth, SCENE.K, T[:3, :3])
    scores = learner.detector().score_image(stack, (depth > 1.0) & (depth < 2.0))
    return float(np.nanmedian(scores))


def test_learner_adapts_to_a_new_ground_texture_from_its_footholds() -> None:
    learner = OnlineLearner(None, SCENE.K, SCENE.width, SCENE.height,
                            OnlineSettings(min_rows=10, seed=0))
    grey, red = (110, 110, 100), (190, 60, 40)
    feed(learner, SCENE, 0, 12, grey)
    assert learner.ready and learner.pool.sizes()["recent"] > 10
    grey_before, red_before = ground_score(learner, grey, 99), ground_score(learner, red, 98)
    assert red_before > 10 * grey_before  # the new texture is anomalous at first
    feed(learner, SCENE, 100, 12, red)  # the robot walks onto it: its footholds are red ground
    red_after = ground_score(learner, red, 98)
    assert red_after < red_before / 10
    assert red_after < learner.threshold  # now accepted at the learner's own threshold
    # replay: the old ground is not forgotten
    assert ground_score(learner, grey, 99) < learner.threshold


def test_memory_stays_bounded_over_1000_frames() -> None:
    settings = OnlineSettings(buffer_frames=6, recent_rows=40, replay_rows=30, heldout_rows=10,
                              min_rows=10)
    small = scene(64, 48)
    learner = OnlineLearner(None, small.K, small.width, small.height, settings, "RGB")
    feed(learner, small, 0, 1000, (110, 110, 100))
    assert learner.n_frames == 1000
    assert len(learner.frames) == 6
    assert learner.pool.sizes() == {"recent": 40, "replay": 30, "heldout": 10}
    assert learner.pool.training.shape == (70, 6)  # RGB: mean and std of 3 channels


def test_pool_replay_is_a_uniform_reservoir() -> None:
    pool = SamplePool(1, recent=1, replay=100, heldout=0, seed=3)
    for i in range(10_001):
        pool.add(np.array([[float(i)]]), heldout=False)
    old = pool.training[1:, 0]
    assert len(old) == 100 and len(set(old.tolist())) == 100
    assert 3000 < old.mean() < 7000  # kept from the whole stream, not only its start


@pytest.mark.parametrize("bad", [{"buffer_frames": 0}, {"min_rows": 1},
                                 {"threshold_quantile": 1.0}, {"prior_weight": -1.0},
                                 {"replay_rows": -1}, {"heldout_every": 1}])
def test_bad_settings_are_input_errors(bad: dict[str, object]) -> None:
    with pytest.raises(InputError):
        OnlineSettings(**bad)


@pytest.fixture(scope="module")
def changing_sortie(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("online") / "sortie"
    return simulate_sortie(out, SimSettings(world="site", condition="sun,rain", frames=12,
                                            seed=0, resolution=(212, 120)), progress=False)


def test_schedule_changes_the_condition_mid_walk(changing_sortie: Path) -> None:
    meta = json.loads((changing_sortie / "sortie.json").read_text())
    assert meta["condition"] == "sun,rain"
    assert meta["conditions"] == [{"condition": "sun", "first_frame": 0, "last_frame": 5},
                                  {"condition": "rain", "first_frame": 6, "last_frame": 11}]
    depth = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
             for p in sorted((changing_sortie / "frames").glob("*_depth.png"))]
    holes = [float((d == 0).mean()) for d in depth]
    # rain loses more depth (auto-exposure keeps the frames as bright as the sun's)
    assert np.mean(holes[6:]) > np.mean(holes[:6]) + 0.05
    with pytest.raises(InputError, match="snow"):
        SimSettings(condition="sun,snow")
    with pytest.raises(InputError, match="at least"):
        SimSettings(condition="sun,twilight,rain", frames=2)


def test_online_cli_writes_an_infer_folder_that_map_reads(changing_sortie: Path,
                                                          tmp_path: Path) -> None:
    out = tmp_path / "online"
    assert main(["online", str(changing_sortie), "--out", str(out), "--from-scratch",
                 "--min-rows", "10", "--no-progress"]) == 0
    info = json.loads((out / "infer.json").read_text())
    assert info["format"] == INFER_FORMAT and len(info["frames"]) == 12
    assert info["online"]["updates"] > 0
    updates = [json.loads(line) for line in (out / "updates.jsonl").read_text().splitlines()]
    assert len(updates) == info["online"]["updates"]
    assert sum(u["refit"] for u in updates) == info["online"]["refits"] > 0
    # every frame records the threshold of the model that scored it: the one before its
    # own touchdowns taught the learner
    for rec in info["frames"]:
        before = [u["threshold"] for u in updates if u["frame"] < rec["position"]
                  and u["threshold"] is not None]
        assert rec["threshold"] == (before[-1] if before else None)
    assert np.isnan(np.load(out / "scores" / "000000.npy")).all()  # nothing learnt yet
    assert np.isfinite(np.load(out / "scores" / "000011.npy")).any()
    assert (out / "model" / "model.json").exists()
    assert main(["map", str(out), "--out", str(tmp_path / "map"), "--no-progress"]) == 0
    assert (tmp_path / "map" / "map.json").exists()

    # Labels never teach: the same walk with every label image blanked scores the same.
    blank = tmp_path / "blank"
    shutil.copytree(changing_sortie, blank)
    for p in (blank / "frames").glob("*_label.png"):
        cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))
    assert main(["online", str(blank), "--out", str(tmp_path / "o2"), "--from-scratch",
                 "--min-rows", "10", "--no-progress", "--no-overlays"]) == 0
    for p in sorted((out / "scores").glob("*.npy")):
        np.testing.assert_array_equal(np.load(p), np.load(tmp_path / "o2" / "scores" / p.name))


def _error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_online_cli_refuses_bad_starts(changing_sortie: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "o")
    assert "--from-scratch" in _error(["online", str(changing_sortie), "--out", out], capsys)
    assert "--buffer-frames must be" in _error(["online", str(changing_sortie), "--out", out,
                                               "--from-scratch", "--buffer-frames", "0"],
                                              capsys)
    assert "--prior-weight must be" in _error(["online", str(changing_sortie), "--out", out,
                                               "--from-scratch", "--prior-weight", "nan"],
                                              capsys)
    for modalities in ("XYZ", ""):  # an option, not the sortie; "" is not the default
        err = _error(["online", str(changing_sortie), "--out", out, "--from-scratch",
                      "--modalities", modalities], capsys)
        assert err.startswith("anomalynav: error: --modalities: unknown modality"), err
    err = _error(["online", str(changing_sortie), "--out", out, "--from-scratch",
                  "--min-rows", "100000", "--no-progress", "--no-overlays"], capsys)
    assert "fewer than the --min-rows 100000 it fits on" in err, err
    assert "does not exist" in _error(["online", str(tmp_path / "nope"), "--out", out,
                                       "--from-scratch"], capsys)
    nvp = wrap(random_model("nvp"), "nvp-fixed").save(tmp_path / "nvp")
    err = _error(["online", str(changing_sortie), "--out", out, "--model", str(nvp)], capsys)
    assert "gauss" in err and str(nvp) in err  # it names the run, not the sortie
    run = wrap(random_model("gauss"), "gauss", threshold=30.0).save(tmp_path / "o2" / "model")
    digest = (run / "model.safetensors").read_bytes()
    assert "must not be the model or hold it" in _error(
        ["online", str(changing_sortie), "--out", str(tmp_path / "o2"), "--model", str(run)],
        capsys)
    assert (run / "model.safetensors").read_bytes() == digest  # the input run survives
    assert "--modalities" in _error(["online", str(changing_sortie), "--out", out, "--model",
                                     str(nvp), "--modalities", "RGB"], capsys)
    bare = tmp_path / "bare"
    shutil.copytree(changing_sortie, bare)
    (bare / "footholds.csv").write_text(
        (bare / "footholds.csv").read_text().splitlines()[0] + "\n")
    assert "no footholds" in _error(["online", str(bare), "--out", out, "--from-scratch"],
                                    capsys)
    assert not (tmp_path / "o").exists()


def test_adapting_from_a_gauss_run_starts_from_its_gaussian(changing_sortie: Path,
                                                              tmp_path: Path) -> None:
    base = wrap(random_model("gauss"), "gauss", threshold=30.0)
    with torch.no_grad():
        base.model_.gauss.mean.fill_(0.2)
    run = base.save(tmp_path / "gauss")
    out = tmp_path / "adapted"
    assert main(["online", str(changing_sortie), "--out", str(out), "--model", str(run),
                 "--no-progress", "--no-overlays"]) == 0
    first = np.load(out / "scores" / "000000.npy")  # scored before any foothold: the base's
    sortie = read_sortie(changing_sortie)
    frame = sortie.frame(0)
    stack, _ = base.frame_input(frame.rgb, frame.depth, sortie.K, frame.T_world_camera[:3, :3])
    np.testing.assert_allclose(first, base.score_image(stack, frame.depth > 0), rtol=1e-5)
    adapted = Detector.load(out / "model")
    assert not np.allclose(adapted.model_.gauss.mean.numpy(), 0.2)  # it learnt
    assert json.loads((out / "infer.json").read_text())["online"]["start"] == "adapted"


def test_recovery_is_the_first_window_from_which_a_stream_stays_close() -> None:
    good = (np.array([0.0, 0.1]), np.array([1.0, 1.1]))  # AUROC 1
    bad = (np.array([1.0, 1.1]), np.array([0.0, 0.1]))   # AUROC 0
    ref = {i: good for i in range(8)}
    late = {i: bad if i in (0, 1, 4) else good for i in range(8)}  # recovers, dips, recovers
    never = {i: bad for i in range(8)}
    stamps = np.arange(8) * 0.5
    spans = [{"condition": "rain", "first_frame": 0, "last_frame": 7}]
    rec = recovery({"ref": ref, "late": late, "never": never}, spans, stamps, 2, "ref")[0]
    # window 4-5 pools a bad frame with a good one (AUROC 0.5): from window 6-7 on, 3.5 s
    assert rec["late_within_after_s"] == 3.5
    assert rec["never_within_after_s"] is None
    assert rec["ref"] == 1.0 and rec["never"] == 0.0
    assert window_auroc(late, range(2, 4)) == 1.0
    # frames 0-3: two bad, two good (AUROC 0.5); 4-7: one bad, three good (48 of 64 pairs)
    assert auroc_curves({"late": late}, stamps, 4)["late"] == [(1.5, 0.5), (3.5, 0.75)]


def test_bad_inputs_are_one_line_and_leave_nothing(changing_sortie: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]
                                                   ) -> None:
    sortie = tmp_path / "sortie"
    shutil.copytree(changing_sortie, sortie)
    base = ["online", str(sortie), "--from-scratch", "--no-progress", "--out"]
    keep = tmp_path / "theirs"
    keep.mkdir()
    (keep / "keep.txt").write_text("someone else's\n")
    assert "infer output" in _error([*base, str(keep)], capsys)  # not ours to replace
    assert (keep / "keep.txt").read_text() == "someone else's\n"
    assert str(sortie) in _error([*base, str(sortie / "online")], capsys)  # inside the input
    out = tmp_path / "out"
    frame = sorted((sortie / "frames").glob("*_depth.png"))[6]
    frame.write_bytes(frame.read_bytes()[:100])  # truncated mid-walk
    assert frame.name in _error([*base, str(out)], capsys)
    assert not out.exists() and not list(tmp_path.glob(".out*"))
    (sortie / "footholds.csv").write_text("stamp,foot,x,y,z\n0.0,LF,nan,1,2\n")
    assert "footholds.csv" in _error([*base, str(out)], capsys)


def test_the_demo_step_scores_the_walk_three_ways(tmp_path: Path) -> None:
    from anomalynav.apps.demo_online import online_walk

    run = wrap(random_model("gauss"), "gauss", threshold=30.0).save(tmp_path / "gauss")
    result = online_walk(run, tmp_path / "walk", frames=6, seed=0, progress=False)
    assert [s["condition"] for s in result["spans"]] == ["sun", "twilight", "rain"]
    assert [s["frames"] for s in result["spans"]] == [[0, 1], [2, 3], [4, 5]]
    assert set(result["overall"]) == {"frozen", "adapted", "from scratch"}
    assert result["refits"]["adapted"] > 0
    assert cv2.imdecode(np.frombuffer(result["figure"], np.uint8), cv2.IMREAD_COLOR) is not None
