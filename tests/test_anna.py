"""ANNA patch folders: exact round trips, the authors' reading logic, search order, bad input."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from anomalynav.data import anna
from anomalynav.data.anna import REQUIRED_SUFFIXES, load_anna, write_anna
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError

# --------------------------------------------------------------------------------------------
# Reference loader: the reading logic of the authors' public code
# (leggedrobotics/anomaly_navigation, anomaly_detection/datasets/selfsupervised_patches.py,
# class MySelfSupervised), reduced to what it does with the files. One change: every file list
# is sorted (theirs leaves the depth_3d and normals lists unsorted, a known bug).
# --------------------------------------------------------------------------------------------
REF_DEPTH_MEAN, REF_DEPTH_STD = 0.0, 10.0


def _ref_files(root: Path, suffix: str) -> list[str]:
    names = [os.path.join(dp, f) for dp, _dn, fn in os.walk(os.path.expanduser(root),
                                                            followlinks=True)
             for f in fn if f.endswith(suffix)]
    names.sort()
    return names


def _ref_float_images(root: Path, suffix: str) -> list[np.ndarray]:
    images = [cv2.imread(f, cv2.IMREAD_UNCHANGED) for f in _ref_files(root, suffix)]
    for image in images:
        if image is not None:
            image.dtype = np.float32  # HxWx4 uint8 -> HxWx1 float32, native byte order
    return [np.squeeze(img) for img in images if img is not None]


def ref_raw(root: Path) -> dict[str, np.ndarray]:
    """The arrays the authors' loader decodes, before any scaling."""
    out = {"rgb": np.stack([cv2.imread(f) for f in _ref_files(root, "rgb.png")]),
           "depth": np.stack(_ref_float_images(root, "depth.png"))}
    for name, stem in (("points", "depth_3d"), ("normals", "normals")):
        out[name] = np.stack([np.stack(_ref_float_images(root, f"{stem}_{c}.png"))
                              for c in "xyz"], axis=-1)
    return out


def ref_stack(root: Path) -> np.ndarray:
    """Their network input with rgb, depth, depth_3d, normals and normal_angle all on."""
    rgb = np.stack([img.transpose((2, 0, 1)).astype(np.float32) / 255
                    for img in (cv2.imread(f) for f in _ref_files(root, "rgb.png"))])
    depth = np.stack([(img - REF_DEPTH_MEAN) / REF_DEPTH_STD
                      for img in _ref_float_images(root, "depth.png")])[:, None]
    x, y, z = (np.stack([(img - REF_DEPTH_MEAN) / REF_DEPTH_STD
                         for img in _ref_float_images(root, f"depth_3d_{c}.png")])[:, None]
               for c in "xyz")
    horz = (x**2 + y**2) ** 0.5
    invalid = (horz > 1.0) | (z > 1.0) | (horz < 0)
    horz[invalid] = 0.0
    z[invalid] = 0.0
    nx, ny, nz = (np.stack(_ref_float_images(root, f"normals_{c}.png"))[:, None] for c in "xyz")
    normals = np.concatenate([(nx**2 + ny**2) ** 0.5, nz], axis=1)
    angle = np.arctan2(normals[:, 1:2], normals[:, 0:1]) / np.pi
    return np.concatenate([rgb, depth, horz, z, normals, angle], axis=1)


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------
def make_patches(n: int, seed: int = 0, odd: bool = False) -> PatchSet:
    """Random raw patches; ``odd``: arbitrary finite float32 bit patterns (sign, denormals...)."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
    if odd:
        def floats(shape: tuple[int, ...]) -> np.ndarray:
            a = rng.integers(0, 2**32, shape, dtype=np.uint32).view(np.float32)
            a[~np.isfinite(a)] = -1.5
            a.flat[:6] = [-0.0, 1e-45, -1e-45, np.finfo(np.float32).max,
                          np.finfo(np.float32).min, np.finfo(np.float32).tiny]
            return a
        depth, points, normals = (floats((n, 32, 32)), floats((n, 32, 32, 3)),
                                  floats((n, 32, 32, 3)))
    else:
        depth = rng.uniform(0.0, 12.0, (n, 32, 32)).astype(np.float32)
        points = rng.uniform(-12.0, 12.0, (n, 32, 32, 3)).astype(np.float32)
        normals = rng.normal(size=(n, 32, 32, 3)).astype(np.float32)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return PatchSet(rgb=rgb, depth=depth, points=points, normals=normals,
                    names=tuple(f"s{i}" for i in range(n)))


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and bool(
        np.array_equal(np.ascontiguousarray(a).view(np.uint8),
                       np.ascontiguousarray(b).view(np.uint8)))


def assert_same_raw(loaded: PatchSet, ref: PatchSet | dict[str, np.ndarray]) -> None:
    for name in ("rgb", "depth", "points", "normals"):
        want = ref[name] if isinstance(ref, dict) else getattr(ref, name)
        assert same_bits(getattr(loaded, name), want), name


def float_png(a: np.ndarray) -> np.ndarray:
    """As the authors' labeller: a (H, W, 1) float32 array whose dtype is set to uint8."""
    a = np.ascontiguousarray(a, dtype=np.float32)[..., None]
    a.dtype = np.uint8
    return a


@pytest.fixture
def three(tmp_path: Path) -> tuple[Path, PatchSet]:
    """A root with folder ``d`` holding three written samples 00000..00002."""
    patches = make_patches(3, seed=1)
    write_anna(tmp_path / "d", patches)
    return tmp_path, patches


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------
def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    patches = make_patches(6, odd=True)
    written = write_anna(tmp_path / "d", patches)
    assert written == [str(tmp_path / "d" / f"{i:05d}") for i in range(6)]
    files = sorted(os.listdir(tmp_path / "d"))
    assert len(files) == 6 * 8 and files[:2] == ["00000_depth.png", "00000_depth_3d_x.png"]
    loaded = load_anna(tmp_path, "d", progress=False)
    assert loaded.names == tuple(f"d/{i:05d}" for i in range(6))
    assert_same_raw(loaded, patches)


def test_authors_reading_logic_reads_our_files_identically(tmp_path: Path) -> None:
    odd = make_patches(4, seed=2, odd=True)
    write_anna(tmp_path / "odd", odd)
    assert_same_raw(odd, ref_raw(tmp_path / "odd"))

    patches = make_patches(5, seed=3)
    write_anna(tmp_path / "d", patches)
    assert_same_raw(patches, ref_raw(tmp_path / "d"))
    # Their scaling gives our network input (RGB, D, G, N, A in the same order).
    ours = load_anna(tmp_path, "d", modalities="RGB+D+G+N+A", progress=False).x
    theirs = ref_stack(tmp_path / "d")
    assert ours.shape == theirs.shape == (5, 9, 32, 32)
    assert (theirs[:, 4:6] == 0).any()  # the G mask did something
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)


def test_file_written_like_the_public_data(tmp_path: Path) -> None:
    """Files written the way the authors' labeller wrote the public patches."""
    rng = np.random.default_rng(4)
    folder = tmp_path / "wangen_sun_3_pos"
    folder.mkdir()
    rgb_float = rng.integers(0, 256, (32, 32, 3)).astype(np.float32) / 255  # R,G,B in [0, 1]
    depth = rng.uniform(-1, 9, (32, 32)).astype(np.float32)
    xyz = rng.uniform(-5, 5, (3, 32, 32)).astype(np.float32)
    nrm = rng.uniform(-1, 1, (3, 32, 32)).astype(np.float32)
    for prefix in ("1572866512.123456", "00007"):
        p = str(folder / prefix)
        assert cv2.imwrite(p + "_rgb.png", rgb_float * 255)  # float -> 8 bits, not swapped
        assert cv2.imwrite(p + "_ir.png", rgb_float[..., :1] * 255)
        assert cv2.imwrite(p + "_depth.png", float_png(depth))
        for c, a, b in zip("xyz", xyz, nrm, strict=True):
            assert cv2.imwrite(p + f"_depth_3d_{c}.png", float_png(a))
            assert cv2.imwrite(p + f"_normals_{c}.png", float_png(b))
    loaded = load_anna(tmp_path, ["wangen_sun_3_pos"], progress=False)
    assert loaded.names == ("wangen_sun_3_pos/00007", "wangen_sun_3_pos/1572866512.123456")
    want_rgb = np.rint(rgb_float * 255).astype(np.uint8)
    for i in range(2):
        assert np.array_equal(loaded.rgb[i], want_rgb)  # R,G,B as the labeller held them
        assert same_bits(loaded.depth[i], depth)
        assert same_bits(loaded.points[i], np.moveaxis(xyz, 0, -1))
        assert same_bits(loaded.normals[i], np.moveaxis(nrm, 0, -1))
    # The PNG itself stores them swapped (what a R,G,B-order decoder such as Pillow sees).
    if hasattr(cv2, "IMREAD_COLOR_RGB"):
        as_stored = cv2.imread(str(folder / "00007_rgb.png"), cv2.IMREAD_COLOR_RGB)
        assert np.array_equal(as_stored, want_rgb[..., ::-1])
    # Our writer produces the same bytes-in-pixels for the same values.
    ps = PatchSet(rgb=want_rgb[None], depth=depth[None], points=np.moveaxis(xyz, 0, -1)[None],
                  normals=np.moveaxis(nrm, 0, -1)[None], names=("a",))
    write_anna(tmp_path / "ours", ps, start=7)
    for suffix in REQUIRED_SUFFIXES:
        a = cv2.imread(str(tmp_path / "ours" / f"00007{suffix}"), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(folder / f"00007{suffix}"), cv2.IMREAD_UNCHANGED)
        assert same_bits(a, b), suffix


# --------------------------------------------------------------------------------------------
# Search, order, names, stacking
# --------------------------------------------------------------------------------------------
def test_recursive_search_order_names_and_pairing(tmp_path: Path) -> None:
    root = tmp_path / "data"
    sets = {"a": make_patches(2, seed=10), "a/b": make_patches(2, seed=11),
            "c": make_patches(1, seed=12)}
    write_anna(root / "a" / "b", sets["a/b"])
    write_anna(root / "a", sets["a"], start=5)
    write_anna(root / "c", sets["c"])
    # Ignored: IR, other files, hidden folders; a symlink loop does not hang the walk.
    (root / "a" / "b" / "00000_ir.png").write_bytes((root / "c" / "00000_rgb.png").read_bytes())
    (root / "a" / "notes.txt").write_text("not a sample")
    (root / "a" / ".hidden").mkdir()
    (root / "a" / ".hidden" / "00000_rgb.png").write_bytes(b"junk")
    os.symlink(root / "a", root / "a" / "b" / "loop")

    loaded = load_anna(root, ["c", "a"], progress=False)
    assert loaded.names == ("c/00000", "a/00005", "a/00006", "a/b/00000", "a/b/00001")
    want = PatchSet.concat([sets["c"], sets["a"], sets["a/b"]])
    assert_same_raw(loaded, want)  # every channel paired with its own sample
    # Links are followed (as the authors' os.walk does); each folder is read once.
    assert load_anna(str(root), "a/b", progress=False).names == (
        "a/b/00000", "a/b/00001", "a/b/loop/00005", "a/b/loop/00006")
    assert load_anna(root, [root / "c"], progress=False).names == ("c/00000",)

    for mods, c in (("RGB", 3), ("D", 1), ("RGB+G+N", 7)):
        x = load_anna(root, ["c", "a"], modalities=mods, progress=False).x
        assert x.shape == (5, c, 32, 32) and x.dtype == np.float32
    assert str(loaded.modalities) == "RGB+G+N"


def test_nan_and_inf_become_zero(three: tuple[Path, PatchSet]) -> None:
    root, patches = three
    bad = patches.points[1, ..., 2].copy()
    bad[0, :4] = [np.nan, np.inf, -np.inf, 7.0]
    assert cv2.imwrite(str(root / "d" / "00001_depth_3d_z.png"), float_png(bad))
    loaded = load_anna(root, "d", progress=False)
    assert loaded.points[1, 0, :4, 2].tolist() == [0.0, 0.0, 0.0, 7.0]
    assert np.isfinite(loaded.x).all()
    want = patches.points.copy()
    want[1, 0, :4, 2] = [0.0, 0.0, 0.0, 7.0]
    assert same_bits(loaded.points, want)


# --------------------------------------------------------------------------------------------
# Bad input: an InputError naming the file or folder
# --------------------------------------------------------------------------------------------
def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


BAD_FILES = {
    "garbage": ("00001_normals_y.png", lambda p: p.write_bytes(b"not a png at all"), "decode"),
    "truncated": ("00001_depth.png", _truncate, "decode"),
    "empty": ("00002_rgb.png", lambda p: p.write_bytes(b""), "decode"),
    "16-bit float file": ("00001_depth_3d_x.png",
                          lambda p: p.write_bytes(_png(np.zeros((32, 32, 4), np.uint16))),
                          "4-channel uint16"),
    "3-channel float file": ("00000_depth.png",
                             lambda p: p.write_bytes(_png(np.zeros((32, 32, 3), np.uint8))),
                             "3-channel uint8"),
    "grey colour file": ("00002_rgb.png",
                         lambda p: p.write_bytes(_png(np.zeros((32, 32), np.uint8))),
                         "1-channel"),
    "4-channel colour file": ("00001_rgb.png",
                              lambda p: p.write_bytes(_png(np.zeros((32, 32, 4), np.uint8))),
                              "4-channel"),
    "small float patch": ("00002_normals_z.png",
                          lambda p: p.write_bytes(_png(np.zeros((16, 16, 4), np.uint8))),
                          "16x16 pixels"),
    "wide colour patch": ("00000_rgb.png",
                          lambda p: p.write_bytes(_png(np.zeros((32, 48, 3), np.uint8))),
                          "48x32 pixels"),
    "missing file": ("00002_depth_3d_z.png", Path.unlink, "missing file"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_file_names_the_file(three: tuple[Path, PatchSet], case: str) -> None:
    root, _ = three
    name, spoil, words = BAD_FILES[case]
    spoil(root / "d" / name)
    with pytest.raises(InputError) as err:
        load_anna(root, "d", progress=False)
    msg = str(err.value)
    assert "\n" not in msg and name in msg and words in msg, msg
    assert err.value.path == root / "d" / name


def test_first_bad_file_in_order_is_reported(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(anna, "_CHUNK", 2)  # several chunks on several threads
    write_anna(tmp_path / "d", make_patches(12))
    for i in (11, 7, 5):
        (tmp_path / "d" / f"{i:05d}_normals_x.png").write_bytes(b"bad")
    for _ in range(3):
        with pytest.raises(InputError, match=r"00005_normals_x\.png"):
            load_anna(tmp_path, "d", progress=False, workers=4)


def test_bad_folders(three: tuple[Path, PatchSet]) -> None:
    root, _ = three
    with pytest.raises(InputError, match=r"nowhere: data root not found"):
        load_anna(root / "nowhere", "d", progress=False)
    with pytest.raises(InputError, match=r"missing: folder not found"):
        load_anna(root, ["d", "missing"], progress=False)
    with pytest.raises(InputError, match="overlap"):
        load_anna(root, ["d", "d"], progress=False)
    with pytest.raises(InputError, match="overlap"):
        load_anna(root.parent, [root.name, f"{root.name}/d"], progress=False)
    (root / "empty" / "sub").mkdir(parents=True)
    (root / "empty" / "sub" / "00000_ir.png").write_bytes(b"")
    (root / "empty" / "readme.txt").write_text("")
    with pytest.raises(InputError, match="empty: no ANNA samples"):
        load_anna(root, "empty", progress=False)
    (root / "file").write_text("")
    with pytest.raises(InputError, match="file: not a folder"):
        load_anna(root, "file", progress=False)
    with pytest.raises(InputError, match="no folders"):
        load_anna(root, [], progress=False)
    with pytest.raises(InputError, match="unknown modality"):
        load_anna(root, "d", modalities="RGB+Q", progress=False)


# --------------------------------------------------------------------------------------------
# write_anna: existing folders, atomicity
# --------------------------------------------------------------------------------------------
def test_write_into_existing_folder_only_past_its_samples(three: tuple[Path, PatchSet]) -> None:
    root, patches = three
    more = make_patches(2, seed=5)
    for start in (0, 2):
        with pytest.raises(InputError, match="up to 00002; pass start=3"):
            write_anna(root / "d", more, start=start)
    assert write_anna(root / "d", more, start=3)[-1] == str(root / "d" / "00004")
    loaded = load_anna(root, "d", progress=False)
    assert loaded.names == tuple(f"d/{i:05d}" for i in range(5))
    assert_same_raw(loaded, PatchSet.concat([patches, more]))
    assert not [n for n in os.listdir(root / "d") if n.startswith(".")]
    # An existing folder without samples can be written to; a file cannot.
    (root / "e").mkdir()
    (root / "e" / "keep.txt").write_text("x")
    write_anna(root / "e", more)
    assert len(load_anna(root, "e", progress=False)) == 2 and (root / "e" / "keep.txt").exists()
    (root / "f").write_text("")
    with pytest.raises(InputError, match="not a folder"):
        write_anna(root / "f", more)
    with pytest.raises(InputError, match="5-digit"):
        write_anna(root / "g", more, start=99_999)


def _fail_after(k: int):
    calls = itertools.count()
    real = anna._imwrite

    def imwrite(path: str, img: np.ndarray) -> None:
        if next(calls) >= k:
            raise InputError("cannot write PNG (disk full or no permission?)", path)
        real(path, img)
    return imwrite


def test_failed_write_leaves_nothing_behind(three: tuple[Path, PatchSet], monkeypatch) -> None:
    root, _ = three
    before = sorted(os.listdir(root / "d"))
    monkeypatch.setattr(anna, "_imwrite", _fail_after(13))
    with pytest.raises(InputError, match="disk full"):
        write_anna(root / "new", make_patches(4))
    assert sorted(os.listdir(root)) == ["d"]  # no folder, no temporary folder
    with pytest.raises(InputError, match="disk full"):
        write_anna(root / "d", make_patches(4), start=3)
    assert sorted(os.listdir(root / "d")) == before


def test_failed_move_is_rolled_back(three: tuple[Path, PatchSet], monkeypatch) -> None:
    root, _ = three
    before = sorted(os.listdir(root / "d"))
    calls = itertools.count()
    real = os.replace

    def replace(src, dst) -> None:
        if next(calls) == 5:
            raise OSError(28, "No space left on device")
        real(src, dst)
    monkeypatch.setattr(anna.os, "replace", replace)
    with pytest.raises(OSError):
        write_anna(root / "d", make_patches(2), start=3)
    assert sorted(os.listdir(root / "d")) == before
