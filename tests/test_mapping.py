"""Projection of per-pixel scores into the grid, fusion, unknown cells, the map files and the
nav2 / map_server round trip with the documented YAML semantics."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from frames import random_model, wrap, write_sortie

from anomalynav.camera import intrinsics
from anomalynav.data.artifacts import ModelRecord, load_map
from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.nav2 import OccupancyGrid, read_nav2_map, write_nav2_map
from anomalynav.data.sortie import Hazard, WorldTruth
from anomalynav.errors import InputError
from anomalynav.pipeline.elevation import HeightGrid, height_sums
from anomalynav.pipeline.mapping import (
    FusionGrid,
    FusionParams,
    MapSettings,
    ScoreRamp,
    fuse_observations,
    save_map,
)
from anomalynav.viz.maps import map_figure

K = intrinsics(50.0, 50.0, 31.5, 23.5)
H, W = 48, 64
#: Fusion without the border margin, with every pixel at full confidence and decisive at
#: any range, and single pixels kept (not speckles): each pixel's log-odds count as they
#: are (the projection and clamping tests).
EXACT = {"border_px": 0, "full_confidence_m": 100.0, "full_confidence_cos": 0.0,
         "decisive_range_m": None, "despeckle": False}


def looking_down(x: float, y: float, z: float) -> np.ndarray:
    """T_world_camera of a camera at (x, y, z) looking straight down, image x along world -y.

    Optical z (forward) = world -z; optical x (right) = world -y; optical y (down) = -x.
    """
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [x, y, z]
    return T


def test_projection_puts_cells_where_they_belong() -> None:
    T = looking_down(2.0, 1.0, 3.0)
    depth = np.zeros((H, W), np.float32)
    logit = np.full((H, W), np.nan, np.float32)
    # Three pixels on the ground (z-depth 3 m): world x = 2 - 3 (v - cy)/fy, y = 1 - 3 (u - cx)/fx
    pix = [(10, 5, 3.0), (50, 40, -3.0), (31, 23, 2.0)]  # (u, v, logit)
    for u, v, lg in pix:
        depth[v, u] = 3.0
        logit[v, u] = lg
    # Isolated pixels: no border margin, full confidence (tested separately below).
    params = FusionParams(min_pixels=1, weight=1.0, max_range_m=10, **EXACT)
    tmap = fuse_observations([(depth, logit, T)], K, resolution=0.1, params=params)
    assert tmap.known.sum() == 3
    for u, v, lg in pix:
        x = 2.0 - 3.0 * (v - K[1, 2]) / K[1, 1]
        y = 1.0 - 3.0 * (u - K[0, 2]) / K[0, 0]
        j, i, inside = tmap.grid.cell_of(np.array([[x, y]]))
        assert inside[0] and tmap.count[j[0], i[0]] == 1
        expected = 1 / (1 + np.exp(-np.clip(lg, params.clamp_min, params.clamp_max)))
        assert tmap.prob[j[0], i[0]] == pytest.approx(expected, rel=1e-5)
        # Cell (j, i) covers [origin + i res, origin + (i + 1) res): x, y inside it.
        x0, y0 = tmap.origin + np.array([i[0], j[0]]) * tmap.resolution
        assert x0 <= x < x0 + 0.1 and y0 <= y < y0 + 0.1
    # Edges on multiples of the resolution.
    np.testing.assert_allclose(tmap.origin / 0.1, np.round(tmap.origin / 0.1), atol=1e-9)


def test_unknown_stays_unknown_and_fusion_is_clamped() -> None:
    T = looking_down(0.0, 0.0, 2.0)
    depth = np.full((H, W), 2.0, np.float32)
    depth[:, :10] = 0.0                          # no depth: never projected
    logit = np.full((H, W), 4.0, np.float32)
    logit[:, W // 2:] = -4.0
    logit[:20, 20:30] = np.nan                   # unknown score: never projected
    bounds = (-3.0, -3.0, 3.0, 3.0)
    params = FusionParams(weight=0.5, min_pixels=1, **EXACT)
    one = fuse_observations([(depth, logit, T)], K, resolution=0.1, params=params,
                            bounds=bounds)
    many = fuse_observations([(depth, logit, T)] * 10, K, resolution=0.1, params=params,
                             bounds=bounds)
    assert one.shape == (60, 60) and np.allclose(one.origin, [-3.0, -3.0])
    unseen = ~one.known
    assert unseen.any() and np.isnan(one.prob[unseen]).all() and (one.count[unseen] == 0).all()
    # The footprint of the image: x in 2 (+-23.5/50) = +-0.94 m, y in +-1.26 m.
    assert not one.known[one.grid.cell_of(np.array([[1.5, 0.0]]))[:2]].any()
    assert not one.known[one.grid.cell_of(np.array([[0.0, 1.2]]))[:2]].any()  # u < 10: no depth
    assert not one.known[one.grid.cell_of(np.array([[0.5, 0.25]]))[:2]].any()  # NaN scores
    trav = one.grid.cell_of(np.array([[0.0, 0.6]]))[:2]
    anom = one.grid.cell_of(np.array([[0.0, -0.6]]))[:2]
    assert one.prob[trav] == pytest.approx(1 / (1 + np.exp(-2.0)))      # one update: 0.5 * 4
    assert many.prob[trav] == pytest.approx(1 / (1 + np.exp(-params.clamp_max)))
    assert many.prob[anom] == pytest.approx(1 / (1 + np.exp(-params.clamp_min)))
    assert many.count[trav] == 10
    np.testing.assert_array_equal(many.known, one.known)


def test_ramp_from_threshold_and_heldout_spread() -> None:
    ramp = ScoreRamp(threshold=10.0, scale=2.0)
    p = ramp.prob(np.array([10.0, 0.0, 20.0, np.nan]))
    assert p[0] == pytest.approx(0.5) and p[1] > 0.99 and p[2] < 0.01 and np.isnan(p[3])

    def fake(quantiles: dict[str, float]) -> ModelRecord:
        return ModelRecord("svdd-hard", "D", None, threshold=10.0, score_quantiles=quantiles)

    r = ScoreRamp.from_model(fake({"q50": 4.0, "q95": 10.0}))
    assert r.prob(np.array([4.0]))[0] == pytest.approx(0.95)            # median positive
    with pytest.raises(InputError, match="quantiles"):
        ScoreRamp.from_model(fake({}))
    assert ScoreRamp.from_model(fake({}), scale=1.0).scale == 1.0
    # Older models: spread from a frame's scores below the threshold.
    r = ScoreRamp.from_model(fake({}), fallback_scores=np.array([2.0, 6.0, 50.0, np.nan]))
    assert r.scale == pytest.approx((10.0 - 4.0) / np.log(19.0))


def example_map() -> TraversabilityMap:
    rng = np.random.default_rng(0)
    prob = rng.uniform(0, 1, (30, 40)).astype(np.float32)
    count = rng.integers(0, 4, (30, 40)).astype(np.int32)
    prob[count == 0] = np.nan
    prob[0, 0], count[0, 0] = 0.5, 1          # exactly at the threshold: free
    return TraversabilityMap(prob=prob, count=count,
                             grid=GridGeometry((-1.2, 3.4), 0.1, (30, 40)), meta={"note": "test"})


def test_save_load_and_nav2_round_trip(tmp_path: Path) -> None:
    tmap = example_map()
    out = save_map(tmap, tmp_path / "map")
    back = load_map(out)
    np.testing.assert_array_equal(back.prob, tmap.prob)
    np.testing.assert_array_equal(back.count, tmap.count)
    assert back.resolution == tmap.resolution and np.array_equal(back.origin, tmap.origin)
    assert (out / "map.png").stat().st_size > 1000

    occ = tmap.occupancy()
    nav = read_nav2_map(out / "nav2.yaml")
    assert nav.grid.resolution == 0.1 and (*nav.grid.origin, nav.yaw) == (-1.2, 3.4, 0.0)
    np.testing.assert_array_equal(nav.free, occ == 0)
    np.testing.assert_array_equal(nav.occupied, occ == 100)
    np.testing.assert_array_equal(nav.unknown, ~tmap.known)
    assert nav.free[0, 0]
    raw = read_nav2_map(out / "nav2_cost.yaml")
    np.testing.assert_array_equal(raw.data, tmap.cost_percent())
    # The image's top row is the largest y: grid row 0 (smallest y) is the last image row.
    img = cv2.imread(str(out / "nav2.pgm"), cv2.IMREAD_UNCHANGED)
    assert img.shape == tmap.shape and img.dtype == np.uint8
    expected_last = np.where(occ[0] == 0, 254, np.where(occ[0] == 100, 0, 205))
    np.testing.assert_array_equal(img[-1], expected_last)
    assert set(np.unique(img).tolist()) <= {0, 205, 254}
    # Replacing an earlier map folder is fine; a foreign folder is refused.
    save_map(tmap, out)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("keep")
    with pytest.raises(InputError, match="refusing"):
        save_map(tmap, tmp_path / "other")


def write_yaml(path: Path, image: str, **keys: object) -> Path:
    doc = {"image": image, "resolution": 0.05, "origin": "[0.0, 0.0, 0.0]", "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196, **keys}
    path.write_text("".join(f"{k}: {v}\n" for k, v in doc.items()))
    return path


def test_nav2_semantics(tmp_path: Path) -> None:
    img = np.array([[254, 205, 0], [60, 128, 250]], np.uint8)
    cv2.imwrite(str(tmp_path / "m.pgm"), img)
    # trinary, free_thresh 0.196: 205 (occ 0.196078) is unknown.
    g = read_nav2_map(write_yaml(tmp_path / "a.yaml", "m.pgm"))
    top = g.data[::-1]                                    # back to image order
    np.testing.assert_array_equal(top, [[0, -1, 100], [100, -1, 0]])
    # nav2's default free_thresh 0.25 would make unknown grey free (FACTS.md §6).
    g = read_nav2_map(write_yaml(tmp_path / "b.yaml", "m.pgm", free_thresh=0.25))
    assert g.data[::-1][0, 1] == 0
    # negate: white is occupied.
    g = read_nav2_map(write_yaml(tmp_path / "c.yaml", "m.pgm", negate=1))
    np.testing.assert_array_equal(g.data[::-1][0], [100, 100, 0])  # 205: occ 0.80
    # raw: pixel value 0..100 as is, anything else unknown; negate ignored.
    g = read_nav2_map(write_yaml(tmp_path / "d.yaml", "m.pgm", mode="raw", negate=1))
    np.testing.assert_array_equal(g.data[::-1], [[-1, -1, 0], [60, -1, -1]])
    # scale: linear between the thresholds; transparent pixels unknown.
    rgba = np.zeros((1, 3, 4), np.uint8)
    rgba[..., :3] = [[[128] * 3, [128] * 3, [10] * 3]]
    rgba[..., 3] = [[255, 0, 255]]
    cv2.imwrite(str(tmp_path / "s.png"), rgba)
    g = read_nav2_map(write_yaml(tmp_path / "e.yaml", "s.png", mode="scale"))
    occ = 1 - 128 / 255
    assert g.data[0, 0] == round((occ - 0.196) / (0.65 - 0.196) * 100)
    assert g.data[0, 1] == -1 and g.data[0, 2] == 100
    with pytest.raises(InputError, match="free_thresh"):
        read_nav2_map(write_yaml(tmp_path / "f.yaml", "m.pgm", free_thresh="null"))
    with pytest.raises(InputError, match="unreadable"):
        read_nav2_map(write_yaml(tmp_path / "g.yaml", "missing.pgm"))


def test_write_nav2_refuses_values_it_cannot_store(tmp_path: Path) -> None:
    grid = OccupancyGrid(np.array([[0, 50]], np.int8), GridGeometry((0.0, 0.0), 0.1, (1, 2)))
    with pytest.raises(ValueError, match="trinary"):
        write_nav2_map(tmp_path / "a.yaml", grid)
    write_nav2_map(tmp_path / "b.yaml", grid, mode="raw")
    np.testing.assert_array_equal(read_nav2_map(tmp_path / "b.yaml").data, grid.data)


def test_map_figure_is_a_png() -> None:
    png = map_figure(example_map())
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    arr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert arr is not None and arr.shape[0] > 100


def test_build_map_from_a_sortie(tmp_path: Path) -> None:

    from anomalynav.pipeline.infer import score_maps
    from anomalynav.pipeline.mapping import build_map

    det = wrap(random_model("svdd"), "svdd-hard", threshold=1e9)
    sortie = write_sortie(tmp_path / "s", n_frames=2)
    frames_only = MapSettings(resolution=0.2, experience=None)  # what the camera saw
    tmap = build_map(score_maps(det, sortie), frames_only)
    assert tmap.known.any() and (~tmap.known).any()
    assert np.nanmin(tmap.prob) > 0.5       # everything below the (huge) threshold
    assert tmap.count.max() == 2            # the two frames overlap
    assert tmap.meta["ramp"]["threshold"] == 1e9
    # Everything projected lies on the ground in front of the cameras (x > 0).
    assert tmap.grid.extent[0] >= 0.0 - 0.2
    assert tmap.meta["fusion"]["max_range_m"] == FusionParams().max_range_m
    # The default range is the one the model was trained at, when it records it.
    det.train_summary_ = {"centre_depth_m": {"q99": 1.5}}
    near = build_map(score_maps(det, sortie), frames_only)
    assert near.meta["fusion"]["max_range_m"] == 1.5
    assert near.known.sum() < tmap.known.sum()
    # Camera at x = 0.5 (second frame), 0.6 m up: ground within 1.5 m of depth ends
    # before x = 0.5 + 1.5 / cos(25 deg) + a cell.
    assert near.grid.extent[1] <= 0.5 + 1.5 / np.cos(np.radians(25)) + 0.4


def test_the_robots_own_walk_is_known_traversable(tmp_path: Path) -> None:
    """Footholds and the ground under the camera's path are traversable whatever the frames
    say, and the robot's start pose lies in the map (the camera never sees below itself)."""
    from anomalynav.pipeline.experience import Experience
    from anomalynav.pipeline.infer import score_maps
    from anomalynav.pipeline.mapping import build_map

    det = wrap(random_model("svdd"), "svdd-hard", threshold=-1e9)   # every pixel anomalous
    feet = np.array([[0.35, 0.45, 0.0], [2.05, -0.45, 0.0]])
    sortie = write_sortie(tmp_path / "s", n_frames=3, footholds=feet)
    seen = build_map(score_maps(det, sortie), MapSettings(experience=None))
    assert np.nanmax(seen.prob) < 0.5
    assert not seen.grid.cell_of(np.array([[0.0, 0.0]]))[2][0]       # start: outside
    tmap = build_map(score_maps(det, sortie), MapSettings())
    walked = np.array([[0.0, 0.0], [0.5, 0.0], [0.75, 0.15], [1.0, -0.2],   # body
                       [0.35, 0.45], [0.45, 0.45], [0.35, 0.55],            # foot 1
                       [2.05, -0.45], [2.15, -0.45]])                       # foot 2
    j, i, inside = tmap.grid.cell_of(walked)
    assert inside.all()
    clamp = 1.0 / (1.0 + np.exp(-FusionParams().clamp_max))
    np.testing.assert_allclose(tmap.prob[j, i], clamp, rtol=1e-6)
    assert (tmap.count[j, i] >= 1).all()
    # Beyond the discs the frames' verdict stands: 0.6 m to the side, 0.3 m past a foot.
    j, i, inside = tmap.grid.cell_of(np.array([[2.0, 0.6], [2.35, -0.45]]))
    assert inside.all() and (tmap.prob[j, i] < 0.5).all()
    assert tmap.meta["start_xy"] == [0.0, 0.0]
    assert tmap.meta["experience"]["footholds"] == 2
    # Wider discs cover more; the rule's radii are validated once.
    wide = build_map(score_maps(det, sortie), MapSettings(experience=Experience(0.3, 0.5)))
    assert (wide.prob > 0.5).sum() > (tmap.prob > 0.5).sum()
    with pytest.raises(InputError, match="body_radius_m must be between 0 and 2 m"):
        Experience(body_radius_m=-1.0)


def test_plan_starts_at_the_robots_first_pose_by_default(tmp_path: Path) -> None:
    from anomalynav.apps.cli import main

    det = wrap(random_model("svdd"), "svdd-hard", threshold=1e9)    # everything traversable
    sortie = write_sortie(tmp_path / "s", n_frames=3)
    det.save(tmp_path / "run")
    assert main(["map", str(tmp_path / "run"), str(sortie), "--out", str(tmp_path / "map"),
                 "--no-progress"]) == 0
    assert main(["plan", str(tmp_path / "map"), "--goal", "1.5,0", "--out",
                 str(tmp_path / "plan")]) == 0
    path = np.loadtxt(tmp_path / "plan" / "path.csv", delimiter=",", skiprows=1, ndmin=2)
    assert np.hypot(*(path[0, :2] - [0.0, 0.0])) < 0.1
    assert np.hypot(*(path[-1, :2] - [1.5, 0.0])) < 0.1


def test_fit_records_what_the_map_needs(tmp_path: Path) -> None:
    """Detector.fit records held-out score quantiles (the ramp) and the training patches'
    centre depths (the map's default range); both survive save / load."""
    from synthetic import make_patches

    from anomalynav.models.detector import Detector
    from anomalynav.pipeline.infer import model_record

    train = make_patches(60, "flat", seed=0, modalities="D")
    det = Detector("svdd-hard", "D", epochs=1, device="cpu").fit(train, progress=False)
    q = det.threshold_info_["score_quantiles"]
    assert q["q95"] == pytest.approx(det.threshold_) and q["q50"] <= q["q95"]
    z = det.train_summary_["centre_depth_m"]
    assert 0 < z["q01"] <= z["q50"] <= z["q99"] <= float(train.depth.max())
    back = Detector.load(det.save(tmp_path / "m"))
    assert back.threshold_info_["score_quantiles"] == q
    assert back.train_summary_["centre_depth_m"] == z
    ramp = ScoreRamp.from_model(model_record(back))
    assert ramp.scale == pytest.approx((q["q95"] - q["q50"]) / np.log(19.0))


def _set_json(key: str, value: object, *, raw: str | None = None) -> object:
    """Mutator of map.json: ``key`` set to ``value`` (or to the literal JSON text ``raw``)."""
    def mutate(out: Path) -> None:
        import json

        info = json.loads((out / "map.json").read_text())
        info[key] = "@raw@" if raw is not None else value
        (out / "map.json").write_text(json.dumps(info).replace('"@raw@"', raw or ""))
    return mutate


def _set_array(name: str, value: np.ndarray | None = None, *, index: tuple = (3, 4),
               cell: float = 7.0) -> object:
    """Mutator of ``name``.npy: replaced by ``value``, or its cell ``index`` set to ``cell``."""
    def mutate(out: Path) -> None:
        arr = np.load(out / f"{name}.npy") if value is None else value
        if value is None:
            arr[index] = cell
        np.save(out / f"{name}.npy", arr)
    return mutate


def _write(name: str, data: bytes | None) -> object:
    """Mutator of a map file: deleted (None), cut short (b"half") or given ``data``."""
    def mutate(out: Path) -> None:
        target = out / name
        if data is None:
            target.unlink()
        else:
            target.write_bytes(data if data != b"half" else target.read_bytes()[:200])
    return mutate


DAMAGED = [
    (_set_array("prob"), "prob.npy", r"in \[0, 1\] or NaN \(unknown\), found 7.0"),
    (_set_array("prob", cell=-np.inf), "prob.npy", "found -inf"),
    (_set_array("count", cell=-1), "count.npy", "counts must be >= 0"),
    (_set_array("count", np.zeros((30, 40), np.float32)), "count.npy", "expected int32"),
    (_set_array("prob", np.zeros((40, 30), np.float32)), "prob.npy", r"\(30, 40\), found"),
    (_write("prob.npy", b"half"), "prob.npy", "truncated"),
    (_write("prob.npy", b""), "prob.npy", "truncated"),
    (_write("count.npy", None), "count.npy", "missing"),
    (_write("map.json", b'{"format": "anomalynav.map", '), "map.json", "not valid JSON"),
    (_write("map.json", b"[1, 2]"), "map.json", "JSON object"),
    (_write("map.json", b'{"resolution": NaN}'), "map.json", "not valid JSON"),
    (_set_json("format", "anomalynav.infer"), "map.json", "not a map description"),
    (_set_json("version", 2), "map.json", "version 2"),
    (_set_json("resolution", 0), "map.json", "resolution must be > 0"),
    (_set_json("resolution", "0.1"), "map.json", "resolution must be a finite number"),
    (_set_json("resolution", True), "map.json", "resolution must be a finite number"),
    (_set_json("resolution", None, raw="1e400"), "map.json", "resolution must be a finite number"),
    (_set_json("resolution", 10**400), "map.json", "resolution must be a finite number"),
    (_set_json("origin", [10**400, 0]), "map.json", "origin must be a finite number"),
    (_set_json("origin", [0.0]), "map.json", r"origin must be \[x, y\]"),
    (_set_json("origin", [0.0, None]), "map.json", "origin must be a finite number"),
    (_set_json("shape", [30]), "map.json", "shape must be"),
    (_set_json("shape", [30.0, 40]), "map.json", "shape must be"),
    (_set_json("shape", [100000, 100000]), "map.json", "more than 25,000,000 cells"),
    (_set_json("frame_id", 5), "map.json", "frame_id must be"),
    (_set_json("meta", [1]), "map.json", "meta must be a JSON object"),
]


@pytest.mark.parametrize("mutate, name, message", DAMAGED)
def test_load_map_refuses_damaged_files(tmp_path: Path, mutate: object, name: str,
                                        message: str) -> None:
    """Every damaged or inconsistent map file is refused at load, naming it (a map with
    P = 7 used to load, and the planner then said "no path")."""
    out = save_map(example_map(), tmp_path / "map")
    mutate(out)  # type: ignore[operator]
    with pytest.raises(InputError, match=message) as err:
        load_map(out)
    assert err.value.path == out / name


def test_plan_command_on_a_map_with_p_7(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    from anomalynav.apps.cli import main

    out = save_map(example_map(), tmp_path / "map")
    _set_array("prob")(out)  # type: ignore[operator]
    assert main(["plan", str(out), "--start", "0,4", "--goal", "1,5", "--out",
                 str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert err == f"anomalynav: error: {out / 'prob.npy'}: P(traversable) must be in [0, 1] " \
                  "or NaN (unknown), found 7.0\n"
    assert not (tmp_path / "p").exists()


def test_load_map_names_folders_that_are_not_maps(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="map folder does not exist"):
        load_map(tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        load_map(tmp_path / "file")
    infer = tmp_path / "infer"
    infer.mkdir()
    (infer / "infer.json").write_text('{"format": "anomalynav.infer"}')
    with pytest.raises(InputError, match=r"no map.json\) \(this is an infer output\)") as err:
        load_map(infer)
    assert err.value.path == infer


@pytest.mark.filterwarnings("error")
def test_fusion_refuses_gigantic_grids_and_bad_poses(tmp_path: Path) -> None:
    """A resolution of 1e-9 m (or 1e-320) would need ~1e19 cells: refused before any
    allocation, naming the input, without a warning; as are NaN poses and huge bounds."""
    depth = np.full((H, W), 2.0, np.float32)
    logit = np.full((H, W), 1.0, np.float32)
    frame = (depth, logit, looking_down(0.0, 0.0, 2.0))
    src = tmp_path / "sortie"
    for res in (1e-9, 1e-300, 1e-320):
        with pytest.raises(InputError, match="cells, more than the 25,000,000") as err:
            fuse_observations([frame], K, resolution=res, source=src)
        assert err.value.path == src
    for res in (float("inf"), float("nan"), 0.0, -0.1):
        with pytest.raises(InputError, match="resolution must be a positive number"):
            fuse_observations([frame], K, resolution=res, source=src)
    for bounds in ((-1e6, -1e6, 1e6, 1e6), (0.0, 0.0, 1e300, 1.0)):
        with pytest.raises(InputError, match="cells, more than"):
            fuse_observations([frame], K, bounds=bounds, source=src)
    bad_pose = looking_down(0.0, 0.0, 2.0)
    bad_pose[0, 3] = np.nan
    with pytest.raises(InputError, match="non-finite world points") as err:
        fuse_observations([frame, (depth, logit, bad_pose)], K, source=src)
    assert err.value.path == src
    with pytest.raises(InputError, match="no pixel could be projected") as err:
        fuse_observations([], K, source=src)
    assert err.value.path == src


@pytest.fixture(scope="module")
def depth_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small fitted D model saved as a run folder."""
    from synthetic import make_patches

    from anomalynav.models.detector import Detector

    train = make_patches(40, "flat", seed=0, modalities="D")
    det = Detector("svdd-hard", "D", epochs=1, device="cpu").fit(train, progress=False)
    return det.save(tmp_path_factory.mktemp("runs") / "d")


def test_build_map_names_the_sortie(tmp_path: Path, depth_run: Path) -> None:
    """ "no pixel could be projected" and a bad --every name the sortie folder."""

    from anomalynav.pipeline.infer import score_maps
    from anomalynav.pipeline.mapping import build_map

    sortie = write_sortie(tmp_path / "s", n_frames=2)
    near = FusionParams(min_range_m=0.0, max_range_m=0.05)   # the ground is farther
    with pytest.raises(InputError, match="no pixel could be projected") as err:
        build_map(score_maps(depth_run, sortie), MapSettings(params=near))
    assert err.value.path == sortie
    with pytest.raises(InputError, match="every") as err:
        build_map(score_maps(depth_run, sortie, every=0))
    assert err.value.path == sortie


@pytest.mark.parametrize("extra, expect, message", [
    (["--resolution", "1e-9"], "sortie", "cells, more than"),
    (["--resolution", "nan"], "sortie", "resolution must be"),
    (["--resolution", "inf"], "sortie", "resolution must be"),
    (["--resolution", "0"], "sortie", "resolution must be"),
    (["--every", "0"], "sortie", "every must be a positive integer"),
    (["--every", "-3"], "sortie", "every must be a positive integer"),
    (["--out", "{sortie}"], "sortie", "must not be the sortie"),
    (["--out", "{sortie}/map"], "sortie/map", "must not be the sortie, inside it"),
    (["--out", "{run}"], "run", "must not be the model or hold it"),
])
def test_map_command_refuses_bad_options(tmp_path: Path, depth_run: Path,
                                         capsys: pytest.CaptureFixture[str],
                                         extra: list[str], expect: str, message: str) -> None:
    import shutil

    from anomalynav.apps.cli import main

    sortie = write_sortie(tmp_path / "sortie", n_frames=2)
    run = shutil.copytree(depth_run, tmp_path / "run")
    names = {"sortie": sortie, "run": run}
    extra = [v.format(**names) for v in extra]
    argv = ["map", str(run), str(sortie), "--out", str(tmp_path / "map"), *extra,
            "--no-progress"]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"{tmp_path / expect}: " in err and message in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_export_refuses_bad_maps_and_places(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:

    from anomalynav.apps.cli import main
    from anomalynav.ros.export import export_folders

    sortie = write_sortie(tmp_path / "sortie", n_frames=2)
    tmap = example_map()
    tmap.meta["sortie"] = str(sortie)
    out = save_map(tmap, tmp_path / "map")
    for to, what in ((out / "x.mcap", "map folder"), (sortie / "x.mcap", "sortie"),
                     (out, "map folder"), (tmp_path, "map folder")):
        with pytest.raises(InputError, match=f"must not be the {what}, inside it or hold") \
                as err:
            export_folders([out], to, progress=False)
        assert err.value.path == to and not (out / "x.mcap").exists()
    _set_json("meta", {"sortie": 3})(out)  # type: ignore[operator]
    with pytest.raises(InputError, match="recorded sortie must be a folder name") as err:
        export_folders([out], tmp_path / "x.mcap", progress=False)
    assert err.value.path == out / "map.json"
    _set_array("prob")(out)  # type: ignore[operator]
    with pytest.raises(InputError, match=r"found 7\.0") as err:
        export_folders([out], tmp_path / "x.mcap", progress=False)
    assert err.value.path == out / "prob.npy"
    assert main(["export", str(out), "--to", str(tmp_path / "x.bag"), "--format", "zip"]) == 2
    assert capsys.readouterr().err.startswith(f"anomalynav: error: {tmp_path / 'x.bag'}: ")


def test_map_from_an_infer_folder_runs_no_network(tmp_path: Path, depth_run: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Acceptance (issue 12): ``map`` on an infer folder fuses the stored score maps without
    the model (its folder deleted, scoring made to raise) and gives the map that scoring on
    the fly gives; the CLI's ``map INFER`` and ``map RUN SORTIE`` write identical arrays."""
    import shutil

    from anomalynav.apps.cli import main
    from anomalynav.models.detector import Detector
    from anomalynav.pipeline.infer import infer_sortie, score_maps
    from anomalynav.pipeline.mapping import build_map

    sortie = write_sortie(tmp_path / "sortie", n_frames=3)
    run = shutil.copytree(depth_run, tmp_path / "run")
    settings = MapSettings(resolution=0.2, every=2)
    direct = build_map(score_maps(run, sortie), settings)
    infer_sortie(run, sortie, tmp_path / "infer", progress=False)
    assert main(["map", str(run), str(sortie), "--out", str(tmp_path / "map_direct"),
                 "--resolution", "0.2", "--every", "2", "--no-progress"]) == 0
    shutil.rmtree(run)

    def no_network(*args: object, **kwargs: object) -> None:
        raise AssertionError("the network ran")

    monkeypatch.setattr(Detector, "score_image", no_network)
    monkeypatch.setattr(Detector, "load", no_network)
    fused = build_map(tmp_path / "infer", settings)
    np.testing.assert_array_equal(fused.prob, direct.prob)
    np.testing.assert_array_equal(fused.count, direct.count)
    assert fused.grid == direct.grid and fused.meta == direct.meta
    assert fused.meta["n_frames_fused"] == 2                       # positions 0 and 2
    assert main(["map", str(tmp_path / "infer"), "--out", str(tmp_path / "map"),
                 "--resolution", "0.2", "--every", "2", "--no-progress"]) == 0
    for name in ("prob.npy", "count.npy", "nav2.pgm", "nav2_cost.pgm"):
        assert (tmp_path / "map" / name).read_bytes() == \
            (tmp_path / "map_direct" / name).read_bytes(), name


# --------------------------------------------------------------------------------------------
# Confidence, border margin, decision levels, truth comparison (issue 13)
# --------------------------------------------------------------------------------------------

def ground_frame(T: np.ndarray, logit: float, shape: tuple[int, int] = (H, W)
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Z-depth of level ground (z = 0) seen from pose ``T`` (0 above the horizon), and a
    constant log-odds image (NaN where there is no depth)."""
    from anomalynav.camera import pixel_rays

    rays = pixel_rays(K, *shape) @ T[:3, :3].T
    with np.errstate(divide="ignore"):
        depth = np.where(rays[..., 2] < -1e-6, -T[2, 3] / rays[..., 2], 0.0)
    lg = np.where(depth > 0, logit, np.nan).astype(np.float32)
    return depth.astype(np.float32), lg


def pitched(x: float, z: float, pitch_deg: float) -> np.ndarray:
    """T_world_camera of a camera at (x, 0, z) looking along +x, pitched down by pitch_deg."""
    from anomalynav.camera import R_LINK_OPTICAL

    a = np.radians(pitch_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0],
                          [-np.sin(a), 0, np.cos(a)]]) @ R_LINK_OPTICAL
    T[:3, 3] = [x, 0.0, z]
    return T


def fused_L(frame: tuple[np.ndarray, np.ndarray, np.ndarray], xy: tuple[float, float],
            params: FusionParams) -> float:
    """Log-odds of the cell holding ``xy`` after fusing one (depth, logit, T) frame."""
    grid = GridGeometry((-5.0, -5.0), 0.1, (100, 100))
    fusion = FusionGrid(grid, K, params)
    fusion.add_frame(*frame)
    j, i, inside = grid.cell_of(np.array([xy]))
    assert inside[0] and fusion.count[j[0], i[0]] == 1
    return float(fusion.L[j[0], i[0]])


def test_beyond_the_decisive_range_a_pixel_vouches_for_ground_but_never_condemns() -> None:
    """``decisive_range_m``: an anomalous reading from 3 m adds no evidence when the
    decisive range is 2 m (a far false anomaly cannot make a cell lethal before the robot
    looks closer); a traversable one from 3 m still counts, and so does anything nearer."""
    params = FusionParams(max_range_m=10.0, border_px=0, min_pixels=1, decisive_range_m=2.0)
    plain = replace(params, decisive_range_m=None)
    far, near = looking_down(0.0, 0.0, 3.0), looking_down(0.0, 0.0, 1.5)
    assert fused_L((*ground_frame(far, -4.0), far), (0.0, 0.0), params) == 0.0
    assert fused_L((*ground_frame(far, -4.0), far), (0.0, 0.0), plain) < -0.8
    assert fused_L((*ground_frame(far, 4.0), far), (0.0, 0.0), params) == pytest.approx(
        fused_L((*ground_frame(far, 4.0), far), (0.0, 0.0), plain))
    condemned = fused_L((*ground_frame(near, -4.0), near), (0.0, 0.0), params)
    assert condemned < -1.5
    assert condemned == pytest.approx(fused_L((*ground_frame(near, -4.0), near), (0.0, 0.0),
                                              plain))
    with pytest.raises(InputError, match="decisive_range_m"):
        FusionParams(decisive_range_m=0.0)


def test_far_and_grazing_pixels_move_a_cell_less() -> None:
    """The same anomalous score seen from 3 m instead of 1 m, or at a grazing angle
    instead of head on, moves the cell less: confidence min(1, 1.25 m / depth) x
    min(1, cos(incidence) / 0.25) (with every range decisive, so the 3 m reading counts)."""
    from anomalynav.pipeline.mapping import pixel_confidence

    params = FusionParams(max_range_m=10.0, border_px=0, min_pixels=1, decisive_range_m=None)
    near = fused_L((*ground_frame(looking_down(0.0, 0.0, 1.0), -4.0),
                    looking_down(0.0, 0.0, 1.0)), (0.0, 0.0), params)
    far = fused_L((*ground_frame(looking_down(0.0, 0.0, 3.0), -4.0),
                   looking_down(0.0, 0.0, 3.0)), (0.0, 0.0), params)
    assert near == pytest.approx(-2.0, abs=1e-6)                 # 0.5 x -4, full confidence
    assert far == pytest.approx(-2.0 * 1.25 / 3.0, rel=0.02)     # straight down: cos = 1
    # Grazing: 0.2 m up, the optical axis meets the ground 1.2 m ahead (cos = 0.16).
    T = pitched(0.0, 0.2, np.degrees(np.arctan2(0.2, 1.2)))
    graze = fused_L((*ground_frame(T, -4.0), T), (1.25, 0.0), params)
    head_on = fused_L((*ground_frame(looking_down(1.25, 0.0, 1.2), -4.0),
                       looking_down(1.25, 0.0, 1.2)), (1.25, 0.0), params)
    assert head_on == pytest.approx(-2.0, abs=1e-6)               # 1.2 m: within 1.25 m
    assert graze == pytest.approx(-2.0 * 0.2 / np.hypot(0.2, 1.25) / 0.25, rel=0.1)
    # The rule itself, pixel by pixel: monotone in range and in incidence, never zero.
    c = pixel_confidence(np.array([1.0, 1.25, 2.5, 5.0, 2.0, 2.0, 2.0]),
                         np.array([1.0, 1.0, 1.0, 1.0, 0.25, 0.125, -1.0]), params)
    np.testing.assert_allclose(c[:6], [1.0, 1.0, 0.5, 0.25, 0.625, 0.3125])
    assert 0 < c[6] <= 1e-3
    # Positive evidence is weighed the same way: a far traversable reading counts less.
    far_up = fused_L((*ground_frame(looking_down(0.0, 0.0, 3.0), 4.0),
                      looking_down(0.0, 0.0, 3.0)), (0.0, 0.0), params)
    assert far_up == pytest.approx(-far, rel=1e-6)


def test_border_pixels_are_not_projected() -> None:
    """Pixels within border_px of the finite-score region's edge (image border, NaN holes
    larger than hole_px) never reach the map: an anomalous rim around them leaves every
    cell traversable. Around a small hole the pixels count."""
    from anomalynav.pipeline.mapping import usable_pixels

    lg = np.ones((20, 30), np.float32)
    lg[10, 15] = np.nan
    ok = usable_pixels(lg, 2)
    expect = np.zeros((20, 30), bool)
    expect[2:-2, 2:-2] = True
    expect[8:13, 13:18] = False                       # chessboard distance <= 2 of the hole
    np.testing.assert_array_equal(ok, expect)
    np.testing.assert_array_equal(usable_pixels(lg, 0), np.isfinite(lg))
    expect[8:13, 13:18] = True
    expect[10, 15] = False                            # a hole of 1 px <= hole_px: no edge
    np.testing.assert_array_equal(usable_pixels(lg, 2, hole_px=1), expect)
    lg[0, 3] = np.nan                                 # touching the image border: an edge
    assert not usable_pixels(lg, 2, hole_px=1)[2, 3]

    T = looking_down(0.0, 0.0, 1.0)
    depth, logit = ground_frame(T, 4.0)
    logit[10:26, 20:36] = np.nan                      # a hole of 256 px in the scores
    logit[32:35, 50:53] = np.nan                      # and one of 9 px
    rim = ~usable_pixels(logit, 3, hole_px=200) & np.isfinite(logit)
    logit[rim] = -4.0                                 # edge artefacts: anomalous
    params = dict(max_range_m=10.0, min_pixels=1)
    kept = fuse_observations([(depth, logit, T)], K, params=FusionParams(border_px=3, **params))
    strict = fuse_observations([(depth, logit, T)], K,
                               params=FusionParams(border_px=3, hole_px=0, **params))
    raw = fuse_observations([(depth, logit, T)], K, params=FusionParams(border_px=0, **params))
    assert np.nanmin(kept.prob) > 0.5 and np.nanmin(strict.prob) > 0.5
    assert strict.known.sum() < kept.known.sum()      # the small hole's ring counts
    assert np.nanmin(raw.prob) < 0.5 and raw.known.sum() > kept.known.sum()
    with pytest.raises(InputError, match="hole_px"):
        FusionParams(hole_px=-1)


def walked_grid(foothold_logits: np.ndarray, params: FusionParams | None = None
                ) -> FusionGrid:
    """A FusionGrid whose row 0 holds walked (foothold) cells with the given one-frame
    log-odds, from frames alone."""
    params = params or FusionParams()
    n = len(foothold_logits)
    grid = FusionGrid(GridGeometry((0.0, 0.0), 0.1, (2, n)), K, params)
    cells = np.stack([np.arange(n), np.zeros(n, np.int64)], axis=1)
    grid.add_cell_means(cells, np.asarray(foothold_logits, np.float64) / params.weight)
    grid.add_walked(cells)
    return grid


def test_decision_level_keeps_target_rate_of_footholds_above_it() -> None:
    rng = np.random.default_rng(3)
    evidence = rng.normal(0.0, 1.2, 200)               # footholds from P ~ 0.05 to 0.95
    params = FusionParams(target_rate=0.05, untraversable_limits=(0.01, 0.99))
    grid = walked_grid(evidence, params)
    rule = grid.decision()
    p = (1 / (1 + np.exp(-np.clip(evidence, params.clamp_min, params.clamp_max)))
         ).astype(np.float32)
    below = rule["untraversable_below"]
    assert np.mean(p < below) <= 0.05 < np.mean(p <= below)       # the highest such level
    assert rule["calibration_cells"] == 200 and rule["target_rate"] == 0.05
    assert rule["traversable_from"] == pytest.approx(1 / (1 + np.exp(-1.4)))
    # to_map records the same rule; the walked override does not enter the calibration.
    tmap = grid.to_map()
    assert tmap.meta["decision"] == rule
    assert np.nanmin(tmap.prob[0]) == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert sum(tmap.meta["calibration"]["histogram"]["counts"]) == 200
    # Given foothold cells: only those calibrate.
    assert grid.decision(np.array([[0, 0], [1, 0], [500, 500]]))["calibration_cells"] == 2
    # Clamped to the sane range: footholds all scored traversable, or all anomalous.
    high = FusionParams().untraversable_limits[1]
    assert walked_grid(np.full(50, 2.0)).decision()["untraversable_below"] == high
    low = walked_grid(np.full(50, -3.5)).decision()
    assert low["untraversable_below"] == 0.05 and low["calibration_below"] == 1.0
    # No foothold observed: the upper limit, the most cautious level.
    none = FusionGrid(GridGeometry((0.0, 0.0), 0.1, (2, 2)), K).decision()
    assert none["untraversable_below"] == high and none["calibration_cells"] == 0
    with pytest.raises(InputError, match="target_rate"):
        FusionParams(target_rate=0.7)
    with pytest.raises(InputError, match="untraversable_limits"):
        FusionParams(untraversable_limits=(0.6, 0.3))
    with pytest.raises(InputError, match="border_px"):
        FusionParams(border_px=-1)
    with pytest.raises(InputError, match="full_confidence_m"):
        MapSettings(full_confidence_m=0.0)


def test_nav2_trinary_map_uses_the_decision_levels(tmp_path: Path) -> None:
    tmap = example_map()
    tmap.meta["decision"] = {"untraversable_below": 0.3, "traversable_from": 0.7}
    out = save_map(tmap, tmp_path / "map")
    nav = read_nav2_map(out / "nav2.yaml")
    p = np.nan_to_num(tmap.prob, nan=-1.0)
    np.testing.assert_array_equal(nav.free, tmap.known & (p >= 0.7))
    np.testing.assert_array_equal(nav.occupied, tmap.known & (p < 0.3))
    np.testing.assert_array_equal(nav.unknown, ~(nav.free | nav.occupied))
    import json

    trinary = json.loads((out / "map.json").read_text())["nav2"]["trinary"]
    assert (trinary["free_p"], trinary["occupied_p"]) == (0.7, 0.3)
    # Explicit levels win over the map's own.
    nav = read_nav2_map(save_map(tmap, tmp_path / "m2", free_p=0.5, occupied_p=0.5)
                        / "nav2.yaml")
    np.testing.assert_array_equal(nav.free, tmap.known & (p >= 0.5))


def tiny_truth() -> WorldTruth:
    """A 2 x 3 world at 0.1 m: row 0 free, free, mud; row 1 wall, free, no return."""
    hazard = np.array([[0, 0, Hazard.MUD], [Hazard.WALL, 0, Hazard.NO_RETURN]], np.uint8)
    return WorldTruth(height=np.zeros((2, 3), np.float32), hazard=hazard,
                      material=np.zeros((2, 3), np.uint8), resolution=0.1,
                      origin=np.array([0.05, 0.05]))


def test_map_errors_counts_each_observed_cell() -> None:
    from anomalynav.pipeline.mapping import map_errors

    # Cells (row, column) centred on the truth's vertices: (0.05 + 0.1 i, 0.05 + 0.1 j).
    prob = np.array([[0.2, 0.95, 0.85], [0.1, 0.6, 0.3]], np.float32)
    count = np.ones((2, 3), np.int32)
    tmap = TraversabilityMap(prob=prob, count=count, grid=GridGeometry((0.0, 0.0), 0.1, (2, 3)),
                             meta={"decision": {"untraversable_below": 0.4,
                                                "traversable_from": 0.8}})
    e = map_errors(tmap, tiny_truth())
    # Free cells: 0.2 (untraversable), 0.95 (traversable), 0.6 (uncertain).
    assert e["free"] == {"cells": 3, "untraversable": 1 / 3, "uncertain": pytest.approx(1 / 3),
                         "traversable": 1 / 3}
    # Hazards: mud 0.85 (traversable: a miss), wall 0.1 (untraversable); no return left out.
    assert e["hazard"]["cells"] == 2 and e["hazard_traversable"] == 0.5
    assert e["free_untraversable"] == pytest.approx(1 / 3) and e["observed_cells"] == 5
    assert e["classes"]["mud"]["traversable"] == 1.0
    assert e["classes"]["wall/building"]["untraversable"] == 1.0
    assert e["reliability"]["cells"] == [0, 1, 1, 0, 0, 0, 1, 0, 1, 1]
    assert e["reliability"]["traversable_fraction"][8] == 0.0       # the mud cell at 0.85
    # Unobserved cells do not count; levels may be given.
    tmap.count[0, 0] = 0
    e = map_errors(tmap, tiny_truth(), untraversable_below=0.5, traversable_from=0.5)
    assert e["free"]["cells"] == 2 and e["free_untraversable"] == 0.0
    assert e["hazard_traversable"] == 0.5


def test_map_folder_records_calibration_and_errors(tmp_path: Path) -> None:
    """build_map on a sortie with ground truth: map.json records the decision, the foothold
    calibration and the error rates (map_errors), and calibration.png is written."""
    import json

    from anomalynav.pipeline.infer import score_maps
    from anomalynav.pipeline.mapping import build_map, map_errors

    hazard = np.zeros((40, 60), np.uint8)
    hazard[:, 45:] = Hazard.WALL                                 # x >= 2.25 m
    truth = WorldTruth(height=np.zeros((40, 60), np.float32), hazard=hazard,
                       material=np.zeros((40, 60), np.uint8), resolution=0.05,
                       origin=np.array([0.0, -1.0]))
    feet = np.array([[0.8, 0.1, 0.0], [1.0, -0.1, 0.0], [1.2, 0.1, 0.0]])
    det = wrap(random_model("svdd"), "svdd-hard", threshold=1e9)     # all traversable
    sortie = write_sortie(tmp_path / "s", n_frames=3, footholds=feet, world=truth)
    tmap = build_map(score_maps(det, sortie), MapSettings(resolution=0.1, border_px=2))
    assert tmap.meta["fusion"]["border_px"] == 2
    rule = tmap.meta["decision"]
    assert rule["calibration_cells"] == 3 and "foothold cells" in rule["source"]
    assert tmap.meta["errors"] == map_errors(tmap, truth)
    assert tmap.meta["errors"]["free_untraversable"] == 0.0
    out = save_map(tmap, tmp_path / "map")
    info = json.loads((out / "map.json").read_text())["meta"]
    assert info["decision"]["untraversable_below"] == rule["untraversable_below"]
    assert info["errors"]["free"]["cells"] == tmap.meta["errors"]["free"]["cells"] > 0
    assert sum(info["calibration"]["histogram"]["counts"]) == 3
    png = (out / "calibration.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert load_map(out).meta["decision"] == info["decision"]
    # A map without truth or calibration still gets its (empty) figure.
    assert (save_map(example_map(), tmp_path / "plain") / "calibration.png").stat().st_size


@pytest.mark.parametrize("far", [False, True])
def test_height_sums_give_each_cells_median_height(far: bool) -> None:
    """Per cell with at least 3 points, the median of its heights (ties, even counts and
    cells too far apart for one bounding-box key included), cells ordered by column, row."""
    rng = np.random.default_rng(4)
    xy = rng.integers(-6, 6, (600, 2)) * 0.1 + 0.05
    if far:
        xy[:300] += 1e15  # two clusters 1e16 cells apart
    z = np.round(rng.normal(0, 0.05, 600), 2)  # many ties
    cells, median = height_sums(np.c_[xy, z], 0.1, 3)
    keys = np.floor(xy / 0.1).astype(np.int64)
    want = {}
    for key in {tuple(k) for k in keys}:
        hz = z[(keys == key).all(axis=1)]
        if len(hz) >= 3:
            want[key] = float(np.median(hz))
    assert [tuple(c) for c in cells] == sorted(want)
    assert median.tolist() == [want[tuple(c)] for c in cells]


@pytest.mark.parametrize("rise, flagged", [(0.2, True), (0.08, False)])
def test_a_step_in_height_is_untraversable_whatever_the_scores(rise: float,
                                                                flagged: bool) -> None:
    T = looking_down(0.0, 0.0, 1.5)
    depth = np.full((H, W), 1.5, np.float32)
    depth[8:40, 16:48] = 1.5 - rise  # a box 0.8 m wide on the floor
    logit = np.full((H, W), 3.0, np.float32)  # the detector calls everything traversable
    params = FusionParams(max_range_m=10, **EXACT)
    tmap = fuse_observations([(depth, logit, T)], K, resolution=0.1, params=params)
    off = fuse_observations([(depth, logit, T)], K, resolution=0.1,
                            params=replace(params, max_step_m=None))
    low = tmap.known & (tmap.prob < 0.1)
    assert tmap.meta["step_cells"] == low.sum()
    assert not (off.known & (off.prob < 0.5)).any()
    if not flagged:
        assert not low.any()
        return
    # the box's top within 0.2 m of its edge (it stands above the floor there); not the
    # middle of its top, nor the floor at its foot
    centre = tmap.grid.cell_of(np.array([[-0.013, -0.013]]))
    assert not low[centre[0][0], centre[1][0]]
    assert tmap.prob[low] == pytest.approx(1 / (1 + np.exp(-params.clamp_min)), rel=1e-5)
    xy = tmap.grid.centre_of(*np.nonzero(low))
    assert len(xy) >= 16 and (np.abs(xy) < 0.5).all()  # the box and its edge cells
    assert (np.abs(xy).max(axis=1) > 0.15).all()


@pytest.mark.parametrize("resolution", [0.05, 0.1, 0.25, 0.5])
def test_the_step_test_reaches_the_same_distance_at_every_resolution(
        resolution: float) -> None:
    """A 20 degree slope is walkable and a 40 degree flank or a 0.3 m box is a step, at any
    cell size: the test looks 0.2 m around a cell, not a fixed number of cells."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.0, 6.0, (200_000, 2))

    def step_share(z: np.ndarray) -> float:
        cells, median = height_sums(np.c_[xy, z], resolution, 3)
        grid = HeightGrid(tuple(int(v) for v in cells.max(axis=0)[::-1] + 1))
        grid.add(cells[:, 1], cells[:, 0], median)
        return float(grid.steps(0.12, resolution).mean())

    assert step_share(xy[:, 0] * np.tan(np.radians(20))) == 0.0
    assert step_share(xy[:, 0] * np.tan(np.radians(40))) > 0.9
    box = (np.abs(xy - 3.0) < 1.0).all(axis=1)
    assert step_share(np.where(box, 0.3, 0.0)) > 0.0


def test_frame_cells_by_counting_and_by_sorting_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """A frame's per-cell means come from counting when its cells are few (the usual frame)
    and from sorting the distinct cells otherwise; both give the same map, to the bit."""
    from anomalynav.pipeline import mapping

    rng = np.random.default_rng(3)
    T = pitched(0.0, 0.6, 35.0)
    depth, _ = ground_frame(T, 0.0)
    logit = np.where(depth > 0, rng.normal(0.0, 3.0, depth.shape), np.nan).astype(np.float32)
    params = FusionParams(max_range_m=10.0, border_px=0, min_pixels=3, decisive_range_m=None)

    def fused() -> tuple[np.ndarray, np.ndarray]:
        fusion = FusionGrid(GridGeometry((-5.0, -5.0), 0.1, (100, 100)), K, params)
        fusion.add_frame(depth, logit, T)
        return fusion.L.copy(), fusion.count.copy()

    counted = fused()
    monkeypatch.setattr(mapping, "DENSE_CELLS", 0)
    sorted_ = fused()
    assert (counted[1] > 0).sum() > 200  # a real footprint, with cells below min_pixels too
    assert np.array_equal(counted[0], sorted_[0]) and np.array_equal(counted[1], sorted_[1])


@pytest.mark.parametrize(("edit", "needle"), [
    ({"threshold": float("nan")}, "threshold must be a finite number"),
    ({"score_quantiles": [1, 2]}, "score_quantiles must be a JSON object"),
    ({"centre_depth_m_q99": -5.0}, "centre_depth_m_q99 must be a positive depth"),
    ({"run": 3}, "run must be a folder name"),
])
def test_the_model_record_of_an_infer_folder_is_validated(edit: dict, needle: str,
                                                          tmp_path: Path) -> None:
    """infer.json's model record sets the map's threshold, ramp and range: a bad value is
    refused naming infer.json, not later naming the sortie (or, for a negative range, never)."""
    good = ModelRecord("gauss", "RGB+G+N", "run", 1.5, {"q50": 1.0, "q95": 2.0}, 4.0)
    path = tmp_path / "infer.json"
    assert ModelRecord.from_json(good.to_json(), path) == good
    with pytest.raises(InputError, match=needle) as err:
        ModelRecord.from_json({**good.to_json(), **edit}, path)
    assert err.value.path == path
