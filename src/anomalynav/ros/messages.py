"""The one ROS message converter: ROS messages <-> numpy arrays, and the typestores.

Everything that knows what a ROS message looks like lives here; the rest of the package
sees plain arrays. Bags themselves are read and written by ``anomalynav.ros.bag``. Messages
are rosbags dataclasses (no ROS installation); FACTS.md §6 has the facts this relies on.

Conventions of the arrays (see ``docs/design.md``):

- stamps: int nanoseconds (``header.stamp``; the bag's log time is not used for syncing);
- colour: (H, W, 3) uint8 R,G,B;
- depth: (H, W) float32 z-depth in metres, 0 = invalid (never NaN);
- transforms: translation (3,) metres and quaternion (4,) in ROS order x, y, z, w;
- frame ids without a leading ``/`` (tf2 ignores it).

The decoders read fields by name, so they work for the classes of any typestore (ROS1 and
ROS2 spell some fields differently, e.g. CameraInfo ``K``/``k``: both are read).
"""
from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from anomalynav.pngfile import damaged_png

# Message type names as rosbags spells them (ROS1 bags are normalised to the same names).
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_MESSAGE_OLD = "tf/msg/tfMessage"  # ROS1 bags from before tf2
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
BOOL = "std_msgs/msg/Bool"
FLOAT32 = "std_msgs/msg/Float32"
FLOAT64 = "std_msgs/msg/Float64"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
GRID_MAP = "grid_map_msgs/msg/GridMap"

TF_TYPES = (TF_MESSAGE, TF_MESSAGE_OLD)
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TRANSFORM_STAMPED)
CONTACT_TYPES = (BOOL, FLOAT32, FLOAT64, WRENCH_STAMPED)
COLOUR_TYPES = (IMAGE, COMPRESSED_IMAGE)
DEPTH_TYPES = (IMAGE, COMPRESSED_IMAGE)

#: Colour encodings of sensor_msgs/Image: numpy dtype, channels.
COLOUR_ENCODINGS: dict[str, tuple[type, int]] = {
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4), "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1),
}
#: Depth encodings of sensor_msgs/Image: numpy dtype, channels.
DEPTH_ENCODINGS: dict[str, tuple[type, int]] = {
    "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1),
}

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")  # format enum, depthParam[2]: 12 bytes

# Definitions missing from the rosbags stores. tf2_msgs is absent from ROS1_NOETIC;
# grid_map_msgs from all stores (ANYbotics/grid_map: ROS1 has the header in GridMapInfo,
# ROS2 moved it to GridMap).
_TF2_MSGS = {"tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms"}
_GRID_MAP_ROS1 = {
    "grid_map_msgs/msg/GridMapInfo":
        "std_msgs/Header header\nfloat64 resolution\nfloat64 length_x\nfloat64 length_y\n"
        "geometry_msgs/Pose pose",
    "grid_map_msgs/msg/GridMap":
        "grid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
        "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index",
}
_GRID_MAP_ROS2 = {
    "grid_map_msgs/msg/GridMapInfo":
        "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose",
    "grid_map_msgs/msg/GridMap":
        "std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\n"
        "string[] basic_layers\nstd_msgs/Float32MultiArray[] data\n"
        "uint16 outer_start_index\nuint16 inner_start_index",
}


class DecodeError(ValueError):
    """A message that cannot be turned into arrays (unknown encoding, bad size, ...)."""


def typestore(ros: Literal["ros1", "ros2"]) -> Typestore:
    """A rosbags typestore for writing: ROS1 Noetic or ROS2 Humble, plus tf2_msgs (ROS1)
    and grid_map_msgs (both) registered from their message definitions."""
    if ros == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        defs = {**_TF2_MSGS, **_GRID_MAP_ROS1}
    elif ros == "ros2":
        ts = get_typestore(Stores.ROS2_HUMBLE)
        defs = dict(_GRID_MAP_ROS2)
    else:
        raise ValueError(f"ros must be 'ros1' or 'ros2', not {ros!r}")
    types: dict[str, Any] = {}
    for name, text in defs.items():
        if name not in ts.types:
            types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def is_ros1(ts: Typestore) -> bool:
    """Whether a typestore holds ROS1 messages (its Header has ``seq``)."""
    return "seq" in ts.types["std_msgs/msg/Header"].__dataclass_fields__


# --------------------------------------------------------------------------- decoding


def frame_id(name: str) -> str:
    """A frame id without the leading ``/`` that ROS1 tolerates."""
    return str(name).strip().lstrip("/")


def stamp_ns(time: Any) -> int:
    """builtin_interfaces/Time (``sec``, ``nanosec``) -> int nanoseconds."""
    return int(time.sec) * 1_000_000_000 + int(time.nanosec)


def header_stamp(msg: Any) -> int:
    """``msg.header.stamp`` in int nanoseconds."""
    return stamp_ns(msg.header.stamp)


def _bytes(data: Any) -> np.ndarray:
    """A message's uint8[] field (numpy array, bytes or list) -> (N,) uint8 array."""
    if isinstance(data, bytes | bytearray | memoryview):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8).reshape(-1)


def _pixels(msg: Any, table: dict[str, tuple[type, int]]) -> np.ndarray:
    """Raw pixels of a sensor_msgs/Image: (H, W) or (H, W, C) in the encoding's dtype.

    Rows are read with ``step`` (which may include padding); big-endian data is swapped.
    """
    enc = str(msg.encoding)
    if enc not in table:
        raise DecodeError(f"unknown image encoding {enc!r} (supported: {', '.join(table)})")
    dtype, channels = table[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row = w * channels * itemsize
    if h <= 0 or w <= 0:
        raise DecodeError(f"empty image ({w}x{h})")
    if step < row:
        raise DecodeError(f"step {step} is smaller than a row ({row} bytes)")
    buf = _bytes(msg.data)
    if buf.size < step * (h - 1) + row:
        raise DecodeError(f"image data has {buf.size} bytes, {w}x{h} {enc} needs {step * h}")
    if buf.size < step * h:  # the last row's padding may be missing
        buf = np.concatenate([buf, np.zeros(step * h - buf.size, np.uint8)])
    rows = buf[: step * h].reshape(h, step)[:, :row]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    px = np.ascontiguousarray(rows).view(dt).astype(dtype, copy=False)
    return px.reshape(h, w, channels) if channels > 1 else px.reshape(h, w)


def image_to_array(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> its pixels as they are: (H, W) or (H, W, C) in the encoding's
    dtype (uint8, uint16 or float32; NaN kept), for any encoding this module knows."""
    return _pixels(msg, {**COLOUR_ENCODINGS, **DEPTH_ENCODINGS}).copy()


def image_to_rgb(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) -> (H, W, 3) uint8 R,G,B."""
    px = _pixels(msg, COLOUR_ENCODINGS)
    enc = str(msg.encoding)
    if enc == "rgb8":
        return px if px.flags.owndata else px.copy()
    if enc == "bgr8":
        return np.ascontiguousarray(px[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(px[..., :3])
    if enc == "bgra8":
        return np.ascontiguousarray(px[..., 2::-1])
    return np.repeat(px[..., None], 3, axis=2)  # mono8, 8UC1


def compressed_to_rgb(msg: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg or png colour / mono) -> (H, W, 3) uint8 R,G,B."""
    fmt = str(msg.format)
    if "compresseddepth" in fmt.lower():
        raise DecodeError(f"compressed format {fmt!r} is depth, not colour")
    data = _bytes(msg.data)
    if damaged_png(data):
        raise DecodeError(f"damaged PNG data (format {fmt!r})")
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if bgr is None:
        raise DecodeError(f"cannot decode compressed image (format {fmt!r})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def colour_to_rgb(msg: Any, msgtype: str) -> np.ndarray:
    """A colour Image or CompressedImage -> (H, W, 3) uint8 R,G,B."""
    if msgtype == IMAGE:
        return image_to_rgb(msg)
    if msgtype == COMPRESSED_IMAGE:
        return compressed_to_rgb(msg)
    raise DecodeError(f"{msgtype} is not an image type")


def _metres(units: np.ndarray, scale: float) -> np.ndarray:
    """uint16 depth units -> float32 metres (0 stays 0 = invalid)."""
    return units.astype(np.float32) * np.float32(scale)


def _clean_metres(m: np.ndarray) -> np.ndarray:
    """float depth in metres with NaN/Inf/<= 0 invalid -> float32, 0 = invalid."""
    m = np.asarray(m, dtype=np.float32)
    return np.where(np.isfinite(m) & (m > 0), m, np.float32(0.0)).astype(np.float32)


def image_to_depth(msg: Any, scale: float = 0.001) -> np.ndarray:
    """sensor_msgs/Image depth -> (H, W) float32 z-depth in metres, 0 = invalid.

    16UC1 / mono16: units of ``scale`` metres (0.001: millimetres, as realsense2_camera
    publishes), 0 invalid. 32FC1: metres, NaN / Inf / <= 0 invalid (REP 118).
    """
    px = _pixels(msg, DEPTH_ENCODINGS)
    if px.dtype == np.uint16:
        return _metres(px, scale)
    return _clean_metres(px)


def compressed_to_depth(msg: Any, scale: float = 0.001) -> np.ndarray:
    """sensor_msgs/CompressedImage depth -> (H, W) float32 metres, 0 = invalid.

    The compressed_depth_image_transport variant (format ``"16UC1; compressedDepth png"``,
    ``"32FC1; compressedDepth png"`` or the older ``"...; compressedDepth"``): a 12-byte
    header (int32 format, float32 depthParam[2]) then a 16-bit PNG. 16UC1: the PNG holds the
    depth units; 32FC1: quantised inverse depth, ``depth = a / (v - b)``, v = 0 invalid.
    A plain 16-bit PNG (``"16UC1; png compressed"``) is read as depth units too.
    RVL compression is not supported.
    """
    fmt = str(msg.format)
    raw = str(fmt.split(";", 1)[0]).strip() if ";" in fmt else "16UC1"
    data = _bytes(msg.data)
    low = fmt.lower()
    if "rvl" in low:
        raise DecodeError(f"compressed depth format {fmt!r} (RVL) is not supported; use png")
    params = (0, 0.0, 0.0)
    if "compresseddepth" in low:
        if data.size < _COMPRESSED_DEPTH_HEADER.size + len(_PNG_MAGIC):
            raise DecodeError(f"compressedDepth data too short ({data.size} bytes)")
        params = _COMPRESSED_DEPTH_HEADER.unpack(data[:12].tobytes())
        data = data[12:]
    elif data[:8].tobytes() != _PNG_MAGIC:
        raise DecodeError(f"unknown compressed depth format {fmt!r} (expected compressedDepth "
                          "png or a 16-bit png)")
    if damaged_png(data):
        raise DecodeError(f"damaged PNG data (format {fmt!r})")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise DecodeError(f"cannot decode a 16-bit depth PNG (format {fmt!r})")
    if raw in ("16UC1", "mono16"):
        return _metres(img, scale)
    if raw == "32FC1":
        _, a, b = params
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.float32(a) / (img.astype(np.float32) - np.float32(b))
        return _clean_metres(np.where(img > 0, m, np.float32(0.0)))
    raise DecodeError(f"unknown compressed depth encoding {raw!r} in format {fmt!r}")


def depth_to_metres(msg: Any, msgtype: str, scale: float = 0.001) -> np.ndarray:
    """A depth Image or CompressedImage -> (H, W) float32 metres, 0 = invalid."""
    if msgtype == IMAGE:
        return image_to_depth(msg, scale)
    if msgtype == COMPRESSED_IMAGE:
        return compressed_to_depth(msg, scale)
    raise DecodeError(f"{msgtype} is not an image type")


@dataclass(frozen=True)
class CameraInfo:
    """Intrinsics from sensor_msgs/CameraInfo, for rectified images.

    Attributes:
        K: (3, 3) float64 camera matrix (pixels) of the rectified image: the message's K
            when it has no distortion, else the left 3x3 of its projection P (by the
            message's definition K describes the raw, distorted image and P the rectified
            one; they differ whenever D is non-zero).
        D: (N,) float64 distortion coefficients of ``distortion_model`` (the raw image's).
        width, height: image size in pixels.
        frame_id: the optical frame the message names.
        from_projection: True when ``K`` was taken from P.
    """

    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    width: int
    height: int
    frame_id: str
    from_projection: bool = False


def _field(msg: Any, name: str, default: Any = None) -> Any:
    """A CameraInfo field by its ROS2 (lower-case) or ROS1 (upper-case) name."""
    value = getattr(msg, name.lower(), None)
    return getattr(msg, name.upper(), default) if value is None else value


def _calibrated(K: np.ndarray) -> bool:
    return bool(np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1)


def camera_info(msg: Any) -> CameraInfo:
    """sensor_msgs/CameraInfo (ROS1 ``K``/``D``/``P`` or ROS2 ``k``/``d``/``p``) ->
    CameraInfo; DecodeError for a matrix that is no calibration, or for distortion without
    a rectified projection P."""
    K = np.asarray(_field(msg, "k"), dtype=np.float64).reshape(-1)
    D = np.asarray(_field(msg, "d", []), dtype=np.float64).reshape(-1)
    if K.size != 9:
        raise DecodeError(f"CameraInfo K has {K.size} entries, expected 9")
    K = K.reshape(3, 3)
    if not _calibrated(K):
        raise DecodeError("CameraInfo K is not a calibrated camera matrix (fx, fy > 0)")
    distorted = bool(D.size and np.abs(D).max() > 0)
    if distorted:
        P = np.asarray(_field(msg, "p", []), dtype=np.float64).reshape(-1)
        if P.size != 12 or not _calibrated(P.reshape(3, 4)[:, :3]):
            raise DecodeError("CameraInfo has non-zero distortion D but no rectified "
                              "projection P; rectify the images (image_proc) and record "
                              "image_rect with its camera_info")
        K = P.reshape(3, 4)[:, :3].copy()
    return CameraInfo(K=K, D=D, distortion_model=str(msg.distortion_model),
                      width=int(msg.width), height=int(msg.height),
                      frame_id=frame_id(msg.header.frame_id), from_projection=distorted)


@dataclass(frozen=True)
class Transform:
    """One stamped transform ``T_parent_child``: p_parent = R(q) p_child + t.

    Attributes:
        parent, child: frame ids.
        stamp: int nanoseconds.
        t: (3,) float64 translation (m).
        q: (4,) float64 rotation quaternion x, y, z, w.
    """

    parent: str
    child: str
    stamp: int
    t: np.ndarray
    q: np.ndarray


def _xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _xyzw(q: Any) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], dtype=np.float64)


def _transform(msg: Any) -> Transform:
    """geometry_msgs/TransformStamped -> Transform."""
    return Transform(frame_id(msg.header.frame_id), frame_id(msg.child_frame_id),
                     header_stamp(msg), _xyz(msg.transform.translation),
                     _xyzw(msg.transform.rotation))


def tf_transforms(msg: Any) -> list[Transform]:
    """tf2_msgs/TFMessage -> its transforms."""
    return [_transform(t) for t in msg.transforms]


def pose_of(msg: Any, msgtype: str) -> Transform:
    """Odometry / PoseStamped / PoseWithCovarianceStamped / TransformStamped -> Transform.

    The parent is ``header.frame_id``; the child is ``child_frame_id`` where the message has
    one (Odometry, TransformStamped), else ``""``.
    """
    if msgtype == TRANSFORM_STAMPED:
        return _transform(msg)
    if msgtype == ODOMETRY:
        pose, child = msg.pose.pose, frame_id(msg.child_frame_id)
    elif msgtype == POSE_COV_STAMPED:
        pose, child = msg.pose.pose, ""
    elif msgtype == POSE_STAMPED:
        pose, child = msg.pose, ""
    else:
        raise DecodeError(f"{msgtype} is not a pose type ({', '.join(POSE_TYPES)})")
    return Transform(frame_id(msg.header.frame_id), child, header_stamp(msg),
                     _xyz(pose.position), _xyzw(pose.orientation))


def point_of(msg: Any) -> tuple[int, str, np.ndarray]:
    """geometry_msgs/PointStamped -> (stamp ns, frame id, (3,) float64 point in metres)."""
    return header_stamp(msg), frame_id(msg.header.frame_id), _xyz(msg.point)


def contact_value(msg: Any, msgtype: str) -> tuple[int | None, float]:
    """A contact message -> (header stamp ns or None when it has no header, value).

    std_msgs/Bool: 1.0 / 0.0; std_msgs/Float32 / Float64: the number (e.g. a force, N);
    geometry_msgs/WrenchStamped: the norm of the force (N).
    """
    if msgtype == BOOL:
        return None, 1.0 if msg.data else 0.0
    if msgtype in (FLOAT32, FLOAT64):
        return None, float(msg.data)
    if msgtype == WRENCH_STAMPED:
        return header_stamp(msg), float(np.linalg.norm(_xyz(msg.wrench.force)))
    raise DecodeError(f"{msgtype} is not a contact type ({', '.join(CONTACT_TYPES)})")


# --------------------------------------------------------------------------- encoding


def _time(ts: Typestore, stamp: int) -> Any:
    sec, nsec = divmod(int(stamp), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def header(ts: Typestore, stamp: int, frame: str) -> Any:
    """std_msgs/Header at ``stamp`` (int ns) in ``frame`` (ROS1: seq 0)."""
    H = ts.types["std_msgs/msg/Header"]
    if is_ros1(ts):
        return H(seq=0, stamp=_time(ts, stamp), frame_id=frame)
    return H(stamp=_time(ts, stamp), frame_id=frame)


def image_msg(ts: Typestore, stamp: int, frame: str, pixels: np.ndarray, encoding: str) -> Any:
    """sensor_msgs/Image from an (H, W) or (H, W, C) array (its dtype must fit the encoding:
    rgb8/bgr8 (H, W, 3) uint8, mono8 uint8, 16UC1 uint16, 32FC1 float32); rows unpadded."""
    table = {**COLOUR_ENCODINGS, **DEPTH_ENCODINGS}
    if encoding not in table:
        raise ValueError(f"unknown encoding {encoding!r}")
    dtype, channels = table[encoding]
    px = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder("<"))
    h, w = px.shape[:2]
    if (px.ndim == 3 and px.shape[2] != channels) or (px.ndim == 2 and channels != 1):
        raise ValueError(f"{encoding} needs {channels} channels, got shape {px.shape}")
    return ts.types[IMAGE](header=header(ts, stamp, frame), height=h, width=w,
                           encoding=encoding, is_bigendian=0,
                           step=w * channels * px.dtype.itemsize,
                           data=px.reshape(-1).view(np.uint8))


def compressed_image_msg(ts: Typestore, stamp: int, frame: str, rgb: np.ndarray,
                         fmt: Literal["jpeg", "png"] = "jpeg", quality: int = 95) -> Any:
    """sensor_msgs/CompressedImage of (H, W, 3) uint8 R,G,B, as compressed_image_transport
    writes it (format ``"rgb8; jpeg compressed bgr8"``)."""
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(f".{'jpg' if fmt == 'jpeg' else 'png'}", bgr, params)
    if not ok:
        raise ValueError("could not encode image")
    return ts.types[COMPRESSED_IMAGE](header=header(ts, stamp, frame),
                                      format=f"rgb8; {fmt} compressed bgr8",
                                      data=buf.reshape(-1))


def compressed_depth_msg(ts: Typestore, stamp: int, frame: str, units: np.ndarray) -> Any:
    """sensor_msgs/CompressedImage ``"16UC1; compressedDepth png"`` of (H, W) uint16 depth
    units: the 12-byte header (format 0, depthParam 0, 0) then a 16-bit PNG."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(units, dtype=np.uint16))
    if not ok:
        raise ValueError("could not encode depth")
    data = np.concatenate([np.frombuffer(_COMPRESSED_DEPTH_HEADER.pack(0, 0.0, 0.0), np.uint8),
                           buf.reshape(-1)])
    return ts.types[COMPRESSED_IMAGE](header=header(ts, stamp, frame),
                                      format="16UC1; compressedDepth png", data=data)


def camera_info_msg(ts: Typestore, stamp: int, frame: str, K: np.ndarray, width: int,
                    height: int, D: np.ndarray | None = None, P: np.ndarray | None = None
                    ) -> Any:
    """sensor_msgs/CameraInfo of a pinhole camera (plumb_bob, R = I, P = [K | 0] unless
    given: the (3, 4) projection of the rectified image)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64).reshape(-1)
    P = (np.hstack([K, np.zeros((3, 1))]) if P is None else np.asarray(P, np.float64)
         ).reshape(-1)
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                        width=0, do_rectify=False)
    fields = {"D": D, "K": K.reshape(-1), "R": np.eye(3).reshape(-1), "P": P}
    if not is_ros1(ts):
        fields = {k.lower(): v for k, v in fields.items()}
    return ts.types[CAMERA_INFO](header=header(ts, stamp, frame), height=int(height),
                                 width=int(width), distortion_model="plumb_bob",
                                 binning_x=0, binning_y=0, roi=roi, **fields)


def _vector3(ts: Typestore, v: np.ndarray) -> Any:
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(ts: Typestore, v: np.ndarray) -> Any:
    return ts.types["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(ts: Typestore, q: np.ndarray) -> Any:
    return ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                     z=float(q[2]), w=float(q[3]))


def _pose(ts: Typestore, t: np.ndarray, q: np.ndarray) -> Any:
    return ts.types["geometry_msgs/msg/Pose"](position=_point(ts, t),
                                               orientation=_quaternion(ts, q))


def transform_stamped_msg(ts: Typestore, tf: Transform) -> Any:
    """geometry_msgs/TransformStamped of a Transform."""
    T = ts.types["geometry_msgs/msg/Transform"](translation=_vector3(ts, tf.t),
                                                 rotation=_quaternion(ts, tf.q))
    return ts.types[TRANSFORM_STAMPED](header=header(ts, tf.stamp, tf.parent),
                                       child_frame_id=tf.child, transform=T)


def tf_msg(ts: Typestore, transforms: Iterable[Transform]) -> Any:
    """tf2_msgs/TFMessage holding ``transforms``."""
    return ts.types[TF_MESSAGE](transforms=[transform_stamped_msg(ts, t) for t in transforms])


def odometry_msg(ts: Typestore, pose: Transform) -> Any:
    """nav_msgs/Odometry with the pose ``T_parent_child`` (zero twist and covariances)."""
    cov = np.zeros(36)
    pwc = ts.types["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(ts, pose.t, pose.q),
                                                           covariance=cov)
    twist = ts.types["geometry_msgs/msg/Twist"](linear=_vector3(ts, np.zeros(3)),
                                                angular=_vector3(ts, np.zeros(3)))
    twc = ts.types["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov)
    return ts.types[ODOMETRY](header=header(ts, pose.stamp, pose.parent),
                              child_frame_id=pose.child, pose=pwc, twist=twc)


def pose_stamped_msg(ts: Typestore, pose: Transform) -> Any:
    """geometry_msgs/PoseStamped of a pose in ``pose.parent``."""
    return ts.types[POSE_STAMPED](header=header(ts, pose.stamp, pose.parent),
                                  pose=_pose(ts, pose.t, pose.q))


def point_stamped_msg(ts: Typestore, stamp: int, frame: str, xyz: np.ndarray) -> Any:
    """geometry_msgs/PointStamped."""
    return ts.types[POINT_STAMPED](header=header(ts, stamp, frame), point=_point(ts, xyz))


def bool_msg(ts: Typestore, value: bool) -> Any:
    """std_msgs/Bool."""
    return ts.types[BOOL](data=bool(value))


def wrench_stamped_msg(ts: Typestore, stamp: int, frame: str, force: np.ndarray) -> Any:
    """geometry_msgs/WrenchStamped with ``force`` (3,) N and zero torque."""
    w = ts.types["geometry_msgs/msg/Wrench"](force=_vector3(ts, force),
                                              torque=_vector3(ts, np.zeros(3)))
    return ts.types[WRENCH_STAMPED](header=header(ts, stamp, frame), wrench=w)


def occupancy_grid_msg(ts: Typestore, stamp: int, frame: str, occupancy: np.ndarray,
                       resolution: float, origin: tuple[float, float]) -> Any:
    """nav_msgs/OccupancyGrid of (H, W) int8 occupancy (-1 unknown, 0..100).

    Row r, column c is the cell at x = origin[0] + (c + 0.5) res, y = origin[1] + (r + 0.5)
    res: data is row-major from cell (0, 0) at the origin (the lower-left corner).
    """
    occ = np.ascontiguousarray(occupancy, dtype=np.int8)
    h, w = occ.shape
    info = ts.types["nav_msgs/msg/MapMetaData"](
        map_load_time=_time(ts, stamp), resolution=float(resolution), width=w, height=h,
        origin=_pose(ts, np.array([origin[0], origin[1], 0.0]), np.array([0, 0, 0, 1.0])))
    return ts.types[OCCUPANCY_GRID](header=header(ts, stamp, frame), info=info,
                                    data=occ.reshape(-1))


def occupancy_grid_to_arrays(msg: Any) -> tuple[np.ndarray, float, tuple[float, float]]:
    """nav_msgs/OccupancyGrid -> ((H, W) int8 occupancy, resolution m, origin (x, y)).

    Row r of the array is y = origin y + (r + 0.5) res (row 0 = smallest y). The origin's
    orientation is assumed to be the identity (as ``occupancy_grid_msg`` writes it).
    """
    w, h = int(msg.info.width), int(msg.info.height)
    occ = np.asarray(msg.data, dtype=np.int8).reshape(h, w)
    o = msg.info.origin.position
    return occ.copy(), float(msg.info.resolution), (float(o.x), float(o.y))


def _multiarray_colmajor(ts: Typestore, matrix: np.ndarray) -> Any:
    """std_msgs/Float32MultiArray of a (rows, cols) matrix in Eigen's column-major layout,
    labelled as grid_map does (dim 0 "column_index", dim 1 "row_index")."""
    rows, cols = matrix.shape
    Dim = ts.types["std_msgs/msg/MultiArrayDimension"]
    layout = ts.types["std_msgs/msg/MultiArrayLayout"](
        dim=[Dim(label="column_index", size=cols, stride=rows * cols),
             Dim(label="row_index", size=rows, stride=rows)], data_offset=0)
    data = np.ascontiguousarray(np.asarray(matrix, dtype=np.float32).T).reshape(-1)
    return ts.types["std_msgs/msg/Float32MultiArray"](layout=layout, data=data)


def grid_map_msg(ts: Typestore, stamp: int, frame: str, layers: dict[str, np.ndarray],
                 resolution: float, origin: tuple[float, float],
                 basic_layers: Iterable[str] = ()) -> Any:
    """grid_map_msgs/GridMap of (H, W) float32 layers in the OccupancyGrid layout (row r,
    column c at x = origin x + (c + 0.5) res, y = origin y + (r + 0.5) res; NaN = no data).

    grid_map stores each layer as an Eigen matrix of size (cells along x, cells along y),
    column-major, whose index (0, 0) is the cell at max x, max y, with the map pose at the
    map centre (FACTS.md §6): matrix[i, j] = layer[H - 1 - j, W - 1 - i].
    """
    names = list(layers)
    arrays = [np.asarray(layers[n], dtype=np.float32) for n in names]
    if not arrays or any(a.ndim != 2 or a.shape != arrays[0].shape for a in arrays):
        raise ValueError("layers must be (H, W) arrays of one shape")
    h, w = arrays[0].shape
    res = float(resolution)
    centre = np.array([origin[0] + w * res / 2, origin[1] + h * res / 2, 0.0])
    info_fields = {"resolution": res, "length_x": w * res, "length_y": h * res,
                   "pose": _pose(ts, centre, np.array([0, 0, 0, 1.0]))}
    data = [_multiarray_colmajor(ts, a[::-1, ::-1].T) for a in arrays]
    Info, GridMap = ts.types["grid_map_msgs/msg/GridMapInfo"], ts.types[GRID_MAP]
    common = {"layers": names, "basic_layers": list(basic_layers), "data": data,
              "outer_start_index": 0, "inner_start_index": 0}
    if is_ros1(ts):
        return GridMap(info=Info(header=header(ts, stamp, frame), **info_fields), **common)
    return GridMap(header=header(ts, stamp, frame), info=Info(**info_fields), **common)


def grid_map_to_arrays(msg: Any) -> tuple[dict[str, np.ndarray], float, tuple[float, float]]:
    """grid_map_msgs/GridMap -> ({layer: (H, W) float32}, resolution, origin (x, y)) in the
    OccupancyGrid layout of ``grid_map_msg`` (row 0 = smallest y, column 0 = smallest x).

    Handles column- and row-major layers and circular-buffer start indices.
    """
    res = float(msg.info.resolution)
    nx = round(float(msg.info.length_x) / res)
    ny = round(float(msg.info.length_y) / res)
    p = msg.info.pose.position
    origin = (float(p.x) - nx * res / 2, float(p.y) - ny * res / 2)
    out: dict[str, np.ndarray] = {}
    for name, arr in zip(msg.layers, msg.data, strict=True):
        dims = arr.layout.dim
        values = np.asarray(arr.data, dtype=np.float32)[int(arr.layout.data_offset):]
        if dims[0].label == "row_index":  # row-major
            matrix = values[: nx * ny].reshape(nx, ny)
        else:
            matrix = values[: nx * ny].reshape(ny, nx).T
        matrix = np.roll(matrix, (-int(msg.outer_start_index), -int(msg.inner_start_index)),
                         axis=(0, 1))
        out[str(name)] = np.ascontiguousarray(matrix.T[::-1, ::-1])
    return out, res, origin
