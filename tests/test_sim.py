"""The simulator against issue 3's acceptance list (small images except where noted)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from anomalynav import camera
from anomalynav.data.sortie import (
    GEOMETRIC_HAZARDS,
    VISUAL_HAZARDS,
    Hazard,
    WorldTruth,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.pipeline.footholds import footholds_seen
from anomalynav.sim import SimSettings, contact_sheet, raycast, simulate_sortie
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.render import Rendered, render
from anomalynav.sim.robot import Robot, walk
from anomalynav.sim.sensor import D435
from anomalynav.sim.sheet import TILE_WIDTH
from anomalynav.sim.world import build_world

RES = (212, 120)  # a quarter of the D435's 848x480
CAM = D435.resized(*RES)


def _surface_distance(truth: WorldTruth, pts: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Distance (m) of (N, 3) world points from the bilinear height surface.

    First order: vertical residual / sqrt(1 + |grad h|^2). Where that exceeds 2 mm (near
    kinks such as the foot of a wall it overestimates), the distance along the viewing ray
    from ``origin`` to the nearest surface crossing within 2 cm is used if smaller.
    """
    xy = pts[:, :2]
    e = 1e-4
    ex, ey = np.array([e, 0.0]), np.array([0.0, e])
    gx = (truth.height_at(xy + ex) - truth.height_at(xy - ex)) / (2 * e)
    gy = (truth.height_at(xy + ey) - truth.height_at(xy - ey)) / (2 * e)
    dist = np.abs(pts[:, 2] - truth.height_at(xy)) / np.sqrt(1 + gx**2 + gy**2)
    steps = np.linspace(-0.02, 0.02, 401)
    for k in np.flatnonzero(dist > 0.002):
        ray = (pts[k] - origin) / np.linalg.norm(pts[k] - origin)
        along = pts[k] + steps[:, None] * ray
        f = along[:, 2] - truth.height_at(along[:, :2])
        cross = np.flatnonzero(np.sign(f[:-1]) != np.sign(f[1:]))
        if len(cross):
            dist[k] = min(dist[k], float(np.abs(steps[cross]).min()) + 1e-4)
    return dist


def _class_agreement(truth: WorldTruth, pts: np.ndarray, classes: np.ndarray) -> float:
    """Share of points whose class is that of a grid vertex within one cell of them."""
    j, i = truth.index(pts[:, :2])
    ny, nx = truth.hazard.shape
    ok = np.zeros(len(pts), dtype=bool)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            ok |= truth.hazard[np.clip(j + dj, 0, ny - 1), np.clip(i + di, 0, nx - 1)] == classes
    return float(ok.mean())


def _world_points(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    valid = depth > 0
    return camera.transform(T, camera.back_project(depth, K)[valid])


@pytest.fixture(scope="module")
def site_sun(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sorties") / "site_sun"
    return simulate_sortie(out, SimSettings(frames=10, seed=0, resolution=RES), progress=False)


@pytest.fixture(scope="module")
def poses() -> dict[str, list[np.ndarray]]:
    """Camera poses along the site route: a spread of them, and some that face the fire."""
    world = build_world("site", 0)
    path = walk(world.truth, world.route, Robot(pitch_deg=18.0), 60, np.random.default_rng(0))
    fire_xyz = world.fires[0, [0, 1, 3]] + [0, 0, 0.5]
    facing = []
    for T in path.true_T_world_camera:
        uv, z = camera.project(camera.transform(camera.invert(T), fire_xyz[None]), CAM.K)
        if 2.0 < z[0] < 8.0 and 0 < uv[0, 0] < CAM.width and 0 < uv[0, 1] < CAM.height:
            facing.append(T)
    assert facing, "no pose along the route sees the fire pit"
    return {"spread": list(path.true_T_world_camera[::10]), "fire": facing[:3]}


@pytest.fixture(scope="module")
def rendered(poses: dict[str, list[np.ndarray]]) -> dict[str, list[Rendered]]:
    """Every condition rendered from the same poses (spread + facing the fire)."""
    world = build_world("site", 0)
    out = {}
    for name, cond in CONDITIONS.items():
        truth = world.truth_for(cond.puddles)
        out[name] = [render(world, truth, CAM, T, cond, np.random.default_rng(k), time=k)
                     for k, T in enumerate(poses["spread"] + poses["fire"])]
    return out


# -- footholds ----------------------------------------------------------------------------
def test_every_foothold_on_traversable_ground(site_sun: Path) -> None:
    s = read_sortie(site_sun)
    assert s.world is not None and len(s.footholds) > 500
    xyz = s.footholds.xyz
    assert (s.world.hazard_at(xyz[:, :2]) == Hazard.NONE).all()
    np.testing.assert_allclose(xyz[:, 2], s.world.height_at(xyz[:, :2]), atol=1e-9)
    assert set(s.footholds.foot) == {"LF", "RF", "LH", "RH"}


def test_seen_footholds_project_onto_traversable_pixels(site_sun: Path) -> None:
    s = read_sortie(site_sun)
    seen = on_traversable = 0
    for i in range(len(s)):
        f = s.frame(i)
        _, uv = footholds_seen(s, i, f.depth)
        u, v = np.rint(uv).astype(int).T
        seen += len(uv)
        on_traversable += int((f.label[v, u] == 1).sum())
    assert seen > 200
    assert on_traversable / seen >= 0.95


# -- geometry -----------------------------------------------------------------------------
def test_noise_free_sortie_depth_lies_on_the_surface(tmp_path: Path) -> None:
    """Read back from the 16-bit millimetre PNGs, so quantisation is included."""
    s = read_sortie(simulate_sortie(tmp_path / "exact", SimSettings(
        frames=3, seed=1, resolution=RES, noise=False), progress=False))
    assert s.world is not None
    worst = 0.0
    agree = []
    for i in range(len(s)):
        f = s.frame(i)
        assert (f.depth > 0).mean() > 0.5
        pts = _world_points(f.depth, s.K, f.T_world_camera)
        worst = max(worst, float(_surface_distance(s.world, pts, f.T_world_camera[:3, 3]).max()))
        # every pixel's class is that of the world cell its ray hits, up to one cell at
        # class boundaries (vertical faces belong to the object on top; edges are roughened)
        agree.append(_class_agreement(s.world, pts, f.hazard[f.depth > 0]))
    assert worst <= 0.01
    assert min(agree) > 0.995


def test_noise_free_render_is_exact(poses: dict[str, list[np.ndarray]]) -> None:
    world = build_world("site", 0)
    for T in poses["spread"][:3]:
        fr = render(world, world.truth, CAM, T, CONDITIONS["sun"], np.random.default_rng(0),
                    noise=False)
        pts = _world_points(fr.depth, CAM.K, T)
        assert _surface_distance(world.truth, pts, T[:3, 3]).max() < 1e-3


def test_raycaster_hits_plane_and_thin_pole_exactly() -> None:
    h = np.zeros((101, 201), np.float32)
    h[50, 150] = 2.0  # a one-vertex pole at x = 7.5 m, y = 2.5 m
    cmax, bmax = raycast.block_max(h)
    K = camera.intrinsics(50.0, 50.0, 10.0, 10.0)
    xs, ys = camera.ray_axes(K, 21, 21)
    bufs = {"depth": np.zeros((21, 21), np.float32), "point": np.zeros((21, 21, 3), np.float32),
            "normal": np.zeros((21, 21, 3), np.float32), "hz_out": np.zeros((21, 21), np.uint8),
            "mat_out": np.zeros((21, 21), np.uint8), "shade": np.zeros((21, 21), np.float32),
            "vidx": np.zeros((21, 21), np.int32)}
    zeros = np.zeros_like(h, dtype=np.uint8)

    def cast(R: np.ndarray, origin: tuple[float, float, float]) -> None:
        raycast.render_gbuffer(h, cmax, bmax, 0.0, 0.0, 0.05, zeros, zeros, np.ones_like(h),
                               np.zeros((4, 4, 2), np.float32), 1.0, np.array(origin), R, xs, ys,
                               0.05, 50.0, *bufs.values())

    down = np.radians(45.0)
    Ry = np.array([[np.cos(down), 0, np.sin(down)], [0, 1, 0], [-np.sin(down), 0, np.cos(down)]])
    cast(Ry @ camera.R_LINK_OPTICAL, (1.0, 2.5, 1.0))  # 45 deg down onto flat ground
    assert bufs["depth"][10, 10] == pytest.approx(1.0 / np.sin(down), abs=1e-6)
    assert np.abs(bufs["point"][bufs["depth"] > 0, 2]).max() < 1e-6
    np.testing.assert_allclose(bufs["normal"][10, 10], [0, 0, 1], atol=1e-6)
    cast(camera.R_LINK_OPTICAL, (2.5, 2.5, 1.0))  # level, towards the pole 5 m ahead
    assert 4.95 <= bufs["depth"][10, 10] <= 5.0
    assert bufs["depth"][10, 0] == 0  # beside the pole the level ray never comes down


# -- worlds -------------------------------------------------------------------------------
def test_site_contains_every_hazard_class(site_sun: Path) -> None:
    world = read_sortie(site_sun).world
    assert world is not None
    present = set(np.unique(world.hazard).tolist())
    assert present >= {int(h) for h in Hazard if h not in (Hazard.NONE, Hazard.NO_RETURN)}
    wet = build_world("site", 0).truth_for(True)
    assert (wet.hazard == Hazard.WATER).sum() > (world.hazard == Hazard.WATER).sum()


def test_geometric_hazards_are_in_the_height_field() -> None:
    truth = build_world("site", 0).truth
    h = truth.height
    ground = np.median(h[truth.hazard == Hazard.NONE])
    for cls in GEOMETRIC_HAZARDS:
        if cls != Hazard.SLOPE:  # slopes are the steep flanks of raised ground
            assert h[truth.hazard == cls].mean() > ground + 0.1, cls.name
    for cls in VISUAL_HAZARDS:  # flat ground that only looks different
        assert abs(float(np.median(h[truth.hazard == cls])) - ground) < 0.6, cls.name


def test_same_route_in_every_condition(tmp_path: Path) -> None:
    a = simulate_sortie(tmp_path / "a", SimSettings(condition="sun", frames=2, seed=4,
                                                    resolution=(64, 36)), progress=False)
    b = simulate_sortie(tmp_path / "b", SimSettings(condition="twilight", frames=2, seed=4,
                                                    resolution=(64, 36)), progress=False)
    c = simulate_sortie(tmp_path / "c", SimSettings(condition="sun", frames=2, seed=5,
                                                    resolution=(64, 36)), progress=False)
    for name in ("poses.csv", "footholds.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    sa, sc = read_sortie(a), read_sortie(c)
    assert sa.meta["robot"]["camera_pitch_deg"] != sc.meta["robot"]["camera_pitch_deg"]
    # another sortie seed walks the same route, a few centimetres aside
    gap = np.linalg.norm(sa.poses[:, :2, 3] - sc.poses[:, :2, 3], axis=1)
    assert gap.max() < 0.5


def test_base_world_and_camera(tmp_path: Path) -> None:
    s = read_sortie(simulate_sortie(tmp_path / "base", SimSettings(
        world="base", frames=3, seed=2, resolution=(160, 120)), progress=False))
    assert s.meta["world"] == "base" and s.meta["world_seed"] == 2
    assert "ZR300" in s.meta["camera"]["name"]
    assert s.K[0, 0] == pytest.approx(565.0 / 4)
    assert s.world is not None
    hazard_share = (s.world.hazard != Hazard.NONE).mean()
    assert 0.0 < hazard_share < 0.05  # few hazards
    assert (s.world.hazard_at(s.footholds.xyz[:, :2]) == Hazard.NONE).all()
    assert {"grass", "asphalt", "gravel", "dirt", "sand"} <= {
        s.world.material_names[m] for m in np.unique(s.world.material)}
    # the route crosses lawns as well as paths: a model trained on the footholds has
    # walked on grass (without it a one-class model calls every lawn anomalous)
    j, i = s.world.index(s.footholds.xyz[:, :2])
    walked = [s.world.material_names[m] for m in s.world.material[j, i]]
    assert walked.count("grass") > 0.05 * len(walked)
    assert walked.count("asphalt") > 0.05 * len(walked)


# -- conditions ---------------------------------------------------------------------------
def _stats(frames: list[Rendered]) -> dict[str, float]:
    rgb = np.stack([f.rgb for f in frames]).astype(np.float32)
    depth = np.stack([f.depth for f in frames])
    true = np.stack([f.true_depth for f in frames])
    label = np.stack([f.label for f in frames])
    hazard = np.stack([f.hazard for f in frames])
    grey = rgb.mean(axis=-1)
    in_range = (true > CAM.z_min) & (true < CAM.z_max)
    sky = label == 0
    return {
        "brightness": float(grey.mean()),
        "ground": float(grey[label == 1].mean()),
        "holes": float(((depth == 0) & in_range).sum() / in_range.sum()),
        "near_false": float(((depth > 0) & (depth < 1.5) & ((true == 0) | (depth < true - 0.5)))
                            .mean()),
        "spurious": float(((depth > 0) & ((true == 0) | (depth < 0.8 * true))).mean()),
        "water": float((hazard == Hazard.WATER).mean()),
        "sky_ripple": float(np.abs(np.diff(grey, axis=2))[sky[:, :, 1:]].mean()),
    }


def test_every_condition_is_auto_exposed(rendered: dict[str, list[Rendered]]) -> None:
    # the camera's auto-exposure brings every light to the sun's mean brightness (with
    # fixed exposures twilight frames were a fifth as bright: conditions.py's docstring)
    sun = _stats(rendered["sun"])["brightness"]
    for name in CONDITIONS:
        assert abs(_stats(rendered[name])["brightness"] / sun - 1) < 0.1, name


def test_twilight_is_cast_and_noisy(rendered: dict[str, list[Rendered]],
                                    poses: dict[str, list[np.ndarray]]) -> None:
    sun, tw = _stats(rendered["sun"]), _stats(rendered["twilight"])
    assert tw["ground"] < 0.95 * sun["ground"]  # the sky is the brightest part of a dusk frame
    sun_rgb, tw_rgb = (np.stack([f.rgb for f in rendered[c]]).reshape(-1, 3).mean(axis=0)
                       for c in ("sun", "twilight"))
    assert tw_rgb[2] / tw_rgb[1] > 1.1 * sun_rgb[2] / sun_rgb[1]  # a blue colour cast
    world = build_world("site", 0)

    def relative_noise(name: str) -> float:
        cond = CONDITIONS[name]
        noisy, clean = (render(world, world.truth, CAM, poses["spread"][2], cond,
                               np.random.default_rng(5), noise=n).rgb.astype(float)
                        for n in (True, False))
        return float((noisy - clean).std() / clean.mean())

    assert relative_noise("twilight") > 3 * relative_noise("sun")


def test_rain_breaks_depth(rendered: dict[str, list[Rendered]]) -> None:
    sun, rain = _stats(rendered["sun"]), _stats(rendered["rain"])
    assert rain["holes"] > sun["holes"] + 0.03
    assert rain["near_false"] > max(5 * sun["near_false"], 1e-3)


def test_rain_streaks(poses: dict[str, list[np.ndarray]]) -> None:
    world = build_world("site", 0)
    rain = CONDITIONS["rain"]
    truth = world.truth_for(True)
    T = poses["spread"][1]
    wet = render(world, truth, CAM, T, rain, np.random.default_rng(0), noise=False)
    dry = render(world, truth, CAM, T, replace(rain, rain=0.0), np.random.default_rng(0),
                 noise=False)
    brighter = (wet.rgb.astype(int) - dry.rgb.astype(int)).mean(axis=-1) > 8
    assert 0.01 < brighter.mean() < 0.3
    # streaks are near-vertical lines: columns hold runs of brighter pixels
    runs = brighter[1:] & brighter[:-1]
    assert runs.sum() > 0.5 * brighter.sum()


def test_wet_ground_is_dark_glossy_with_puddles(rendered: dict[str, list[Rendered]]) -> None:
    sun, wet = _stats(rendered["sun"]), _stats(rendered["wet"])
    # wet ground is darker than the rest of the frame (auto-exposure evens out the frame)
    assert wet["ground"] / wet["brightness"] < 0.97 * sun["ground"] / sun["brightness"]
    assert wet["water"] > sun["water"]
    assert wet["holes"] > sun["holes"]


def test_fire_frames_contain_fire_and_spurious_depth(rendered: dict[str, list[Rendered]],
                                                    poses: dict[str, list[np.ndarray]]) -> None:
    n = len(poses["fire"])
    fire, sun = rendered["fire"][-n:], rendered["sun"][-n:]
    flames = [f.rgb[f.hazard == Hazard.FIRE].astype(float) for f in fire]
    assert all(len(px) > 10 for px in flames)
    colour = np.concatenate(flames).mean(axis=0)
    assert colour[0] > 180 and colour[0] > colour[1] > colour[2]

    def flame_coloured(f: Rendered) -> int:
        r, g, b = (f.rgb[..., k].astype(int) for k in range(3))
        return int(((r > 200) & (b < 0.55 * r) & (g > b) & (g < 0.92 * r)).sum())

    assert all(flame_coloured(f) > 10 * flame_coloured(s) + 10
               for f, s in zip(fire, sun, strict=True))
    for f, s in zip(fire, sun, strict=True):  # flames rise above the pit: more fire pixels
        assert (f.hazard == Hazard.FIRE).sum() > (s.hazard == Hazard.FIRE).sum()
    assert _stats(fire)["spurious"] > _stats(sun)["spurious"] + 1e-3


# -- files --------------------------------------------------------------------------------
def test_same_seed_same_bytes(tmp_path: Path) -> None:
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
                if p.is_file()}

    args = {"condition": "rain", "frames": 2, "seed": 3, "resolution": (96, 54)}
    a = files(simulate_sortie(tmp_path / "a", SimSettings(**args), progress=False))
    b = files(simulate_sortie(tmp_path / "b", SimSettings(**args), progress=False))
    assert a.keys() == b.keys() and len(a) > 8
    assert all(a[k] == b[k] for k in a)
    c = files(simulate_sortie(tmp_path / "c", SimSettings(**{**args, "seed": 4}),
                              progress=False))
    assert c["frames/000000_rgb.png"] != a["frames/000000_rgb.png"]


def test_drift_moves_poses_and_footholds_together() -> None:
    world = build_world("site", 0)
    robot = Robot(pitch_deg=20.0)
    true = walk(world.truth, world.route, robot, 40, np.random.default_rng(1))
    drifted = walk(world.truth, world.route, robot, 40, np.random.default_rng(1), drift=0.02)
    err = np.linalg.norm(drifted.T_world_camera[:, :3, 3] - true.T_world_camera[:, :3, 3], axis=1)
    assert err[-1] > 0.5 and err[0] < 0.05
    np.testing.assert_array_equal(drifted.true_T_world_camera, true.T_world_camera)
    # footholds placed near a frame's time sit where the true ones do, seen from the camera
    worst = 0.0
    for n in range(40):
        near = np.abs(true.foot_stamps - true.frame_stamps[n]) < 1.5
        p_true = camera.transform(camera.invert(true.T_world_camera[n]), true.foot_xyz[near])
        p_drift = camera.transform(camera.invert(drifted.T_world_camera[n]),
                                   drifted.foot_xyz[near])
        worst = max(worst, float(np.linalg.norm(p_true - p_drift, axis=1).max()))
    assert worst < 0.05


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"world": "moon"}, "unknown world"),
    ({"condition": "snow"}, "unknown condition"),
    ({"frames": 0}, "frames"),
    ({"seed": -1}, "seed"),
    ({"resolution": (8, 8)}, "resolution"),
    ({"pitch_deg": 95.0}, "pitch"),
    ({"drift": -0.1}, "drift"),
])
def test_bad_arguments(tmp_path: Path, kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(InputError, match=needle) as err:
        simulate_sortie(tmp_path / "s", SimSettings(**kwargs),  # type: ignore[arg-type]
                        progress=False)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "s").exists()


def test_refuses_to_replace_a_folder_that_is_not_a_sortie(tmp_path: Path) -> None:
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a sortie"):
        simulate_sortie(tmp_path / "mine", SimSettings(frames=1), progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a sortie"):
        simulate_sortie(tmp_path / "file", SimSettings(frames=1), progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_contact_sheet(site_sun: Path, tmp_path: Path) -> None:
    out = contact_sheet(site_sun, tmp_path / "sheet.png", n_frames=4)
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    tile = min(TILE_WIDTH, RES[0])
    assert img is not None and img.shape[1] == 4 * tile
    assert img.shape[0] > 4 * tile * RES[1] / RES[0]
    with pytest.raises(InputError):
        contact_sheet(site_sun, tmp_path / "x.png", n_frames=0)
    with pytest.raises(InputError, match=r"sortie\.json"):
        contact_sheet(tmp_path, tmp_path / "y.png")
