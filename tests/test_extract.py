"""Foothold labels and patch extraction (``pipeline.footholds``, ``pipeline.extract``).

Two kinds of sorties: a tiny analytic one (ground plane, one box, a depth hole, and two
"footholds" hidden behind the box), where the exact answer is known, and simulated site
sorties for the acceptance checks (>= 95 % of positive centres on traversable pixels, no
positive from an occluded foothold). Every written positive is re-checked independently
from the sortie's files: projection, pixel, occlusion test, patch contents.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from anomalynav import camera
from anomalynav.data.anna import load_anna
from anomalynav.data.depthclean import speckles_filled
from anomalynav.data.modalities import frame_geometry
from anomalynav.data.sortie import (
    LABEL_TRAVERSABLE,
    LABEL_UNTRAVERSABLE,
    Hazard,
    SortieWriter,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.pipeline.extract import (
    ExtractSettings,
    cut_patches,
    extract_sortie,
    read_sample_hazards,
)
from anomalynav.pipeline.footholds import (
    NO_DEPTH,
    OCCLUDED,
    VISIBLE,
    ViewCap,
    ViewRules,
    candidate_views,
    visibility,
)

W, H = 320, 240
K = camera.intrinsics(160.0, 160.0, 159.5, 119.5)
HALF = 16

# --------------------------------------------------------------------------------------------
# An analytic sortie: camera walking along +x over the plane z = 0
# --------------------------------------------------------------------------------------------
BOX = (np.array([3.0, 0.4, 0.0]), np.array([3.4, 2.0, 1.0]))  # min, max corner (m)
HOLE = (2.0, 2.4, -0.5, 0.5)  # x0, x1, y0, y1: ground without depth (a washed-out patch)
HIDDEN = np.array([[4.2, 1.0, 0.0], [4.6, 1.4, 0.0]])  # footholds behind the box


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _render(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact rgb, z-depth, label, hazard of the plane + box scene from pose T."""
    rays = camera.pixel_rays(K, H, W).reshape(-1, 3)  # optical, z = 1
    d = rays @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
        t1, t2 = (BOX[0] - o) / d, (BOX[1] - o) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    t_box = np.where((t_near <= t_far) & (t_far > 0), np.maximum(t_near, 0), np.inf)
    t = np.minimum(t_ground, t_box)
    hit = np.isfinite(t) & (t < 12.0)
    is_box = hit & (t_box <= t_ground)
    p = o + t[:, None] * d
    depth = np.where(hit, t, 0.0)  # ray z = 1 in the optical frame: t is the z-depth
    in_hole = (~is_box & hit & (p[:, 0] >= HOLE[0]) & (p[:, 0] <= HOLE[1])
               & (p[:, 1] >= HOLE[2]) & (p[:, 1] <= HOLE[3]))
    depth[in_hole] = 0.0
    label = np.where(is_box, LABEL_UNTRAVERSABLE, np.where(hit, LABEL_TRAVERSABLE, 0))
    hazard = np.where(is_box, Hazard.RUBBLE, np.where(hit, Hazard.NONE, Hazard.NO_RETURN))
    with np.errstate(invalid="ignore"):
        checker = ((np.floor(p[:, 0] * 4) + np.floor(p[:, 1] * 4)) % 2).astype(float)
    grey = np.where(hit, 90 + 60 * checker + 40 * is_box, 200)
    rgb = np.stack([grey, grey * 0.9, grey * 0.7], axis=1)
    return (np.nan_to_num(rgb).clip(0, 255).astype(np.uint8).reshape(H, W, 3),
            depth.reshape(H, W), label.astype(np.uint8).reshape(H, W),
            hazard.astype(np.uint8).reshape(H, W))


def make_analytic_sortie(root: Path, frames: int = 16) -> Path:
    """Camera 0.6 m above ground, pitched 20 deg down, walking 0.25 m per frame along +x."""
    speed, dt = 0.5, 0.5
    with SortieWriter(root, K=K, width=W, height=H, meta={"source": "test"}) as w:
        for k in range(frames):
            T = np.eye(4)
            T[:3, :3] = _rot_y(np.radians(20.0)) @ camera.R_LINK_OPTICAL
            T[:3, 3] = (speed * dt * k, 0.0, 0.6)
            rgb, depth, label, hazard = _render(T)
            w.add_frame(k * dt, rgb, depth, T, label=label, hazard=hazard)
        xs = np.arange(0.5, 5.0, 0.3)
        feet = np.array([[x, 0.2 * (-1) ** n, 0.0] for n, x in enumerate(xs)])
        xyz = np.concatenate([feet, HIDDEN])
        stamps = np.concatenate([(xyz[:-2, 0] - 0.3) / speed, [5.0, 5.0]])  # seen from x <= 2.5
        w.set_footholds(stamps, ["LF"] * len(xyz), xyz)
    return root


@pytest.fixture(scope="module")
def analytic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_analytic_sortie(tmp_path_factory.mktemp("analytic") / "sortie")


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "patches.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _tree_hash(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def check_positives(sortie_path: Path, out: Path) -> tuple[int, int, int]:
    """Independently re-check every written positive; returns (n, on traversable, occluded).

    From the sortie's own files: re-project the foothold with the frame's pose, check the
    centre pixel, re-run the occlusion test against the stored depth (its speckles
    filled, as extraction fills them), and compare the patch with the frame's crop (rgb,
    depth, gravity-aligned points).
    """
    sortie = read_sortie(sortie_path)
    rows = [r for r in _rows(out) if r["class"] == "pos"]
    pos = load_anna(out, ["pos"], progress=False)
    assert len(pos) == len(rows)
    position = {int(f): k for k, f in enumerate(sortie.indices)}
    n_trav = n_occ = 0
    cache: dict[int, object] = {}
    for j, r in enumerate(rows):
        assert pos.names[j] == r["sample"]
        i = position[int(r["frame"])]
        u, v, f = int(r["u"]), int(r["v"]), int(r["foothold"])
        if i not in cache:
            frame = sortie.frame(i)
            cache[i] = dataclasses.replace(frame, depth=speckles_filled(frame.depth))
        fr = cache[i]
        if r["source"] == "foothold":
            p_cam = camera.transform(camera.invert(sortie.poses[i]), sortie.footholds.xyz[f:f + 1])
            uv, z = camera.project(p_cam, sortie.K)
            assert (u, v) == (int(np.rint(uv[0, 0])), int(np.rint(uv[0, 1])))
            assert sortie.stamps[i] <= sortie.footholds.stamp[f]  # a view before touchdown
            zm = float(fr.depth[v, u])
            if not (zm > 0 and z[0] <= zm + max(0.04, 3 * 0.0038 * z[0] ** 2)):
                n_occ += 1
        if fr.label is not None:
            n_trav += int(fr.label[v, u] == LABEL_TRAVERSABLE)
        assert HALF <= u <= W - HALF and HALF <= v <= H - HALF
        np.testing.assert_array_equal(pos.rgb[j], fr.rgb[v - HALF:v + HALF, u - HALF:u + HALF])
        np.testing.assert_array_equal(pos.depth[j],
                                      fr.depth[v - HALF:v + HALF, u - HALF:u + HALF])
    return len(rows), n_trav, n_occ


# --------------------------------------------------------------------------------------------
# pipeline/footholds.py units
# --------------------------------------------------------------------------------------------

def test_visibility_rule() -> None:
    z = np.array([1.0, 1.0, 1.0, 4.0, 4.0, 2.0, 2.0])
    zm = np.array([1.0, 0.965, 0.95, 3.83, 3.8, 0.0, np.nan])
    st = visibility(z, zm)
    # 4 cm tolerance at 1 m; 3 * 0.0038 * 16 = 0.18 m at 4 m; no depth -> NO_DEPTH
    assert st.tolist() == [VISIBLE, VISIBLE, OCCLUDED, VISIBLE, OCCLUDED, NO_DEPTH, NO_DEPTH]


def test_candidate_views_horizon_and_bounds() -> None:
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = camera.R_LINK_OPTICAL  # looking along +x, level
    poses[:, 0, 3] = np.arange(5) * 1.0  # 1 m per frame
    poses[:, 2, 3] = 0.5
    stamps = np.arange(5.0)
    xyz = np.array([[5.0, 0.0, 0.0], [3.5, 0.0, 0.0], [3.0, 50.0, 0.0]])
    tf = np.array([3.5, 2.5, 0.5])
    v = candidate_views(poses, stamps, K, W, H, xyz, tf, ViewRules(horizon_m=2.0))
    pairs = sorted(zip(v.foothold.tolist(), v.frame.tolist(), strict=True))
    # foothold 0: touchdown at 3.5 s (travel 3.5 m): frames with travel >= 1.5, t <= 3.5
    # foothold 1: at 2.5 s: frames 1, 2; foothold 2: at 0.5 s: frame 0
    assert pairs == [(0, 2), (0, 3), (1, 1), (1, 2), (2, 0)]
    assert v.before.all() and (v.travel >= 0).all() and (v.travel <= 2.0).all()
    inview = {(f, k): bool(iv) for f, k, iv in zip(v.foothold, v.frame, v.in_view, strict=True)}
    assert not inview[(2, 0)]  # far off to the side
    assert inview[(0, 3)] and inview[(0, 2)]
    # after-touchdown views only with after_m > 0, and ranked after the earlier ones
    v2 = candidate_views(poses, stamps, K, W, H, xyz, tf, ViewRules(horizon_m=2.0, after_m=1.5))
    assert (~v2.before).sum() > 0 and (v2.travel[~v2.before] < 0).all()


def test_a_touchdown_after_the_last_frame_has_no_views() -> None:
    """Frames cover 0-4 s; a touchdown at 100 s (a later lap, after the camera stopped) has
    no known travel: interp clamped it to the last frame's and all of the last 3 m's
    frames became its views. One at 4.5 s, within a frame interval, keeps its views."""
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = camera.R_LINK_OPTICAL
    poses[:, 0, 3] = np.arange(5) * 1.0
    poses[:, 2, 3] = 0.5
    xyz = np.array([[5.5, 0.0, 0.0], [5.0, 0.0, 0.0]])
    v = candidate_views(poses, np.arange(5.0), K, W, H, xyz, np.array([100.0, 4.5]),
                        ViewRules(horizon_m=2.0, after_m=1.5))
    assert 0 not in v.foothold.tolist()
    assert sorted(v.frame[v.foothold == 1].tolist()) == [2, 3, 4]  # travel >= 4 - 2 m


def test_view_cap_keeps_lowest_keys() -> None:
    cap = ViewCap(2)
    for key, item in [(0.5, "a"), (0.2, "b"), (0.9, "c"), (0.1, "d")]:
        cap.offer(7, key, item)
    assert cap.kept() == ["d", "b"]
    assert ViewCap(None).offer(1, 0.3, "x") == (True, None)


def test_round_robin_quota() -> None:
    from anomalynav.pipeline.extract import _round_robin_quota

    # rounds over piles (5, 1, 3): 2 full rounds give (2, 1, 2); the 6th item goes to the
    # first pile (in rank order) that still has items
    assert _round_robin_quota(np.array([5, 1, 3]), 6, np.array([0, 1, 2])).tolist() == [3, 1, 2]
    assert _round_robin_quota(np.array([5, 1, 3]), 6, np.array([2, 1, 0])).tolist() == [2, 1, 3]
    assert _round_robin_quota(np.array([5, 1, 3]), 99, np.arange(3)).tolist() == [5, 1, 3]
    assert _round_robin_quota(np.array([4, 4]), 0, np.arange(2)).tolist() == [0, 0]


def test_cut_patches_centre() -> None:
    rgb = np.arange(H * W * 3, dtype=np.int64).reshape(H, W, 3).astype(np.uint8)
    depth = np.arange(H * W, dtype=np.float32).reshape(H, W)
    pts = np.zeros((H, W, 3), np.float32)
    parts = cut_patches(rgb, depth, pts, pts, np.array([16, 303]), np.array([100, 224]))
    assert parts[0].shape == (2, 32, 32, 3) and parts[1].shape == (2, 32, 32)
    assert parts[1][0, 16, 16] == depth[100, 16] and parts[1][1, 16, 16] == depth[224, 303]
    assert parts[1][1, -1, -1] == depth[239, 318]


# --------------------------------------------------------------------------------------------
# extract_sortie on the analytic sortie
# --------------------------------------------------------------------------------------------

def test_extract_analytic(analytic: Path, tmp_path: Path) -> None:
    out = tmp_path / "ext"
    s = extract_sortie(analytic, out, ExtractSettings(negatives="gt", seed=3), progress=False)
    assert json.loads((out / "summary.json").read_text()) == s
    sortie = read_sortie(analytic)
    n, n_trav, n_occ = check_positives(analytic, out)
    assert n > 20 and n_occ == 0 and n_trav == n
    rows = _rows(out)
    hidden = {len(sortie.footholds) - 2, len(sortie.footholds) - 1}
    assert not hidden & {int(r["foothold"]) for r in rows if r["class"] == "pos"}
    assert s["views"]["occluded"] > 0 and s["views"]["no_depth"] > 0
    assert s["counts"]["pos"] == s["counts"]["neg"] == n
    assert s["ground_truth"]["pos_on_traversable"] == 1.0
    assert s["ground_truth"]["neg_on_untraversable"] == 1.0
    labels = {i: sortie.frame(i).label for i in range(len(sortie))}
    for r in rows:
        if r["class"] == "neg":
            i, u, v = int(r["frame"]), int(r["u"]), int(r["v"])
            assert labels[i][v, u] == LABEL_UNTRAVERSABLE
    # at most max_views (3) views per foothold
    per_foothold = np.bincount([int(r["foothold"]) for r in rows if r["class"] == "pos"])
    assert per_foothold.max() <= 3
    # stacks to RGB+G+N; the points are the core's frame_geometry of the frame, its depth
    # speckles filled (as the model's pre-processing fills them)
    pos = load_anna(out, ["pos"], progress=False)
    neg = load_anna(out, ["neg"], progress=False)
    assert pos.x.shape == (n, 7, 32, 32) and neg.x.shape == (n, 7, 32, 32)
    r0 = next(r for r in rows if r["class"] == "pos")
    fr = sortie.frame(int(r0["frame"]))
    geo = frame_geometry(speckles_filled(fr.depth), sortie.K, fr.T_world_camera[:3, :3], 15)
    u, v = int(r0["u"]), int(r0["v"])
    np.testing.assert_array_equal(pos.points[0], geo.points[v - HALF:v + HALF, u - HALF:u + HALF])
    np.testing.assert_array_equal(pos.normals[0],
                                  geo.normals[v - HALF:v + HALF, u - HALF:u + HALF])


def test_extract_limit_deterministic_and_replace(analytic: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    sa = extract_sortie(analytic, a, ExtractSettings(negatives="gt", limit=7, seed=1),
                        progress=False)
    assert sa["counts"]["pos"] == sa["counts"]["neg"] == 7
    extract_sortie(analytic, b, ExtractSettings(negatives="gt", limit=7, seed=1), progress=False)
    assert _tree_hash(a) == _tree_hash(b)
    sc = extract_sortie(analytic, b, ExtractSettings(negatives="gt", limit=7, seed=2),
                        progress=False)  # replaces
    assert sc["counts"]["pos"] == 7 and _tree_hash(a) != _tree_hash(b)
    # positives only: capped by limit, no neg folder
    sp = extract_sortie(analytic, b, ExtractSettings(limit=5), progress=False)
    assert sp["counts"] == {"pos": 5, "neg": 0, "pos_by_source": {"foothold": 5},
                            "neg_by_hazard": {}}
    assert not (b / "neg").exists()
    # refuses to replace a folder that is not an extract output
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not an extract output"):
        extract_sortie(analytic, other, progress=False)
    assert (other / "notes.txt").exists()
    for bad in (analytic, analytic / "pos", analytic.parent):
        with pytest.raises(InputError, match="must not be the sortie"):
            extract_sortie(analytic, bad, progress=False)


def test_extract_label_file(analytic: Path, tmp_path: Path) -> None:
    lab = tmp_path / "labels.json"
    entries: list[object] = [[3, 160, 120, 2], {"frame": 5, "u": 100, "v": 200, "label": 2},
                             [4, 50, 60, 1]]
    lab.write_text(json.dumps(entries))
    s = extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)
    rows = _rows(tmp_path / "o")
    negs = sorted((int(r["frame"]), int(r["u"]), int(r["v"])) for r in rows if r["class"] == "neg")
    assert negs == [(3, 160, 120), (5, 100, 200)]
    assert s["counts"]["pos"] == 2 and s["counts"]["neg"] == 2  # balanced to the negatives
    # with enough negatives every positive is kept, the labelled one too
    rng = np.random.default_rng(0)
    entries += [[int(rng.integers(16)), int(rng.integers(16, W - 15)),
                 int(rng.integers(16, H - 15)), 2] for _ in range(200)]
    lab.write_text(json.dumps(entries))
    s = extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)
    rows = _rows(tmp_path / "o")
    assert s["counts"]["pos_by_source"]["labels"] == 1
    assert [(r["frame"], r["u"], r["v"]) for r in rows if r["source"] == "labels"
            and r["class"] == "pos"] == [("4", "50", "60")]
    assert s["counts"]["pos"] == s["counts"]["neg"] == s["views"]["written"] + 1

    bad = {
        "not valid JSON": "{oops",
        "expected a JSON list": json.dumps({"x": 1}),
        "not in the sortie": json.dumps([[99, 160, 120, 2]]),
        "outside the": json.dumps([[3, 320, 120, 2]]),
        "leaves the image": json.dumps([[3, 5, 120, 2]]),
        "label must be": json.dumps([[3, 160, 120, 0]]),
        "must be integers": json.dumps([[3, 160.5, 120, 2]]),
        "missing": json.dumps([{"frame": 3, "u": 1}]),
        "no untraversable": json.dumps([[3, 160, 120, 1]]),
    }
    for i, (msg, text) in enumerate(bad.items()):
        path = tmp_path / f"bad{i}.json"
        path.write_text(text)
        with pytest.raises(InputError, match=msg) as err:
            extract_sortie(analytic, tmp_path / f"x{i}", ExtractSettings(negatives=str(path)),
                           progress=False)
        assert str(path) in str(err.value)
        assert not (tmp_path / f"x{i}").exists()
    with pytest.raises(InputError, match="not found"):
        extract_sortie(analytic, tmp_path / "y",
                       ExtractSettings(negatives=str(tmp_path / "nope.json")), progress=False)


def test_extract_bad_options(analytic: Path, tmp_path: Path) -> None:
    for kwargs in ({"limit": 0}, {"window": 4}, {"horizon_m": -1.0}, {"seed": -1},
                   {"window": 1_000_001}, {"max_views": 10**30}):
        with pytest.raises(InputError):
            extract_sortie(analytic, tmp_path / "z", ExtractSettings(**kwargs), progress=False)
    with pytest.raises(InputError, match="sortie"):
        extract_sortie(tmp_path / "missing", tmp_path / "z", progress=False)


def test_gt_negatives_need_labels(analytic: Path, tmp_path: Path) -> None:
    copy = tmp_path / "nolabels"
    import shutil

    shutil.copytree(analytic, copy)
    for p in (copy / "frames").glob("*_label.png"):
        p.unlink()
    with pytest.raises(InputError, match="ground-truth label"):
        extract_sortie(copy, tmp_path / "o", ExtractSettings(negatives="gt"), progress=False)
    # positives still work without ground truth (real data)
    s = extract_sortie(copy, tmp_path / "o", progress=False)
    assert s["counts"]["pos"] > 0 and s["ground_truth"] == {}
    assert cv2.imread(str(next((tmp_path / "o" / "pos").glob("*_rgb.png")))).shape == (32, 32, 3)


def test_checker_catches_a_missing_occlusion_test(analytic: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The independent re-check fails if the extractor skips the occlusion test."""
    import anomalynav.pipeline.extract as ex

    monkeypatch.setattr(ex, "visibility",
                        lambda z, zm, rules: np.where(zm > 0, VISIBLE, NO_DEPTH).astype(np.int8))
    extract_sortie(analytic, tmp_path / "o", ExtractSettings(max_views=None), progress=False)
    _n, _trav, n_occ = check_positives(analytic, tmp_path / "o")
    assert n_occ > 0


# --------------------------------------------------------------------------------------------
# Acceptance on simulated site sorties
# --------------------------------------------------------------------------------------------
SIM_CASES = {"sun": {"condition": "sun"}, "rain-drift": {"condition": "rain", "drift": 0.05}}


@pytest.fixture(scope="module", params=list(SIM_CASES))
def sim_sortie(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
               ) -> Path:
    from anomalynav.sim import SimSettings, simulate_sortie

    out = tmp_path_factory.mktemp(f"sim-{request.param}") / "sortie"
    settings = SimSettings(world="site", frames=40, seed=0, resolution=(W, H),
                           **SIM_CASES[request.param])
    return simulate_sortie(out, settings, progress=False)


def test_sim_acceptance(sim_sortie: Path, tmp_path: Path) -> None:
    out = tmp_path / "ext"
    s = extract_sortie(sim_sortie, out, ExtractSettings(negatives="gt", seed=0), progress=False)
    n, n_trav, n_occ = check_positives(sim_sortie, out)
    assert n >= 100
    assert n_trav / n >= 0.95, f"only {n_trav}/{n} positive centres on traversable pixels"
    assert n_occ == 0, f"{n_occ} positives from footholds the depth shows occluded"
    assert s["ground_truth"]["pos_on_traversable"] == pytest.approx(n_trav / n)
    # negatives: on untraversable pixels, balanced, spread over hazard classes and frames
    sortie = read_sortie(sim_sortie)
    negs = [r for r in _rows(out) if r["class"] == "neg"]
    assert len(negs) == n == s["counts"]["neg"]
    frames = {i: sortie.frame(i) for i in {int(r["frame"]) for r in negs}}  # number = position
    gt = {i: (f.label, f.hazard) for i, f in frames.items()}
    for r in negs:
        label, hazard = gt[int(r["frame"])]
        u, v = int(r["u"]), int(r["v"])
        assert label[v, u] == LABEL_UNTRAVERSABLE
        assert int(r["hazard"]) == hazard[v, u] != Hazard.NONE
    # read back in load_anna's order, as the benchmarks pair classes with scores
    row_class = {r["sample"]: int(r["hazard"]) for r in negs}
    names = load_anna(out, ["neg"], modalities="RGB", progress=False).names
    assert read_sample_hazards(out).tolist() == [row_class[nm] for nm in names]
    (tmp_path / "patches.csv").write_text("sample,hazard\nneg/00000,3\n")
    with pytest.raises(InputError, match=r"not an extract's patches\.csv"):
        read_sample_hazards(tmp_path)
    by_class = s["counts"]["neg_by_hazard"]
    assert len(by_class) >= 5 and max(by_class.values()) <= 0.5 * n
    assert len({r["frame"] for r in negs}) >= 0.5 * len(sortie)
    x = load_anna(out, ["pos", "neg"], progress=False).x
    assert x.shape == (2 * n, 7, 32, 32) and np.isfinite(x).all()


def _centre_depths(out: Path, cls: str) -> np.ndarray:
    """Measured centre depths (m) of the written samples of a class, from patches.csv."""
    return np.array([float(r["z_measured"]) for r in _rows(out) if r["class"] == cls])


def test_sim_negatives_are_depth_matched(sim_sortie: Path, tmp_path: Path) -> None:
    """Issue 17: hazards are labelled far more often far away than the footholds are seen;
    by default the negatives' centre depths match the positives' (median within 10 %, the
    same count per depth band), and summary.json records both distributions. Without
    matching the gap is large and extract warns."""
    unmatched = extract_sortie(sim_sortie, tmp_path / "any",
                               ExtractSettings(negatives="gt", depth_bands=0), progress=False)
    pos, neg = (np.median(_centre_depths(tmp_path / "any", c)) for c in ("pos", "neg"))
    assert abs(neg - pos) / pos > 0.3, "the test sortie no longer shows the depth gap"
    assert any("measures distance" in w for w in unmatched["warnings"])
    s = extract_sortie(sim_sortie, tmp_path / "m", ExtractSettings(negatives="gt"),
                       progress=False)
    pos_z, neg_z = (_centre_depths(tmp_path / "m", c) for c in ("pos", "neg"))
    assert len(pos_z) == len(neg_z) == s["counts"]["pos"] >= 50
    assert abs(np.median(neg_z) - np.median(pos_z)) / np.median(pos_z) < 0.10
    depth = s["centre_depth_m"]
    assert depth["matched"] and not any("measures distance" in w for w in s["warnings"])
    assert depth["pos"]["median"] == pytest.approx(np.median(pos_z), abs=1e-4)
    assert depth["neg"]["median"] == pytest.approx(np.median(neg_z), abs=1e-4)
    edges = np.array(depth["bands"]["edges_m"])
    per_band = [np.histogram(np.clip(z, edges[0], edges[-1]), edges)[0] for z in (pos_z, neg_z)]
    np.testing.assert_array_equal(per_band[0], per_band[1])
    assert per_band[0].tolist() == depth["bands"]["written_per_class"]
    assert neg_z.min() >= edges[0] - 1e-4 and neg_z.max() <= edges[-1] + 1e-4


def test_sim_limit_and_seed(sim_sortie: Path, tmp_path: Path) -> None:
    a = extract_sortie(sim_sortie, tmp_path / "a",
                       ExtractSettings(negatives="gt", limit=50, seed=5), progress=False)
    extract_sortie(sim_sortie, tmp_path / "b", ExtractSettings(negatives="gt", limit=50, seed=5),
                   progress=False)
    assert a["counts"]["pos"] == a["counts"]["neg"] == 50
    assert not any("depth matching kept" in w for w in a["warnings"])  # the limit's doing
    assert _tree_hash(tmp_path / "a") == _tree_hash(tmp_path / "b")


# --------------------------------------------------------------------------------------------
# Bad input: empty results, hostile or huge label files
# --------------------------------------------------------------------------------------------

def _copy(analytic: Path, dest: Path) -> Path:
    import shutil

    return Path(shutil.copytree(analytic, dest))


def _zero_depth(root: Path) -> None:
    for p in (root / "frames").glob("*_depth.png"):
        cv2.imwrite(str(p), np.zeros((H, W), np.uint16))


def _footholds(text: str) -> object:
    return lambda root: (root / "footholds.csv").write_text("stamp,foot,x,y,z\n" + text)


@pytest.mark.parametrize(("edit", "needle"), [
    (_footholds(""), "footholds.csv lists no footholds"),
    (_footholds("-9.0,LF,1.0,0.0,0.0\n"), "no frame was taken within 3 m"),
    (_footholds("5.0,LF,2.0,40.0,0.0\n"), "no foothold is in view of any frame"),
    (_zero_depth, r"no foothold is visible in any frame; .* have no valid depth"),
    (_footholds("5.0,LF,2.5,1.2,-0.5\n"),  # under the ground: hidden by it
     r"no foothold is visible in any frame; of the \d+ views in the image, 0 have no valid "
     r"depth at the foothold and \d+ are occluded"),
])
def test_empty_extraction_is_an_error(analytic: Path, tmp_path: Path, edit: object,
                                      needle: str) -> None:
    """Nothing to cut used to give an empty patch set and exit 0; now it says why."""
    root = _copy(analytic, tmp_path / "s")
    edit(root)  # type: ignore[operator]
    for negatives in (None, "gt"):
        with pytest.raises(InputError, match=needle) as err:
            extract_sortie(root, tmp_path / "o", ExtractSettings(negatives=negatives),
                           progress=False)
        assert err.value.path == root and "\n" not in str(err.value)
        assert not (tmp_path / "o").exists()


def test_empty_extraction_exit_code(analytic: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    from anomalynav.apps.cli import main

    root = _copy(analytic, tmp_path / "s")
    _footholds("")(root)  # type: ignore[operator]
    assert main(["extract", str(root), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(root) in err[0] and "no footholds" in err[0]
    assert not (tmp_path / "o").exists()


def test_gt_negatives_need_an_untraversable_pixel(analytic: Path, tmp_path: Path) -> None:
    root = _copy(analytic, tmp_path / "s")
    for p in (root / "frames").glob("*_label.png"):
        cv2.imwrite(str(p), np.ones((H, W), np.uint8))
    with pytest.raises(InputError, match="no frame has a pixel labelled untraversable"):
        extract_sortie(root, tmp_path / "o", ExtractSettings(negatives="gt"), progress=False)
    assert not (tmp_path / "o").exists()


def test_depth_matching_refuses_negatives_only_without_depth(analytic: Path,
                                                             tmp_path: Path) -> None:
    """Untraversable pixels exist, but none at a depth the footholds are seen at (here: only
    the depth hole): a depth-matched extract says so instead of writing an empty test set;
    --depth-bands 0 still extracts."""
    root = _copy(analytic, tmp_path / "s")
    sortie = read_sortie(root)
    for i in range(len(sortie)):
        depth = sortie.depth(i)
        label = np.where(depth > 0, LABEL_TRAVERSABLE, LABEL_UNTRAVERSABLE).astype(np.uint8)
        cv2.imwrite(str(sortie.frame_path(i, "label")), label)
    with pytest.raises(InputError, match="no pixel labelled untraversable lies at the "
                                         r"footholds' depths .*--depth-bands 0"):
        extract_sortie(root, tmp_path / "m", ExtractSettings(negatives="gt"), progress=False)
    assert not (tmp_path / "m").exists()
    s = extract_sortie(root, tmp_path / "any", ExtractSettings(negatives="gt", depth_bands=0),
                       progress=False)
    assert s["counts"]["neg"] > 0 and s["centre_depth_m"]["neg"] == {"n": 0}


def test_gt_label_values_are_checked(analytic: Path, tmp_path: Path) -> None:
    root = _copy(analytic, tmp_path / "s")
    path = root / "frames" / "000004_label.png"
    cv2.imwrite(str(path), np.full((H, W), 3, np.uint8))
    with pytest.raises(InputError, match="label image holds the value 3") as err:
        extract_sortie(root, tmp_path / "o", ExtractSettings(negatives="gt"), progress=False)
    assert err.value.path == path


def test_label_file_duplicates_are_dropped(analytic: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """50 identical entries used to give 50 identical negatives."""
    from anomalynav.apps.cli import main

    lab = tmp_path / "labels.json"
    lab.write_text(json.dumps([[3, 160, 120, 2]] * 50 + [[5, 100, 200, 2], [4, 50, 60, 1],
                                                          {"frame": 4, "u": 50, "v": 60,
                                                           "label": 1}]))
    s = extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)
    negs = [(r["frame"], r["u"], r["v"]) for r in _rows(tmp_path / "o") if r["class"] == "neg"]
    assert sorted(negs) == [("3", "160", "120"), ("5", "100", "200")]
    assert s["label_file"] == {"entries": 3, "duplicates_dropped": 50}
    assert s["negative_candidates"] == 2
    assert main(["extract", str(analytic), "--out", str(tmp_path / "c"), "--negatives",
                 str(lab), "--no-progress"]) == 0
    assert "50 duplicate label entries dropped" in capsys.readouterr().out


def test_label_file_conflicting_labels(analytic: Path, tmp_path: Path) -> None:
    lab = tmp_path / "labels.json"
    lab.write_text(json.dumps([[5, 100, 200, 2], [3, 160, 120, 2], [4, 50, 60, 1],
                               [3, 160, 120, 1]]))
    with pytest.raises(InputError, match=r"entry 3: frame 3 pixel \(u=160, v=120\) is labelled "
                                         r"1 here but 2 in entry 1") as err:
        extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)
    assert err.value.path == lab


@pytest.mark.parametrize(("text", "needle"), [
    ("[[3, 160, 120, " + "9" * 5000 + "]]", "not valid JSON"),  # past the int digit limit
    ("[" * 100_000 + "]" * 100_000, "not valid JSON"),  # nesting past the recursion limit
    ("[[3, 160, 120, " + "9" * 30 + "]]", "must be integers"),  # beyond int64
    ("[[3, 160, true, 2]]", "must be integers"),
    ("[[3, 160, 120, 2], [3, 160, 120]]", "entry 1: expected"),
    ('[[3, 160, 120, 2], {"frame": 3, "u": 1, "v": 2, "label": null}]', "entry 1: frame, u"),
    ("[[3, 160, 120, 2], [3, 160, 1e999, 2]]", "entry 1: frame, u, v and label must be"),
    ("[[3, 160, 120, 2], [3, 160, 120, NaN]]", "not valid JSON"),
])
def test_hostile_label_files(analytic: Path, tmp_path: Path, text: str, needle: str) -> None:
    """These traced back (ValueError, RecursionError, OverflowError) or were let through."""
    lab = tmp_path / "labels.json"
    lab.write_text(text)
    with pytest.raises(InputError, match=needle) as err:
        extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)
    assert err.value.path == lab and "\n" not in str(err.value)
    assert not (tmp_path / "o").exists()


def test_label_file_entry_count_is_bounded(analytic: Path, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import anomalynav.pipeline.labelfile as labelfile

    monkeypatch.setattr(labelfile, "MAX_LABEL_ENTRIES", 10)
    lab = tmp_path / "labels.json"
    lab.write_text(json.dumps([[3, 20 + k, 120, 2] for k in range(11)]))
    with pytest.raises(InputError, match="has 11 entries, more than the 10 accepted"):
        extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab)),
                       progress=False)


def test_limit_applies_before_cutting(analytic: Path, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Only what --limit can keep is cut: memory no longer grows with the label file."""
    import anomalynav.pipeline.extract as ex

    n_cut = []
    real = ex.cut_patches

    def counting(*args: np.ndarray) -> tuple[np.ndarray, ...]:
        n_cut.append(len(args[4]))
        return real(*args)

    monkeypatch.setattr(ex, "cut_patches", counting)
    rng = np.random.default_rng(1)
    entries = {(int(rng.integers(16)), int(rng.integers(16, W - 15)),
                int(rng.integers(16, H - 15))) for _ in range(200)}
    lab = tmp_path / "labels.json"
    lab.write_text(json.dumps([[f, u, v, 1 + k % 2] for k, (f, u, v) in enumerate(entries)]))
    s = extract_sortie(analytic, tmp_path / "o", ExtractSettings(negatives=str(lab), limit=5),
                       progress=False)
    assert s["counts"]["pos"] == s["counts"]["neg"] == 5
    assert sum(n_cut) <= s["views"]["visible"] + 5 + 5
    # the negatives kept are a prefix of the plan: the first of those kept without a limit
    extract_sortie(analytic, tmp_path / "p", ExtractSettings(negatives=str(lab)), progress=False)
    few, all_ = ({(r["frame"], r["u"], r["v"]) for r in _rows(out) if r["class"] == "neg"}
                 for out in (tmp_path / "o", tmp_path / "p"))
    assert len(few) == 5 and few < all_
