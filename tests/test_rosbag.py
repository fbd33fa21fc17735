"""ROS bags in and out: bags of all three kinds written from a simulated sortie with the
rosbags writers, ingested back into sorties; results exported to bags and read back."""

from __future__ import annotations

import json
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from bags import CAM, GAP_FRAME, NS, Spec, stamp_ns, transform, write_bag, write_config
from scipy.spatial.transform import Rotation

from anomalynav.data.grid import GridGeometry, TraversabilityMap
from anomalynav.data.sortie import Sortie, read_sortie
from anomalynav.errors import InputError
from anomalynav.pipeline.extract import ExtractSettings, extract_sortie
from anomalynav.ros import messages
from anomalynav.ros.bag import BagReader, BagWriter
from anomalynav.ros.export import export_results
from anomalynav.ros.ingest import ingest_bag, interpolate_poses, load_config, pair_stamps
from anomalynav.sim import SimSettings, simulate_sortie


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Sortie:
    root = tmp_path_factory.mktemp("sim") / "sortie"
    simulate_sortie(root, SimSettings(world="site", condition="sun", frames=8, seed=0,
                                      resolution=(160, 120)), progress=False)
    return read_sortie(root)




def _rotation_deg(A: np.ndarray, B: np.ndarray) -> float:
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _check_sortie(out: Path, src: Sortie, kept: list[int], *, exact_colour: bool = True,
                  foot_atol: float = 0.0, epoch_ns: int = 0) -> Sortie:
    s = read_sortie(out)
    assert len(s) == len(kept)
    assert np.array_equal(s.K, src.K) and (s.width, s.height) == (src.width, src.height)
    assert s.meta["source"] == "rosbag" and s.meta["robot"] == {"name": "test"}
    assert s.stamps_ns.tolist() == [stamp_ns(src.stamps[i]) + epoch_ns for i in kept]
    for j, i in enumerate(kept):
        a, b = s.frame(j), src.frame(i)
        assert abs(a.stamp - b.stamp - epoch_ns / NS) < 1e-6
        if exact_colour:
            assert np.array_equal(a.rgb, b.rgb), f"frame {i}: colour differs"
        assert np.array_equal(a.depth, b.depth), f"frame {i}: depth differs"
        dt = np.linalg.norm(a.T_world_camera[:3, 3] - b.T_world_camera[:3, 3])
        assert dt < 1e-3, f"frame {i}: position off by {dt} m"
        assert _rotation_deg(a.T_world_camera, b.T_world_camera) < 0.01
    fa, fb = s.footholds, src.footholds
    order_b = np.lexsort((fb.foot, fb.stamp))
    assert len(fa) == len(fb)
    assert np.allclose(fa.stamp - epoch_ns / NS, fb.stamp[order_b], rtol=0,
                       atol=1e-6 if epoch_ns else 1e-9)
    assert fa.stamps_ns.tolist() == [stamp_ns(x) + epoch_ns for x in fb.stamp[order_b]]
    assert list(fa.foot) == list(fb.foot[order_b])
    if foot_atol:
        assert np.allclose(fa.xyz, fb.xyz[order_b], rtol=0, atol=foot_atol)
    else:
        assert np.array_equal(fa.xyz, fb.xyz[order_b]), "footholds differ"
    return s


ROUND_TRIPS = [
    Spec(fmt="ros1", colour="bgr8_padded", depth="16UC1", feet="bool",
         epoch_ns=1_600_000_000_000_000_001),  # ROS1 log times cannot precede 0
    Spec(fmt="ros2", colour="rgb8", depth="32FC1", feet="points"),
    Spec(fmt="mcap", colour="png", depth="compressedDepth", feet="points",
         epoch_ns=1_700_000_000_123_456_789),
]


@pytest.mark.parametrize("spec", ROUND_TRIPS, ids=lambda s: f"{s.fmt}-{s.colour}-{s.depth}")
def test_ingest_round_trip(spec: Spec, source: Sortie, tmp_path: Path) -> None:
    suffix = ".bag" if spec.fmt == "ros1" else ""
    bag = write_bag(tmp_path / f"log{suffix}", source, spec)
    cfg = write_config(tmp_path / "topics.yaml", spec)
    summary = ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    kept = [i for i in range(len(source)) if i != GAP_FRAME]
    assert summary["frames"] == len(kept)
    assert summary["colour_messages"] == len(source) + 1
    assert summary["depth_messages"] == len(source) + 1
    assert (summary["unpaired_colour"], summary["unpaired_depth"]) == (1, 1)
    assert summary["tf_gap_skipped"] == 1
    assert summary["footholds"] == len(source.footholds)
    s = _check_sortie(tmp_path / "out", source, kept, epoch_ns=spec.epoch_ns)
    ns = int(s.footholds.stamps_ns[0])  # footholds.csv holds the exact decimal header stamp
    row = (tmp_path / "out" / "footholds.csv").read_text().splitlines()[1]
    assert row.startswith(f"{ns // NS}.{ns % NS:09d},")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp files left"
    if spec.fmt == "mcap":  # the bare .mcap file inside the ROS2 folder reads the same
        s2 = ingest_bag(bag / "log.mcap", cfg, tmp_path / "out2", progress=False)
        assert s2["frames"] == len(kept)


def test_ingest_odometry_topic_and_force_contacts(source: Sortie, tmp_path: Path) -> None:
    spec = Spec(fmt="ros2", poses="odom", feet="wrench", foot_radius=0.025)
    bag = write_bag(tmp_path / "log", source, spec)
    cfg = write_config(tmp_path / "topics.yaml", spec)
    summary = ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    assert summary["tf_gap_skipped"] == 1
    _check_sortie(tmp_path / "out", source, [i for i in range(len(source)) if i != GAP_FRAME],
                  foot_atol=1e-12)


@pytest.mark.parametrize("feet", ["bool", "wrench"])
def test_foot_down_at_the_first_contact_sample_is_no_touchdown(feet: str, source: Sortie,
                                                                tmp_path: Path) -> None:
    """A touchdown is a rising edge that the log shows: a foot already in contact when its
    contact topic starts touched down at an unknown instant, and gives no foothold."""
    spec = Spec(fmt="ros2", feet=feet, standing=True, gap_frame=None, unpaired=False,
                epoch_ns=1_700_000_000_123_456_789)
    bag = write_bag(tmp_path / "log", source, spec)
    summary = ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), tmp_path / "out",
                         progress=False)
    assert summary["footholds"] == len(source.footholds)
    assert summary["foothold_tf_gap_skipped"] == 0
    _check_sortie(tmp_path / "out", source, list(range(len(source))), foot_atol=1e-12,
                  epoch_ns=spec.epoch_ns)


@pytest.mark.parametrize("feet", ["bool", "wrench"])
def test_contact_chatter_is_one_touchdown_per_stance(feet: str, source: Sortie,
                                                     tmp_path: Path) -> None:
    """A contact signal flickering for 2 ms at touchdown and lift-off (a force sensor at
    its threshold) gives the same footholds as a clean one, not one per flicker."""
    spec = Spec(fmt="ros2", feet=feet, chatter=True, gap_frame=None, unpaired=False)
    bag = write_bag(tmp_path / "log", source, spec)
    cfg = yaml.safe_load(write_config(tmp_path / "t.yaml", spec).read_text())
    cfg["footholds"]["frames"] = {f: "/" + name for f, name in cfg["footholds"]["frames"].items()}
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(cfg))  # ROS1-style leading '/' too
    summary = ingest_bag(bag, tmp_path / "t.yaml", tmp_path / "out", progress=False)
    assert summary["footholds"] == len(source.footholds)
    _check_sortie(tmp_path / "out", source, list(range(len(source))), foot_atol=1e-12)


@pytest.mark.parametrize("spec, needle", [
    (Spec(fmt="ros1", backstep_s=30.0), "header stamps go back by 30 s at message"),
    (Spec(fmt="ros2", depth_frame="camera_depth_optical_frame"),
     "must be registered to the colour image"),
])
def test_a_bag_that_is_not_one_walk_of_one_aligned_camera_is_refused(
        spec: Spec, needle: str, source: Sortie, tmp_path: Path) -> None:
    """Two recordings in one bag would be merged by stamp into wrong poses; depth in its
    own optical frame is not registered to the colour image."""
    bag = write_bag(tmp_path / ("log.bag" if spec.fmt == "ros1" else "log"), source, spec)
    with pytest.raises(InputError, match=needle) as info:
        ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), tmp_path / "out",
                   progress=False)
    assert str(info.value).startswith(str(bag))
    assert not (tmp_path / "out").exists()


def test_ingested_sortie_feeds_extract(source: Sortie, tmp_path: Path) -> None:
    spec = Spec(fmt="ros2", gap_frame=None, unpaired=False)
    bag = write_bag(tmp_path / "log", source, spec)
    ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), tmp_path / "in", progress=False)
    a = extract_sortie(tmp_path / "in", tmp_path / "pa", ExtractSettings(seed=0), progress=False)
    b = extract_sortie(source.root, tmp_path / "pb", ExtractSettings(seed=0), progress=False)
    assert a["counts"]["pos"] == b["counts"]["pos"] > 0


def test_every_and_max_frames(source: Sortie, tmp_path: Path) -> None:
    spec = Spec(fmt="ros2")
    bag = write_bag(tmp_path / "log", source, spec)
    cfg = write_config(tmp_path / "topics.yaml", spec)
    summary = ingest_bag(bag, cfg, tmp_path / "out", every=2, max_frames=3, progress=False)
    kept = [i for i in range(len(source)) if i != GAP_FRAME][::2][:3]
    assert summary["frames"] == 3
    s = read_sortie(tmp_path / "out")
    assert np.allclose(s.stamps, source.stamps[kept], atol=1e-9)
    with pytest.raises(InputError, match="every"):
        ingest_bag(bag, cfg, tmp_path / "o2", every=0, progress=False)


def test_pairing_tolerance(source: Sortie, tmp_path: Path) -> None:
    c = np.array([100, 200, 300, 400, 1000], dtype=np.int64)
    d = np.array([203, 99, 305, 306, 2000], dtype=np.int64)
    ci, di = pair_stamps(c, d, 5)
    assert ci.tolist() == [0, 1, 2] and di.tolist() == [1, 0, 2]  # 306 loses to 305
    ci, di = pair_stamps(c, d, 3)
    assert ci.tolist() == [0, 1] and di.tolist() == [1, 0]
    # depth 1 ms after colour, tolerance 0.5 ms: nothing pairs, and the error says so
    spec = Spec(fmt="ros2")
    bag = write_bag(tmp_path / "log", source, spec)
    cfg = write_config(tmp_path / "topics.yaml", spec, pair_tolerance=0.0005)
    with pytest.raises(InputError, match="0 paired") as e:
        ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    assert str(bag) in str(e.value)
    assert not (tmp_path / "out").exists()


def test_interpolation_and_gaps() -> None:
    times = np.array([0, 100, 250, 1000], dtype=np.int64)
    rot = Rotation.from_rotvec(np.outer([0.0, 1.0, 2.0, 3.0], [0.1, 0.2, 0.3]) / 1.0)
    t = np.array([[0, 0, 0], [1, 0, 0], [1, 3, 0], [0, 0, 0]], dtype=np.float64)
    T, ok = interpolate_poses(times, t, rot.as_quat(), np.array([40, 100, 175, 600, -1, 1001]),
                              max_gap_ns=200)
    assert ok.tolist() == [True, True, True, False, False, False]
    assert np.allclose(T[0, :3, 3], [0.4, 0, 0]) and np.allclose(T[2, :3, 3], [1, 1.5, 0])
    expect = Rotation.from_rotvec(np.array([0.1, 0.2, 0.3]) * 0.4).as_matrix()
    assert np.allclose(T[0, :3, :3], expect, atol=1e-12)
    assert np.allclose(T[1, :3, :3], rot[1].as_matrix(), atol=1e-12)
    assert np.allclose(T[3], np.eye(4))


def test_decoders() -> None:
    ts = messages.typestore("ros2")
    mm = np.array([[0, 1, 65535], [1000, 2, 3]], dtype=np.uint16)
    big = ts.types[messages.IMAGE](header=messages.header(ts, 0, "c"), height=2, width=3,
                                 encoding="16UC1", is_bigendian=1, step=8,
                                 data=np.pad(mm.astype(">u2").view(np.uint8), ((0, 0), (0, 2))
                                             ).reshape(-1))
    assert np.array_equal(messages.image_to_depth(big), mm.astype(np.float32) * np.float32(0.001))
    grey = messages.image_to_rgb(messages.image_msg(ts, 0, "c", np.array([[7, 9]], np.uint8),
                                                "mono8"))
    assert grey.shape == (1, 2, 3) and grey[0, 1].tolist() == [9, 9, 9]
    # 32FC1 compressedDepth: quantised inverse depth, depth = a / (v - b), v = 0 invalid
    a, b = 100.0 * 101.0, 1.0 - 100.0 * 101.0 / 10.0
    depth = np.array([[0.5, 2.0, 0.0]], dtype=np.float32)
    v = np.where(depth > 0, np.rint(a / np.maximum(depth, 1e-6) + b), 0).astype(np.uint16)
    _, png = cv2.imencode(".png", v)
    msg = ts.types[messages.COMPRESSED_IMAGE](
        header=messages.header(ts, 0, "c"), format="32FC1; compressedDepth png",
        data=np.frombuffer(struct.pack("<iff", 0, a, b) + png.tobytes(), np.uint8))
    got = messages.compressed_to_depth(msg)
    assert got[0, 2] == 0 and np.allclose(got[0, :2], depth[0, :2], rtol=2e-2)
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = (200, 30, 10)  # red left half: a channel swap would show
    jpeg = messages.compressed_to_rgb(messages.compressed_image_msg(ts, 0, "c", rgb, "jpeg"))
    assert np.abs(jpeg.astype(int) - rgb).mean() < 4 and jpeg[12, 4, 0] > 150
    with pytest.raises(messages.DecodeError, match="RVL"):
        messages.compressed_to_depth(ts.types[messages.COMPRESSED_IMAGE](
            header=messages.header(ts, 0, "c"), format="16UC1; compressedDepth rvl",
            data=np.zeros(40, np.uint8)))
    info = messages.camera_info(messages.camera_info_msg(messages.typestore("ros1"), 0, "/c",
                                                     np.diag([5.0, 6.0, 1.0]), 4, 3))
    assert info.K[1, 1] == 6.0 and info.frame_id == "c"


# --------------------------------------------------------------------------- bad input


def test_missing_topic_and_unknown_encoding(source: Sortie, tmp_path: Path) -> None:
    spec = Spec(fmt="ros2")
    bag = write_bag(tmp_path / "log", source, spec)
    cfg = write_config(tmp_path / "a.yaml", spec, colour="/nope/image")
    with pytest.raises(InputError, match="/nope/image") as e:
        ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    assert str(bag) in str(e.value) and "\n" not in str(e.value)
    cfg = write_config(tmp_path / "b.yaml", spec, camera_frame="no_such_frame")
    with pytest.raises(InputError, match="no_such_frame") as e:
        ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    assert str(bag) in str(e.value)
    odd = write_bag(tmp_path / "odd.bag", source, Spec(fmt="ros1", colour="yuv422"))
    with pytest.raises(InputError, match="yuv422") as e:
        ingest_bag(odd, write_config(tmp_path / "c.yaml", spec), tmp_path / "out",
                   progress=False)
    assert str(odd) in str(e.value) and "/camera/color/image_raw" in str(e.value)
    assert not (tmp_path / "out").exists()


#: What a bag cut off mid-recording says, per kind.
TRUNCATED = {"ros1": r"truncated or unindexed ROS1 bag .*`rosbag reindex`",
             "ros2": "truncated or damaged ROS2 sqlite3 bag",
             "mcap": "truncated MCAP file .*`mcap recover`"}


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_truncated_and_not_a_bag(fmt: str, source: Sortie, tmp_path: Path) -> None:
    """A bag cut at any length, or with damaged bytes, gives one clear line naming it: what
    is wrong (and the repair tool), never rosbags' raw tuples, bytes or a traceback."""
    spec = Spec(fmt=fmt)
    cfg = write_config(tmp_path / "t.yaml", spec)
    bag = write_bag(tmp_path / ("log.bag" if fmt == "ros1" else "log"), source, spec)
    target = bag if fmt == "ros1" else bag / ("log.db3" if fmt == "ros2" else "log.mcap")
    data = target.read_bytes()
    flipped = [data[:k] + bytes(b ^ 0xFF for b in data[k:k + 4]) + data[k + 4:]
               for k in (10, 14, 20, 30, len(data) // 2, len(data) - 20)]
    cuts = [data[:k] for k in (0, 1, 13, 40, 5000, len(data) // 3, len(data) - 30)]
    for damaged in [*cuts, *flipped]:
        target.write_bytes(damaged)
        try:  # a flip inside image data may pass unnoticed: the frame just looks different
            ingest_bag(bag, cfg, tmp_path / "out", progress=False)
        except InputError as exc:
            text = str(exc)
            assert text.startswith(f"{bag}: ") and "\n" not in text and len(text) < 400, text
            assert not any(s in text for s in ("('", "\\x", "b'", 'b"')), text
        shutil.rmtree(tmp_path / "out", ignore_errors=True)
    target.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(InputError, match=TRUNCATED[fmt]):
        ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    if fmt != "ros1":  # a recording cut off before metadata.yaml was written
        (bag / "metadata.yaml").unlink()
        with pytest.raises(InputError, match=r"metadata\.yaml"):
            ingest_bag(bag, cfg, tmp_path / "out", progress=False)
    fake = tmp_path / ("fake.bag" if fmt == "ros1" else "fake.mcap")
    fake.write_text("not a bag\n")
    with pytest.raises(InputError, match="not a readable bag") as e:
        ingest_bag(fake, cfg, tmp_path / "out", progress=False)
    assert str(fake) in str(e.value)
    with pytest.raises(InputError, match="no such bag"):
        ingest_bag(tmp_path / "missing.bag", cfg, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


_BASE = "colour: /a\ndepth: /b\ncamera_info: /c\nodom_frame: odom\n"


@pytest.mark.parametrize("text, match", [
    ("colour: [unclosed\n", "not valid YAML"),
    ("colour: /a\ndepth: /b\ncamera_info: /c\nodom_frame: odom\nspeed: 3\n", "unknown key"),
    ("colour: /a\ndepth: /b\ncamera_info: /c\n", "missing odom_frame"),
    ("colour: /a\ndepth: /b\ncamera_info: /c\nodom_frame: odom\npair_tolerance: soon\n",
     "pair_tolerance must be a float"),
    ("colour: /a\ndepth: /b\ncamera_info: /c\nodom_frame: odom\nposes: {source: gps}\n",
     "poses.source"),
    ("colour: /a\ndepth: /b\ncamera_info: /c\nodom_frame: odom\n"
     "footholds: {source: contacts, frames: {LF: LF_FOOT}}\n", "same feet"),
    ("- just\n- a list\n", "mapping"),
    # hostile files: each must fail fast with one line, never a traceback or a hang
    (_BASE + "robot: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested deeper"),
    (_BASE + "robot:\n" + "".join(" " * i + f"k{i}:\n" for i in range(1, 200)),
     "nested deeper"),
    (_BASE + "robot: {a: '" + "x" * 300_000 + "'}\n", "larger than"),
    ("a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"b{i}: &b{i} [{', '.join(['*' + ('a' if i == 0 else f'b{i - 1}')] * 9)}]\n"
        for i in range(9)), "alias bomb"),
    (_BASE + "robot: &r {me: *r}\n", "alias bomb"),
    (_BASE + "pair_tolerance: " + "9" * 5000 + "\n", "not valid YAML"),
    (_BASE + "pair_tolerance: " + "9" * 4000 + "\n", "out of range"),
    (_BASE + "robot: {n: 0x" + "f" * 5000 + "}\n", "out of range"),
    (_BASE + "pair_tolerance: 1.0e+300\n", "pair_tolerance must be > 0 and at most 3600"),
    (_BASE + "poses: {max_gap: 1.0e+300}\n", "poses.max_gap must be > 0 and at most 3600"),
    (_BASE + "robot: {built: 2024-02-30}\n", "not valid YAML"),
    (_BASE + "robot: {mass: .nan}\n", "robot must hold only JSON values"),
    (_BASE + "robot: {built: 2024-02-03}\n", "robot must hold only JSON values"),
    (_BASE + "poses: 0\n", "poses must be a mapping"),
    (_BASE + "poses: {source: topic, topic: /o, extrinsic: {translation: [0, 0, 1e999]}}\n",
     "translation must be a list of 3 numbers"),
    ("colour: /a\ndepth: {topic: ' '}\ncamera_info: /c\nodom_frame: odom\n",
     "depth.topic must be a topic name"),
    (_BASE.encode("utf-16"), "not UTF-8"),
], ids=lambda v: v if isinstance(v, str) and len(v) < 40 else "")
def test_bad_config(text: str | bytes, match: str, source: Sortie, tmp_path: Path) -> None:
    cfg = tmp_path / "bad.yaml"
    if isinstance(text, bytes):
        cfg.write_bytes(text)
    else:
        cfg.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        ingest_bag(tmp_path / "any.bag", cfg, tmp_path / "out", progress=False)
    assert str(cfg) in str(e.value) and "\n" not in str(e.value)


def _write_slow_bag(path: Path, frames: int, width: int, height: int) -> None:
    """A ROS2 bag whose ingest takes seconds: noise images (slow to PNG-encode), TF poses."""
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0, width / 2], [0, 200.0, height / 2], [0, 0, 1]])
    with BagWriter(path, "ros2") as bag:
        ts = bag.ts
        for i in range(frames):
            stamp = NS + i * NS // 10
            bag.write("/camera/color/camera_info", stamp,
                      messages.camera_info_msg(ts, stamp, CAM, K, width, height))
            bag.write("/camera/color/image_raw", stamp, messages.image_msg(
                ts, stamp, CAM, rng.integers(0, 256, (height, width, 3), np.uint8), "rgb8"))
            bag.write("/camera/depth/image_raw", stamp, messages.image_msg(
                ts, stamp, CAM, rng.integers(300, 9000, (height, width), np.uint16), "16UC1"))
            bag.write("/tf", stamp, messages.tf_msg(ts, [transform("odom", CAM, stamp, np.eye(4))]))


def test_sigterm_mid_ingest_leaves_nothing(tmp_path: Path) -> None:
    """SIGTERM while frames are being written (writer thread and PNG pool busy) ends the
    command with a non-zero status, no sortie and no hidden temporary folder."""
    bag = tmp_path / "log"
    _write_slow_bag(bag, frames=120, width=320, height=240)
    cfg = write_config(tmp_path / "t.yaml", Spec(fmt="ros2"), footholds={"source": "none"})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "anomalynav.apps.cli", "ingest", str(bag),
                             "--config", str(cfg), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".out.*/frames/*_rgb.png")):  # the second pass is on
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "ingest never started writing frames"
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode != 0, err
    assert "Traceback" not in err, err
    assert not out.exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def test_refuses_to_replace_a_non_sortie(source: Sortie, tmp_path: Path) -> None:
    spec = Spec(fmt="ros2")
    bag = write_bag(tmp_path / "log", source, spec)
    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a sortie"):
        ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), out, progress=False)
    assert (out / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("entry, value, needle", [((0, 1), 3.0, "without skew"),
                                                   ((0, 2), 1e4, "principal point")])
def test_camera_info_that_no_sortie_holds_is_refused(entry: tuple[int, int], value: float,
                                                      needle: str, source: Sortie,
                                                      tmp_path: Path) -> None:
    """A CameraInfo that read_sortie would refuse is refused at ingest, naming the bag."""
    import dataclasses

    K = source.K.copy()
    K[entry] = value
    spec = Spec(fmt="ros2")
    bag = write_bag(tmp_path / "log", dataclasses.replace(source, K=K), spec)
    with pytest.raises(InputError, match=needle) as info:
        ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), tmp_path / "out",
                   progress=False)
    assert str(info.value).startswith(str(bag))
    assert not (tmp_path / "out").exists()


def test_a_distorting_lens_gives_the_sortie_the_rectified_intrinsics(source: Sortie,
                                                                     tmp_path: Path) -> None:
    """CameraInfo's K is the raw image's; with distortion the rectified images (image_rect)
    are described by P, which the sortie takes. Without a P the ingest refuses the bag."""
    spec = Spec(fmt="ros1", lens="rectified")
    bag = write_bag(tmp_path / "log.bag", source, spec)
    summary = ingest_bag(bag, write_config(tmp_path / "t.yaml", spec), tmp_path / "out",
                         progress=False)
    kept = [i for i in range(len(source)) if i != GAP_FRAME]
    s = _check_sortie(tmp_path / "out", source, kept)  # K equal to the images' own
    assert s.meta["camera"]["distortion"] == {"model": "none", "coeffs": []}
    assert s.meta["camera"]["raw_distortion"]["coeffs"][0] == -0.3
    assert any("from its P" in w for w in summary["warnings"])
    spec = Spec(fmt="ros2", lens="no_projection")
    bag = write_bag(tmp_path / "log2", source, spec)
    with pytest.raises(InputError, match="no rectified projection P") as info:
        ingest_bag(bag, write_config(tmp_path / "t2.yaml", spec), tmp_path / "out2",
                   progress=False)
    assert str(info.value).startswith(str(bag))
    assert not (tmp_path / "out2").exists()


# --------------------------------------------------------------------------- export


def _read_back(path: Path) -> dict[str, list[tuple[int, object]]]:
    got: dict[str, list[tuple[int, object]]] = {}
    with BagReader(path) as bag:
        for topic, _, log_ns, msg in bag.messages(bag.topics):
            got.setdefault(topic, []).append((log_ns, msg))
    return got


@pytest.mark.parametrize("fmt, name", [("ros1", "res.bag"), ("ros2", "res"), ("mcap", "res"),
                                       ("mcap", "res.mcap")])
def test_export_reads_back(fmt: str, name: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    stamps = [1_700_000_000_123_456_789 + k * 33_000_000 for k in range(3)]
    masks = [rng.normal(size=(12, 16)).astype(np.float32) for _ in stamps]
    masks[1][2:4, 5] = np.nan
    overlays = [rng.integers(0, 256, (12, 16, 3), dtype=np.uint8) for _ in stamps]
    prob = rng.random((5, 7)).astype(np.float32)
    prob[0, 1] = prob[3, 2] = np.nan
    count = rng.integers(0, 9, (5, 7))
    count[np.isnan(prob)] = 0
    grid = TraversabilityMap(prob=prob, count=count,
                             grid=GridGeometry((-1.5, 2.0), 0.1, (5, 7)), frame_id="odom")
    out = export_results(tmp_path / name, fmt=fmt, frame_id=CAM,
                         masks=list(zip(stamps, masks, strict=True)),
                         overlays=list(zip(stamps, overlays, strict=True)), grid=grid,
                         grid_stamp_ns=stamps[-1])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp files left"
    got = _read_back(out)
    for topic, expect in (("/anomalynav/anomaly_score", masks),
                          ("/anomalynav/overlay", overlays)):
        assert [s for s, _ in got[topic]] == stamps
        for (_, msg), e in zip(got[topic], expect, strict=True):
            assert messages.header_stamp(msg) in stamps and msg.header.frame_id == CAM
            assert np.array_equal(messages.image_to_array(msg), e, equal_nan=True)
    (_, occ_msg), = got["/anomalynav/traversability_grid"]
    occ, res, origin = messages.occupancy_grid_to_arrays(occ_msg)
    expect_occ = grid.cost_percent()
    assert np.array_equal(occ, expect_occ) and np.isclose(res, 0.1) and origin == (-1.5, 2.0)
    assert int(occ_msg.data[0]) == expect_occ[0, 0]  # row-major from cell (0, 0) at origin
    assert occ[0, 1] == -1 and expect_occ[2, 3] == round(100 * (1 - float(prob[2, 3])))
    (_, gm), = got["/anomalynav/grid_map"]
    layers, res, origin = messages.grid_map_to_arrays(gm)
    assert res == 0.1 and np.allclose(origin, (-1.5, 2.0))
    assert np.array_equal(layers["traversability"], prob, equal_nan=True)
    assert np.array_equal(layers["observation_count"], count.astype(np.float32))
    # grid_map conventions checked on the raw message: column-major, index (0, 0) at
    # max x / max y, pose = map centre
    data = np.asarray(gm.data[0].data)
    assert gm.data[0].layout.dim[0].label == "column_index"
    assert data[0] == prob[4, 6] and data[1] == prob[4, 5] and data[7] == prob[3, 6]
    assert np.isclose(gm.info.pose.position.x, -1.5 + 0.35)
    assert np.isclose(gm.info.pose.position.y, 2.0 + 0.25)
    frame = gm.info.header.frame_id if fmt == "ros1" else gm.header.frame_id
    assert frame == "odom"
    with pytest.raises(InputError, match="exists"):
        export_results(out, fmt=fmt, frame_id=CAM, masks=[(stamps[0], masks[0])])


def test_example_configs_parse() -> None:
    root = Path(__file__).resolve().parents[1] / "examples"
    anymal = load_config(root / "topics_anymal.yaml")
    assert anymal.poses.source == "tf" and anymal.footholds.source == "contacts"
    assert set(anymal.footholds.frames) == {"LF", "RF", "LH", "RH"}
    rs = load_config(root / "topics_realsense.yaml")
    assert rs.poses.source == "topic" and rs.poses.extrinsic is not None
    # the optical axis (z) of the mounted camera looks forward and 20 deg down
    z = rs.poses.extrinsic[:3, 2]
    assert np.allclose(z, [np.cos(np.radians(20)), 0, -np.sin(np.radians(20))])


def test_export_accepts_a_map_object_without_stamp(tmp_path: Path) -> None:
    prob = np.array([[0.0, 1.0, np.nan], [0.25, 0.5, 0.75]], dtype=np.float32)
    tmap = TraversabilityMap(prob=prob, count=np.array([[1, 2, 0], [3, 4, 5]], np.int32),
                             grid=GridGeometry((1.0, -2.0), 0.05, (2, 3)), frame_id="odom")
    mask = (7_000_000_123, np.zeros((4, 5), np.float32))
    out = export_results(tmp_path / "r.bag", fmt="ros1", frame_id=CAM, masks=[mask],
                         grid=tmap)
    (stamp, occ_msg), = _read_back(out)["/anomalynav/traversability_grid"]
    assert stamp == mask[0] == messages.header_stamp(occ_msg)
    occ, _, _ = messages.occupancy_grid_to_arrays(occ_msg)
    assert occ.tolist() == [[100, 0, -1], [75, 50, 25]]
    with pytest.raises(ValueError, match="stamp"):
        export_results(tmp_path / "r2.bag", fmt="ros1", frame_id=CAM, grid=tmap)
    assert not (tmp_path / "r2.bag").exists()


def test_pipeline_on_an_ingested_log_and_export_back(source: Sortie, tmp_path: Path) -> None:
    """Acceptance (issue 7): bag -> ingest -> extract -> train -> infer + map -> export, all
    through the CLI; the exported masks, overlays and map read back identical, stamped with
    the input images' exact (epoch-scale) header stamps, in the input's frames."""
    from anomalynav.apps.cli import main
    from anomalynav.data.artifacts import load_map, read_infer

    spec = Spec(fmt="ros2", gap_frame=None, unpaired=False, epoch_ns=1_700_000_000_987_654_321)
    bag = write_bag(tmp_path / "log", source, spec)
    t = tmp_path
    steps = [["ingest", str(bag), "--config", str(write_config(t / "t.yaml", spec)),
              "--out", str(t / "in")],
             ["extract", str(t / "in"), "--out", str(t / "patches")],
             ["train", str(t / "patches"), "--train", "pos", "--method", "svdd-hard",
              "--modalities", "D", "--epochs", "1", "--out", str(t / "run")],
             ["infer", str(t / "run"), str(t / "in"), "--out", str(t / "infer")],
             ["map", str(t / "run"), str(t / "in"), "--out", str(t / "map")],
             ["export", str(t / "infer"), str(t / "map"), "--to", str(t / "res.mcap")],
             ["export", str(t / "map"), "--to", str(t / "map.bag")]]
    for argv in steps:
        assert main([*argv, "--no-progress"]) == 0, argv
    image_stamps = [stamp_ns(s) + spec.epoch_ns for s in source.stamps]
    scores = dict(read_infer(t / "infer").score_maps(read_sortie(t / "in")))
    tmap = load_map(t / "map")
    assert tmap.frame_id == "odom" and tmap.known.any()
    expect_occ = tmap.cost_percent()

    got = _read_back(t / "res.mcap")
    masks = got["/anomalynav/anomaly_score"]
    assert [s for s, _ in masks] == image_stamps
    for (stamp, msg), (frame, expect) in zip(masks, sorted(scores.items()), strict=True):
        assert messages.header_stamp(msg) == stamp and msg.header.frame_id == CAM
        assert np.array_equal(messages.image_to_array(msg), expect, equal_nan=True), frame
    overlays = got["/anomalynav/overlay"]
    assert [s for s, _ in overlays] == image_stamps
    png = cv2.imread(str(t / "infer" / "overlays" / "000002.png"), cv2.IMREAD_COLOR)
    assert np.array_equal(messages.image_to_array(overlays[2][1]),
                          cv2.cvtColor(png, cv2.COLOR_BGR2RGB))
    for bag_path in (t / "res.mcap", t / "map.bag"):  # with the masks, and the map alone
        grid = _read_back(bag_path)
        (s_occ, occ_msg), = grid["/anomalynav/traversability_grid"]
        occ, res, origin = messages.occupancy_grid_to_arrays(occ_msg)
        assert np.array_equal(occ, expect_occ) and np.isclose(res, tmap.resolution)
        assert np.allclose(origin, tmap.origin)
        assert s_occ == messages.header_stamp(occ_msg) == image_stamps[-1]
        (_, gm), = grid["/anomalynav/grid_map"]
        layers, _, _ = messages.grid_map_to_arrays(gm)
        assert np.array_equal(layers["traversability"], tmap.prob, equal_nan=True)
        assert np.array_equal(layers["observation_count"], tmap.count.astype(np.float32))


def test_export_cli_errors(source: Sortie, tmp_path: Path, capsys: pytest.CaptureFixture
                           ) -> None:
    from anomalynav.apps.cli import main

    (tmp_path / "junk").mkdir()
    cases = [
        (["export", str(tmp_path / "junk"), "--to", str(tmp_path / "a.bag")],
         "not an infer output"),
        (["export", str(tmp_path / "junk"), "--to", str(tmp_path / "a"), "--format", "ros3"],
         "unknown --format"),
    ]
    from anomalynav.pipeline.mapping import save_map

    infer = tmp_path / "infer"
    infer.mkdir()
    (infer / "infer.json").write_text(json.dumps({"format": "anomalynav.infer",
                                                  "sortie": str(source.root)}))
    other = TraversabilityMap(prob=np.full((2, 3), 0.5, np.float32),
                              count=np.ones((2, 3), np.int32),
                              grid=GridGeometry((0.0, 0.0), 0.1, (2, 3)),
                              meta={"sortie": str(tmp_path / "other")})
    save_map(other, tmp_path / "map")
    cases.append((["export", str(infer), str(tmp_path / "map"), "--to", str(tmp_path / "a.bag")],
                  "export results of one sortie together"))
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert not (tmp_path / "a.bag").exists() and not (tmp_path / "a").exists()
