"""Dense scoring: alignment of the score map with the image, borders, invalid depth, fast
paths equal to patch scores, the infer stage and pixel-level metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from frames import MODS, random_model, wrap, write_sortie

from anomalynav.data.modalities import ModalitySet
from anomalynav.data.sortie import Hazard
from anomalynav.errors import InputError
from anomalynav.models.anomaly import AnomalyModel, Architecture
from anomalynav.models.cells import cell_centres, cells_to_pixels, feature_map_size
from anomalynav.models.detector import Detector
from anomalynav.pipeline.infer import (
    PixelEvaluation,
    infer_frames,
    infer_sortie,
)

#: Channel of N_horz in an RGB+G+N stack: 0 on level ground, 1 on a vertical wall.
N_HORZ = ModalitySet.parse(MODS).channel_names.index("n_horz")


def wall_detector() -> Detector:
    """A linear 'wall detector': SVDD-hard whose embedding is the (pooled) mean of N_horz.

    Leaky ReLU slope 1 makes the encoder linear (up to the max-pools); the first embedding
    component is a positively weighted average of the N_horz channel over the 32x32
    receptive field, all others 0, and the centre is 0, so score = y0^2.
    """
    m = AnomalyModel(Architecture(7, "svdd", negative_slope=1.0))
    net = m.encoder.net
    with torch.no_grad():
        for layer in (net[0], net[3], net[6], net[8]):
            layer.weight.zero_()
        net[0].weight[0, N_HORZ] = 1.0 / 25
        net[3].weight[0, 0] = 1.0 / 25
        net[6].weight[0, 0] = 1.0 / 25
        net[8].weight[0, 0] = 1.0
        m.svdd.center.zero_()
    return wrap(m, "svdd-hard", threshold=0.25)


def test_cells_to_pixels_puts_cells_at_their_patch_centres() -> None:
    rng = np.random.default_rng(0)
    for H, W in ((96, 128), (101, 77), (32, 32)):
        h, w = feature_map_size(H, W)
        cells = rng.normal(size=(h, w)).astype(np.float32)
        px = cells_to_pixels(cells, H, W)
        assert px.shape == (H, W) and px.dtype == np.float32
        rows, cols = cell_centres(H, W)
        np.testing.assert_allclose(px[np.ix_(rows, cols)], cells, rtol=1e-6, atol=1e-6)
        # Full 32x32 patch around (u, v) <=> 16 <= v <= H - 16: finite there, NaN outside.
        finite = np.isfinite(px)
        vv, uu = np.nonzero(finite)
        assert vv.min() == 16 and uu.min() == 16
        assert vv.max() <= H - 16 and uu.max() <= W - 16
        assert vv.max() >= H - 16 - 3 and uu.max() >= W - 16 - 3
        assert finite[16:vv.max() + 1, 16:uu.max() + 1].all()
        # Bilinear between centres: midway between two cells is their mean.
        if h > 1:
            np.testing.assert_allclose(px[18, 16], cells[:2, 0].mean(), rtol=1e-5)


@pytest.mark.parametrize("head, method", [("nvp", "nvp-fixed"), ("svdd", "svdd-soft"),
                                          ("ae", "ae")])
def test_dense_map_equals_patch_scores_at_cell_centres(head: str, method: str) -> None:
    model = random_model(head)
    if head == "svdd":
        model.svdd.soft = True
        model.svdd.radius.fill_(0.3)
    det = wrap(model, method)
    rng = np.random.default_rng(1)
    H, W = 53, 69  # odd: the ae path crops to the cells' extent
    stack = rng.uniform(0, 1, (7, H, W)).astype(np.float32)
    dense = det.score_image(stack)
    rows, cols = cell_centres(H, W)
    vs, us = np.meshgrid(rows, cols, indexing="ij")
    patches = np.stack([stack[:, v - 16:v + 16, u - 16:u + 16]
                        for v, u in zip(vs.ravel(), us.ravel(), strict=True)])
    expected = det.score(patches)
    np.testing.assert_allclose(dense[vs.ravel(), us.ravel()], expected, rtol=2e-4,
                               atol=1e-5 * np.abs(expected).max())
    # The fast path equals the model's own (slow) score map for svdd / nvp.
    if head != "ae":
        x = torch.from_numpy(stack[None])
        with torch.inference_mode():
            ref = model.score_map(x)
        torch.testing.assert_close(model.score_cells(x), ref, rtol=2e-4, atol=1e-3)


def test_ae_cells_decoded_in_groups_of_rows_equal_each_patch_alone() -> None:
    """The per-cell decoder cuts the windows of a group of whole rows at a time (one row,
    groups of 4 with a short last one, the whole grid), for each frame of a batch."""
    model = random_model("ae")
    rng = np.random.default_rng(6)
    x = torch.from_numpy(rng.uniform(0, 1, (2, 7, 53, 69)).astype(np.float32))
    with torch.inference_mode():
        y = model.encoder.dense(x)  # 6 x 10 cells
        got = [model.decoder.cell_errors(x, y, block=block) for block in (1, 40, 10_000)]
        patches = torch.stack([x[i, :, 4 * r:4 * r + 32, 4 * c:4 * c + 32] for i in range(2)
                               for r in range(y.shape[2]) for c in range(y.shape[3])])
        expected = model.score(patches).reshape(2, y.shape[2], y.shape[3])
    for errors in got:
        torch.testing.assert_close(errors, expected, rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("head", ["nvp", "svdd", "ae"])
def test_cell_step_scores_every_nth_cell_exactly_and_interpolates_between(head: str) -> None:
    model = random_model(head)
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.uniform(0, 1, (1, 7, 75, 93)).astype(np.float32))
    full = model.score_cells(x)
    coarse = model.score_cells(x, 2)
    assert coarse.shape == full.shape
    torch.testing.assert_close(coarse[:, ::2, ::2], full[:, ::2, ::2], rtol=2e-4, atol=1e-4)
    mid = (full[:, 0, 0] + full[:, 0, 2]) / 2  # cell (0, 1) lies midway between two scored
    torch.testing.assert_close(coarse[:, 0, 1], mid, rtol=2e-4, atol=1e-4)
    h = full.shape[1]
    if h % 2 == 0:  # the last row beyond the last scored one holds it
        torch.testing.assert_close(coarse[:, -1], coarse[:, -2])
    det = wrap(model, {"nvp": "nvp-fixed", "svdd": "svdd-soft", "ae": "ae"}[head])
    stack = x[0].numpy()
    assert det.score_image(stack, cell_step=2).shape == stack.shape[1:]
    with pytest.raises(InputError, match="cell_step"):
        det.score_image(stack, cell_step=0)


def test_wall_edge_lies_at_its_true_column() -> None:
    det = wall_detector()
    H, W = 96, 160
    for edge in (61, 80, 99):  # first wall column
        stack = np.zeros((7, H, W), dtype=np.float32)
        stack[N_HORZ, :, edge:] = 1.0                      # right part: vertical surface
        stack[N_HORZ + 1, :, :edge] = 1.0                  # left part: level ground (n_vert)
        score = det.score_image(stack)
        row = np.sqrt(score[H // 2])                       # = the wall share of the patch
        finite = np.flatnonzero(np.isfinite(row))
        assert row[finite[0]] < 0.01 and row[finite[-1]] > 0.99
        crossing = finite[np.argmax(row[finite] >= 0.5)]
        # Half the patch on the wall <=> the patch centre (u) is the first wall column;
        # max-pooling may widen the bright side by up to 3 px.
        assert abs(int(crossing) - edge) <= 3, (crossing, edge)
        anomalous = np.isfinite(row) & (score[H // 2] > det.threshold_)
        assert abs(int(np.argmax(anomalous)) - edge) <= 3


def test_borders_and_invalid_depth_are_unknown() -> None:
    det = wrap(random_model("nvp"), "nvp-fixed")
    rng = np.random.default_rng(2)
    H, W = 81, 99
    stack = rng.uniform(0, 1, (7, H, W)).astype(np.float32)
    valid = np.ones((H, W), bool)
    valid[30:40, 50:60] = False
    out = det.score_image(stack, valid)
    assert out.shape == (H, W) and out.dtype == np.float32
    assert np.isnan(out[:16]).all() and np.isnan(out[:, :16]).all()
    assert np.isnan(out[H - 15:]).all() and np.isnan(out[:, W - 15:]).all()
    assert np.isnan(out[30:40, 50:60]).all()
    inner = np.ones((H, W), bool)
    inner[:16] = inner[:, :16] = inner[H - 16 - 3:] = inner[:, W - 16 - 3:] = False
    inner &= valid
    assert np.isfinite(out[inner]).all()


def test_score_image_validates_input() -> None:
    det = wrap(random_model("svdd"), "svdd-hard")
    with pytest.raises(InputError, match="7, H, W"):
        det.score_image(np.zeros((3, 64, 64), np.float32))
    with pytest.raises(InputError, match="smaller"):
        det.score_image(np.zeros((7, 20, 64), np.float32))
    bad = np.zeros((7, 64, 64), np.float32)
    bad[0, 5, 5] = np.nan
    with pytest.raises(InputError, match="NaN"):
        det.score_image(bad)
    with pytest.raises(InputError, match="valid mask"):
        det.score_image(np.zeros((7, 64, 64), np.float32), np.ones((64, 63), bool))


def test_pixel_evaluation_per_class() -> None:
    label = np.ones((40, 40), np.uint8)
    hazard = np.zeros((40, 40), np.uint8)
    label[:, 20:] = 2
    hazard[:, 20:30] = Hazard.WALL
    hazard[:, 30:] = Hazard.WATER
    label[:5] = 0
    hazard[:5] = Hazard.NO_RETURN
    scores = np.where(label == 2, 1.0, 0.0).astype(np.float32)
    scores[:, 30:] = 0.0  # water looks traversable: AUROC 0.5 for it
    scores[10:12] = np.nan
    ev = PixelEvaluation(stride=1)
    ev.add(scores, label, hazard)
    r = ev.result()
    assert r["per_class"]["wall/building"]["auroc"] == pytest.approx(1.0)
    assert r["per_class"]["water"]["auroc"] == pytest.approx(0.5)
    assert r["overall"]["n_pos"] == 20 * 33 and r["overall"]["n_neg"] == 20 * 33
    assert r["coverage"]["none"] == pytest.approx(33 / 35)
    assert "no return" not in r["coverage"]
    # At the model's threshold and per depth band (issue 17), counted by hand: the water
    # (10 of the 20 untraversable columns) scores 0 and is accepted; columns from 25 on
    # lie at 4.5 m, where no traversable pixel is.
    depth = np.where(np.arange(40) < 25, 1.5, 4.5)[None, :].repeat(40, 0).astype(np.float32)
    ev = PixelEvaluation(stride=1, threshold=0.5)
    ev.add(scores, label, hazard, depth)
    r = ev.result()
    assert r["overall"]["traversable_rejected"] == 0.0
    assert r["overall"]["untraversable_accepted"] == pytest.approx(0.5)
    assert r["per_class"]["water"]["untraversable_accepted"] == 1.0
    near = r["by_depth"]["1-2 m"]
    assert (near["n_pos"], near["n_neg"], near["auroc"]) == (20 * 33, 5 * 33, 1.0)
    assert near["untraversable_accepted"] == 0.0
    assert r["by_depth"]["4-6 m"] == {"n_pos": 0, "n_neg": 15 * 33}


def test_infer_sortie_writes_maps_and_overlays(tmp_path: Path) -> None:
    from anomalynav.data.sortie import read_sortie

    fitted = wrap(random_model("nvp"), "nvp-fixed")
    tiny_sortie = write_sortie(tmp_path / "sortie")
    out = tmp_path / "infer"
    summary = infer_sortie(fitted, tiny_sortie, out, progress=False)
    sortie = read_sortie(tiny_sortie)
    assert summary["threshold"]["value"] == pytest.approx(fitted.threshold_)
    assert summary["pixel_metrics"]["overall"]["n_neg"] > 0
    assert summary["threshold"]["source"] == "model"
    assert json.loads((out / "infer.json").read_text())["format"] == "anomalynav.infer"
    for i in range(len(sortie)):
        frame = sortie.frame(i)
        scores = np.load(out / "scores" / f"{i:06d}.npy", allow_pickle=False)
        assert scores.dtype == np.float32 and scores.shape == frame.depth.shape
        assert np.isnan(scores[frame.depth == 0]).all()
        assert (out / "overlays" / f"{i:06d}.png").is_file()
        # Identical to the in-memory path.
        _, _, mem = next(infer_frames(fitted, sortie, frames=[i]))
        np.testing.assert_array_equal(mem, scores)
    assert summary["pixel_metrics"]["n_frames"] == len(sortie)
    assert summary["geometry"]["cell_step"] == 1
    # Every 2nd cell: as score_image at that step, recorded, and not the exact map.
    step2 = infer_sortie(fitted, tiny_sortie, out, cell_step=2, overlays=False, progress=False)
    assert step2["geometry"]["cell_step"] == 2
    frame = sortie.frame(0)
    stack, _ = fitted.frame_input(frame.rgb, frame.depth, sortie.K,
                                  frame.T_world_camera[:3, :3])
    got = np.load(out / "scores" / "000000.npy", allow_pickle=False)
    np.testing.assert_array_equal(got, fitted.score_image(stack, frame.depth > 0, cell_step=2))
    exact = fitted.score_image(stack, frame.depth > 0)
    assert np.nanmax(np.abs(got - exact)) > 0
    with pytest.raises(InputError, match="cell_step"):
        infer_sortie(fitted, tiny_sortie, out, cell_step=0, progress=False)
    # A user threshold is recorded; a foreign folder is never replaced.
    assert infer_sortie(fitted, tiny_sortie, out, threshold=3.0,
                        progress=False)["threshold"] == {"value": 3.0, "source": "user"}
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="refusing"):
        infer_sortie(fitted, tiny_sortie, foreign, progress=False)
    assert (foreign / "keep.txt").exists()


def test_infer_evaluate_scores_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    """``infer --evaluate`` scores each frame once; its metrics are ``evaluate_pixels``'."""
    from synthetic import make_patches

    from anomalynav.apps.cli import main
    from anomalynav.pipeline.infer import evaluate_pixels

    train = make_patches(40, "flat", seed=0, modalities="D")
    fitted = Detector("svdd-hard", "D", epochs=1, device="cpu").fit(train, progress=False)
    sortie = write_sortie(tmp_path / "sortie", n_frames=3)
    run = fitted.save(tmp_path / "run")
    expect = evaluate_pixels(run, sortie)
    calls = []
    score_image = Detector.score_image

    def counted(self: Detector, *args: object, **kwargs: object) -> np.ndarray:
        calls.append(1)
        return score_image(self, *args, **kwargs)

    monkeypatch.setattr(Detector, "score_image", counted)
    capsys.readouterr()
    assert main(["infer", str(run), str(sortie), "--out", str(tmp_path / "infer"),
                 "--evaluate", "--no-progress"]) == 0
    assert len(calls) == 3
    printed = capsys.readouterr().out
    assert json.loads(printed[printed.index("{"):]) == json.loads(json.dumps(expect))
    # the rates at the model's threshold and the depth bands, printed for people too
    overall = expect["overall"]
    assert overall["threshold"] == pytest.approx(fitted.threshold_)
    assert (f"traversable rejected {100 * overall['traversable_rejected']:.1f} %, "
            f"untraversable accepted {100 * overall['untraversable_accepted']:.1f} %"
            in printed)
    assert "by centre depth:" in printed and sum(
        b["n_pos"] for b in expect["by_depth"].values()) == overall["n_pos"]
