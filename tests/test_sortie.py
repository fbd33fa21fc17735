"""The sortie format: write/read round trip, file conventions, and malformed input."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from anomalynav import camera
from anomalynav.data.sortie import (
    Hazard,
    SortieWriter,
    WorldTruth,
    label_from_hazard,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.pipeline.footholds import footholds_seen

W, H = 40, 30
K = camera.intrinsics(30.0, 30.0, 19.5, 14.5)


def _pose(x: float) -> np.ndarray:
    """Camera at (x, 0, 1) looking along world +x (optical frame rotated into the world)."""
    T = np.eye(4)
    T[:3, :3] = camera.R_LINK_OPTICAL
    T[:3, 3] = (x, 0.0, 1.0)
    return T


def _frames(n: int, rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    out = []
    for _ in range(n):
        depth = rng.uniform(0.3, 12.0, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.2] = 0.0
        hazard = rng.choice([0, 1, 7, 255], (H, W)).astype(np.uint8)
        out.append({"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8), "depth": depth,
                    "hazard": hazard, "label": label_from_hazard(hazard)})
    return out


def _world(rng: np.random.Generator) -> WorldTruth:
    return WorldTruth(height=rng.normal(0, 0.1, (20, 30)).astype(np.float32),
                      hazard=rng.integers(0, 10, (20, 30), dtype=np.uint8),
                      material=rng.integers(0, 15, (20, 30), dtype=np.uint8), resolution=0.05,
                      origin=np.array([-1.0, 2.5]), material_names={0: "asphalt", 1: "gravel"})


@pytest.fixture
def written(tmp_path: Path) -> tuple[Path, list[dict[str, np.ndarray]], WorldTruth]:
    rng = np.random.default_rng(0)
    frames = _frames(3, rng)
    world = _world(rng)
    root = tmp_path / "s"
    with SortieWriter(root, K=K, width=W, height=H, camera={"name": "test cam"},
                      meta={"source": "test", "world": "none", "seed": 3}) as w:
        for i, f in enumerate(frames):
            w.add_frame(0.1 * i + 1 / 3, f["rgb"], f["depth"], _pose(0.5 * i),
                        label=f["label"], hazard=f["hazard"])
        w.set_footholds([0.0, 0.25, 1 / 7], ["LF", "RH", "RF"],
                        [[1.0, 0.1, 0.0], [2.0, -0.1, 0.05], [np.pi, 0.0, -0.01]])
        w.set_world(world)
    return root, frames, world


def test_round_trip(written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root, frames, world = written
    s = read_sortie(root)
    assert len(s) == 3 and (s.width, s.height) == (W, H)
    np.testing.assert_array_equal(s.K, K)
    assert s.meta["source"] == "test" and s.meta["camera"]["name"] == "test cam"
    assert s.depth_scale == 0.001
    np.testing.assert_array_equal(s.stamps, [1 / 3, 0.1 + 1 / 3, 0.2 + 1 / 3])
    for i, f in enumerate(frames):
        fr = s.frame(i)
        np.testing.assert_array_equal(fr.rgb, f["rgb"])
        np.testing.assert_array_equal(fr.label, f["label"])
        np.testing.assert_array_equal(fr.hazard, f["hazard"])
        np.testing.assert_array_equal(fr.T_world_camera, _pose(0.5 * i))
        assert fr.depth.dtype == np.float32
        np.testing.assert_array_equal(fr.depth == 0, f["depth"] == 0)
        assert np.abs(fr.depth - f["depth"]).max() <= 0.0005 + 1e-6
    assert list(s.footholds.foot) == ["LF", "RH", "RF"]
    np.testing.assert_array_equal(s.footholds.stamp, [0.0, 0.25, 1 / 7])
    assert s.footholds.xyz[2, 0] == np.pi
    w = s.world
    assert w is not None
    np.testing.assert_array_equal(w.height, world.height)
    np.testing.assert_array_equal(w.hazard, world.hazard)
    np.testing.assert_array_equal(w.material, world.material)
    np.testing.assert_array_equal(w.origin, world.origin)
    assert w.resolution == 0.05 and w.material_names[1] == "gravel"


def test_files_follow_ros_and_viewer_conventions(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root, frames, _ = written
    raw = cv2.imread(str(root / "frames" / "000000_depth.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)  # 16UC1 millimetres
    np.testing.assert_array_equal(raw, np.rint(frames[0]["depth"] * 1000).astype(np.uint16))
    bgr = cv2.imread(str(root / "frames" / "000000_rgb.png"), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(bgr[..., ::-1], frames[0]["rgb"])  # the file holds R,G,B
    meta = json.loads((root / "sortie.json").read_text())
    assert meta["format"] == "anomalynav.sortie" and meta["depth_encoding"] == "16UC1"
    assert meta["hazard_classes"]["9"] == "fire"
    header = (root / "poses.csv").read_text().splitlines()[0]
    assert header == "frame,stamp,T00,T01,T02,T03,T10,T11,T12,T13,T20,T21,T22,T23"
    assert (root / "footholds.csv").read_text().splitlines()[0] == "stamp,foot,x,y,z"
    height = np.load(root / "world" / "height.npy", allow_pickle=False)
    assert height.dtype == np.float32


def test_writer_failure_leaves_nothing(tmp_path: Path) -> None:
    root = tmp_path / "s"
    with pytest.raises(ValueError), SortieWriter(root, K=K, width=W, height=H) as w:
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), np.zeros((H, W)), np.eye(4))
        w.add_frame(0.1, np.zeros((H + 1, W, 3), np.uint8), np.zeros((H, W)), np.eye(4))
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []


def test_depth_encoding_limits(tmp_path: Path) -> None:
    depth = np.array([[0.0, -1.0, np.nan, np.inf], [0.0004, 0.0006, 65.535, 70.0]])
    K_small = camera.intrinsics(3.0, 3.0, 1.5, 0.5)
    with SortieWriter(tmp_path / "s", K=K_small, width=4, height=2) as w:
        w.add_frame(0.0, np.zeros((2, 4, 3), np.uint8), depth, np.eye(4))
    got = read_sortie(tmp_path / "s").frame(0).depth
    np.testing.assert_allclose(got, [[0, 0, 0, 0], [0, 0.001, 65.535, 0]], atol=1e-6)


def test_frame_index_out_of_range(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    with pytest.raises(IndexError):
        read_sortie(written[0]).frame(3)


def test_footholds_seen_checks_view_and_occlusion(tmp_path: Path) -> None:
    with SortieWriter(tmp_path / "s", K=K, width=W, height=H) as w:
        w.add_frame(0.0, np.zeros((H, W, 3), np.uint8), np.full((H, W), 3.0), _pose(0.0))
        # ahead at 2 m (in front of the 3 m surface), at 5 m (behind it), behind the camera,
        # far to the side (out of view)
        w.set_footholds([0, 0, 0, 0], ["LF", "RF", "LH", "RH"],
                        [[2.0, 0.0, 1.0], [5.0, 0.0, 1.0], [-2.0, 0.0, 1.0], [2.0, 9.0, 1.0]])
    s = read_sortie(tmp_path / "s")
    idx, uv = footholds_seen(s, 0)
    assert idx.tolist() == [0]
    np.testing.assert_allclose(uv[0], [K[0, 2], K[1, 2]])
    idx, _ = footholds_seen(s, 0, np.zeros((H, W), np.float32))  # no measured depth: unseen
    assert len(idx) == 0


def _corrupt(root: Path, name: str, text: str | bytes) -> Path:
    path = root / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


@pytest.mark.parametrize(("name", "content", "needle"), [
    ("sortie.json", None, "missing sortie.json"),
    ("sortie.json", "{not json", "not valid JSON"),
    ("sortie.json", '{"format": "other", "version": 1}', "not a sortie"),
    ("poses.csv", "frame,stamp\n0,0.0\n", "expected header"),
    ("poses.csv", None, "missing poses.csv"),
    ("footholds.csv", "stamp,foot,x,y,z\n0.0,LF,1.0,abc,0.0\n", "bad number"),
    ("footholds.csv", "stamp,foot,x,y,z\n0.0,LF,1.0\n", "expected 5 columns"),
    ("footholds.csv", "stamp,foot,x,y,z\n0.0,LF,nan,0.0,0.0\n", "non-finite"),
    ("sortie.json", "[1, 2]", "must hold a JSON object"),
    ("sortie.json", "[" * 100_000 + "]" * 100_000, "not valid JSON"),
    ("frames/000001_depth.png", None, "missing frame file"),
])
def test_malformed_sortie_names_the_file(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth], name: str,
        content: str | None, needle: str) -> None:
    root = written[0]
    if content is None:
        (root / name).unlink()
    else:
        _corrupt(root, name, content)
    with pytest.raises(InputError) as err:
        read_sortie(root)
    assert needle in str(err.value)
    assert err.value.path is not None and err.value.path.name == Path(name).name
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["poses.csv", "frames/000000_rgb.png"])
def test_fifo_in_place_of_a_file_is_refused(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth], name: str) -> None:
    # opening a FIFO for reading blocks until a writer comes: the command would hang
    root = written[0]
    (root / name).unlink()
    os.mkfifo(root / name)
    outcome: list[BaseException | None] = []

    def read() -> None:
        try:
            read_sortie(root).frame(0)
            outcome.append(None)
        except BaseException as exc:  # handed to the test
            outcome.append(exc)

    worker = threading.Thread(target=read, daemon=True)
    worker.start()
    worker.join(20)
    assert not worker.is_alive(), f"reading a FIFO named {name} blocked"
    assert isinstance(outcome[0], InputError)
    assert "not a regular file" in str(outcome[0]) and outcome[0].path.name == Path(name).name


def test_bad_pose_values(written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    lines = (root / "poses.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[2] = "2.0"  # T00: no longer a rotation
    _corrupt(root, "poses.csv", "\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    with pytest.raises(InputError, match="orthonormal") as err:
        read_sortie(root)
    # how far off, against what: a rotation rounded to a few decimals is told so
    assert "more than 1e-05: write rotations with full float precision" in str(err.value)


def test_unreadable_or_wrong_frame_png(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    _corrupt(root, "frames/000000_rgb.png", b"not a png at all")
    cv2.imwrite(str(root / "frames" / "000001_depth.png"), np.zeros((H, W), np.uint8))
    s = read_sortie(root)
    with pytest.raises(InputError, match="unreadable frame file: cannot decode it") as err:
        s.frame(0)
    assert err.value.path.name == "000000_rgb.png"
    with pytest.raises(InputError, match="uint16") as err:
        s.frame(1)
    assert err.value.path.name == "000001_depth.png"


def test_bad_world_files(written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    (root / "world" / "hazard.png").unlink()
    with pytest.raises(InputError, match="missing") as err:
        _ = read_sortie(root).world
    assert err.value.path.name == "hazard.png"


def test_an_empty_or_lying_height_npy_is_one_error(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    """An empty file (numpy: EOFError) or a header claiming more than the file holds."""
    root = written[0]
    path = root / "world" / "height.npy"
    path.write_bytes(b"")
    with pytest.raises(InputError, match="unreadable or truncated") as err:
        _ = read_sortie(root).world
    assert err.value.path.name == "height.npy"
    with path.open("wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False,
                                                 "shape": (10**6, 10**6)})
    with pytest.raises(InputError, match="unreadable or truncated"):
        _ = read_sortie(root).world


def test_footholds_and_world_beyond_any_odometry_frame_are_refused(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    """A foothold at 1e300 m made map report an 'inf cells' walk without naming the file;
    a world origin at 1e308 gave overflow warnings and exit 0."""
    root = written[0]
    lines = (root / "footholds.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[2] = "1e300"
    _corrupt(root, "footholds.csv", "\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    with pytest.raises(InputError, match="line 2: the foothold is beyond") as err:
        read_sortie(root)
    assert err.value.path.name == "footholds.csv"
    _corrupt(root, "footholds.csv", "\n".join(lines) + "\n")
    info = json.loads((root / "world" / "world.json").read_text())
    info["origin"] = [1e308, -1e308]
    _corrupt(root, "world/world.json", json.dumps(info))
    with pytest.raises(InputError, match="origin a finite") as err:
        _ = read_sortie(root).world
    assert err.value.path.name == "world.json"


@pytest.mark.parametrize("name", ["poses.csv", "footholds.csv"])
def test_a_stamp_beyond_decimal_range_is_one_error(
        name: str, written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    """float() reads 0e9999999999999999999 as 0; the exact stamp parser must refuse it."""
    root = written[0]
    lines = (root / name).read_text().splitlines()
    cells = lines[1].split(",")
    column = 1 if name == "poses.csv" else 0
    cells[column] = "0e9999999999999999999" if name == "poses.csv" else "1e-9999999999999999999"
    _corrupt(root, name, "\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    with pytest.raises(InputError, match=r"line 2: the stamp .* is not a number of seconds"
                       ) as err:
        read_sortie(root)
    assert err.value.path.name == name


def test_not_a_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not a sortie folder"):
        read_sortie(tmp_path / "nothing")


def test_world_truth_lookups() -> None:
    h = np.array([[0.0, 1.0], [2.0, 3.0]], np.float32)
    w = WorldTruth(height=h, hazard=np.array([[0, 1], [7, 0]], np.uint8),
                   material=np.zeros((2, 2), np.uint8), resolution=0.5, origin=np.array([1.0, 2.0]))
    np.testing.assert_allclose(w.height_at([[1.25, 2.25], [1.5, 2.5]]), [1.5, 3.0])
    assert w.hazard_at([[1.4, 2.1], [1.1, 2.4]]).tolist() == [Hazard.WALL, Hazard.WATER]
    assert w.traversable.tolist() == [[True, False], [False, True]]


def _edit_meta(root: Path, **changes: object) -> None:
    """Rewrite sortie.json with top-level keys (or camera.<key>) replaced; None deletes."""
    meta = json.loads((root / "sortie.json").read_text())
    for key, value in changes.items():
        node, name = (meta["camera"], key[7:]) if key.startswith("camera_") else (meta, key)
        if value is None:
            del node[name]
        else:
            node[name] = value
    (root / "sortie.json").write_text(json.dumps(meta))


def _raw_meta(root: Path, old: str, new: str) -> None:
    """Replace text in sortie.json (for values json.dumps cannot write, e.g. 1e999)."""
    path = root / "sortie.json"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


_KT = K.tolist()


@pytest.mark.parametrize(("changes", "needle"), [
    ({"camera_K": [[0.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]]}, "focal lengths"),
    ({"camera_K": [[-30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]]}, "focal lengths"),
    ({"camera_K": [[30.0, 0, 19.5], [0, 1e9, 14.5], [0, 0, 1]]}, "focal lengths"),
    ({"camera_K": [[1e-300, 0, 19.5], [0, 1e-300, 14.5], [0, 0, 1]]}, "focal lengths"),
    ({"camera_K": [[30.0, 2.0, 19.5], [0, 30.0, 14.5], [0, 0, 1]]}, "without skew"),
    ({"camera_K": [[30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 2]]}, "without skew"),
    ({"camera_K": [[30.0, 0, 500.0], [0, 30.0, 14.5], [0, 0, 1]]}, "principal point"),
    ({"camera_K": [[30.0, 0, 19.5], [0, 30.0, -3.0], [0, 0, 1]]}, "principal point"),
    ({"camera_K": "abc"}, "3x3 list of finite numbers"),
    ({"camera_K": _KT[:2]}, "3x3 list of finite numbers"),
    ({"camera_K": [[True, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]]}, "3x3 list of finite"),
    ({"camera_K": [["30", 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]]}, "3x3 list of finite"),
    ({"camera_width": True}, "camera.width must be an integer"),
    ({"camera_width": 40.0}, "camera.width must be an integer"),
    ({"camera_width": 10**6}, "camera.width must be an integer"),
    ({"camera_height": 0}, "camera.height must be an integer"),
    ({"camera_height": None}, "missing key camera.height"),
    ({"depth_scale": 5.0}, "depth_scale must be"),
    ({"depth_scale": 0}, "depth_scale must be"),
    ({"depth_scale": -0.001}, "depth_scale must be"),
    ({"depth_scale": "0.001"}, "depth_scale must be"),
    ({"depth_scale": True}, "depth_scale must be"),
    ({"depth_scale": 10**400}, "depth_scale must be"),
    ({"version": True}, "unsupported sortie version"),
    ({"version": 0}, "unsupported sortie version"),
    ({"frames": "3"}, "frames must be a non-negative integer"),
])
def test_bad_sortie_json_fields(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth],
        changes: dict[str, object], needle: str) -> None:
    """Wrong types, a mirrored / skewed / off-image K, implausible sizes or depth_scale."""
    root = written[0]
    _edit_meta(root, **changes)
    with pytest.raises(InputError, match=needle) as err:
        read_sortie(root)
    assert err.value.path.name == "sortie.json" and "\n" not in str(err.value)


@pytest.mark.parametrize(("old", "new", "needle"), [
    ('"depth_scale": 0.001', '"depth_scale": 1e999', "depth_scale must be"),  # inf
    ('"depth_scale": 0.001', '"depth_scale": Infinity', "not valid JSON"),
    ('"depth_scale": 0.001', '"depth_scale": NaN', "not valid JSON"),
    ('"K": [[30.0', '"K": [[1e999', "3x3 list of finite numbers"),
    ('"K": [[30.0', '"K": [[NaN', "not valid JSON"),
])
def test_non_finite_sortie_json_numbers(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth], old: str, new: str,
        needle: str) -> None:
    root = written[0]
    (root / "sortie.json").write_text(json.dumps(json.loads((root / "sortie.json").read_text())))
    _raw_meta(root, old, new)
    with pytest.raises(InputError, match=needle) as err:
        read_sortie(root)
    assert err.value.path.name == "sortie.json"


def _pose_rows(root: Path) -> tuple[str, list[list[str]]]:
    header, *rows = (root / "poses.csv").read_text().splitlines()
    return header, [r.split(",") for r in rows]


def _write_pose_rows(root: Path, header: str, rows: list[list[str]]) -> None:
    (root / "poses.csv").write_text("\n".join([header, *(",".join(r) for r in rows)]) + "\n")


def test_reflected_pose_is_refused(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    """R with det = -1 satisfies R R^T = I but mirrors the world."""
    root = written[0]
    header, rows = _pose_rows(root)
    for c in (2, 6, 10):  # negate the first column of R in frame 1
        rows[1][c + 0] = repr(-float(rows[1][c + 0]))
    _write_pose_rows(root, header, rows)
    with pytest.raises(InputError, match=r"frame 1: the rotation is a reflection") as err:
        read_sortie(root)
    assert err.value.path.name == "poses.csv"


@pytest.mark.parametrize(("column", "value", "needle"), [
    (1, "1e300", "stamp is beyond"),
    (1, "nan", "non-finite"),
    (5, "1e300", "translation is beyond"),
])
def test_implausible_pose_values(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth], column: int,
        value: str, needle: str) -> None:
    root = written[0]
    header, rows = _pose_rows(root)
    rows[2][column] = value
    _write_pose_rows(root, header, rows)
    with pytest.raises(InputError, match=needle) as err:
        read_sortie(root)
    assert err.value.path.name == "poses.csv"


def test_stamps_must_not_decrease(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    header, rows = _pose_rows(root)
    rows[2][1] = "0.0"
    _write_pose_rows(root, header, rows)
    with pytest.raises(InputError, match="frame 2: the stamp is earlier"):
        read_sortie(root)


def test_pose_rows_must_match_the_frames(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    """Fewer rows than frames used to drop frames silently; no rows gave an empty sortie."""
    root = written[0]
    header, rows = _pose_rows(root)
    _write_pose_rows(root, header, rows[:2])
    with pytest.raises(InputError, match=r"poses\.csv has 2 rows but sortie\.json says 3 frames"
                       ) as err:
        read_sortie(root)
    assert err.value.path.name == "poses.csv"
    _edit_meta(root, frames=None)  # no count in sortie.json: the frame files tell
    with pytest.raises(InputError, match="frames/ holds 3 colour images; no row for frame "
                                         "000002"):
        read_sortie(root)
    _write_pose_rows(root, header, [])
    with pytest.raises(InputError, match="no rows"):
        read_sortie(root)
    _edit_meta(root, frames=3)
    with pytest.raises(InputError, match=r"has 0 rows but sortie\.json says 3 frames"):
        read_sortie(root)


def test_poses_csv_whitespace_and_blank_lines(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    before = read_sortie(root)
    header, rows = _pose_rows(root)
    text = "\r\n".join([header.replace(",", ", "), "", *(" , ".join(r) for r in rows), "  ",
                        " \t"]) + "\r\n"
    (root / "poses.csv").write_text(text)
    after = read_sortie(root)
    np.testing.assert_array_equal(after.poses, before.poses)
    np.testing.assert_array_equal(after.stamps_ns, before.stamps_ns)


def test_damaged_frame_png_is_one_error_line(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth],
        capfd: pytest.CaptureFixture[str]) -> None:
    """A truncated PNG: an InputError, and no libpng chatter on stderr."""
    root = written[0]
    path = root / "frames" / "000001_depth.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    s = read_sortie(root)
    with pytest.raises(InputError, match="truncated or damaged") as err:
        s.frame(1)
    assert err.value.path == path
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # one bad byte: the chunk CRC no longer matches
    path.write_bytes(bytes(flipped))
    with pytest.raises(InputError, match="truncated or damaged"):
        s.frame(1)
    assert capfd.readouterr().err == ""
    cv2.imwrite(str(root / "frames" / "000002_rgb.png"), np.zeros((H, W + 1, 3), np.uint8))
    with pytest.raises(InputError, match=r"expected uint8 image of shape \(30, 40, 3\)"):
        s.frame(2)


def test_label_png_values_are_checked(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth]) -> None:
    root = written[0]
    label = np.ones((H, W), np.uint8)
    label[3, 4] = 7
    cv2.imwrite(str(root / "frames" / "000000_label.png"), label)
    with pytest.raises(InputError, match="label image holds the value 7") as err:
        read_sortie(root).frame(0)
    assert err.value.path.name == "000000_label.png"


@pytest.mark.parametrize("K", [
    [[30.0, 1e-17, 19.5], [0, 30.0, 14.5], [0, 0, 1.0000000000000002]],  # rounding noise
    [[30.0, 0, 40.0], [0, 30.0, 30.0], [0, 0, 1]],                        # principal point at
])                                                                        # the far edge
def test_real_camera_matrices_are_accepted(
        written: tuple[Path, list[dict[str, np.ndarray]], WorldTruth], K: list) -> None:
    """What calibration tools write (float noise in the zeros, cx = width) reads, cleaned."""
    root = written[0]
    meta = json.loads((root / "sortie.json").read_text())
    if K[0][2] == 40.0:
        K[0][2], K[1][2] = meta["camera"]["width"], meta["camera"]["height"]
    _edit_meta(root, camera_K=K)
    got = read_sortie(root).K
    assert got[0, 1] == 0 and got[2].tolist() == [0.0, 0.0, 1.0] and got[0, 0] == 30.0
