"""Opening a bag: its constants, the message types it reads (rosbags' stores plus vision_msgs), stamps and poses of messages."""

from __future__ import annotations

import functools
import logging
import struct
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from workbench.datasets.base import DatasetError

log = logging.getLogger("workbench.bag")


DEFAULT_SYNC_TOLERANCE = 0.02  # s: colour / depth pairing, and boxes / hypotheses / odometry ends to a frame
ODOMETRY_MAX_GAP_S = 0.5  # poses (odometry, tf) are interpolated between messages at most this far apart
BAG_SUFFIXES = (".bag", ".mcap", ".db3")

IMAGE, COMPRESSED, CAMERA_INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED = "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"
TF = "tf2_msgs/msg/TFMessage"
DETECTIONS_2D, DETECTIONS_3D = "vision_msgs/msg/Detection2DArray", "vision_msgs/msg/Detection3DArray"
SMALL_TYPES = (CAMERA_INFO, ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TF, DETECTIONS_2D, DETECTIONS_3D)

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = {"16uc1": 1e-3, "mono16": 1e-3, "32fc1": 1.0}  # encoding -> metres per unit

# vision_msgs 4.x (ROS 2 Humble and later), for bags that do not define them and for the writer
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}
TF2_MSGS = {"tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n"}  # ROS 1 Noetic's store lacks it


# --- opening, types -----------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def typestore(ros2: bool = True):
    """rosbags' ROS 2 Humble (or ROS 1 Noetic) store with vision_msgs 4.x and tf2_msgs: the types of
    the writer, and of the fallback for bags that do not define a type they use."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    add: dict = {}
    for name, text in (VISION_MSGS | TF2_MSGS).items():
        if name not in store.fielddefs:
            add.update(get_types_from_msg(text, name))
    store.register(add)
    return store


def _names_in(detail: Any) -> Iterator[str]:
    if isinstance(detail, str):
        if "/msg/" in detail:
            yield detail
    elif isinstance(detail, tuple):
        for d in detail:
            yield from _names_in(d)


def _register_missing(reader) -> None:
    """Types the bag's connections use but do not define: from the fallback store, with their fields' types."""
    store, fallback = reader.typestore, typestore(reader.is2)
    todo = [c.msgtype for c in reader.connections if c.msgtype not in store.fielddefs]
    add: dict = {}
    while todo:
        name = todo.pop()
        if name in add or name in store.fielddefs or name not in fallback.fielddefs:
            continue
        add[name] = fallback.fielddefs[name]
        todo.extend(_names_in(add[name][1]))
    if add:
        store.register(add)


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else ""
    return f"{type(exc).__name__}{': ' + text if text else ''}"


def open_reader(path: Path):
    """An open AnyReader of the bag (its types completed); DatasetError naming the file otherwise."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise DatasetError(f"{path}: the bag file is empty")
    try:
        reader = AnyReader([path], default_typestore=typestore(path.suffix.lower() != ".bag"))
        reader.open()
    except Exception as exc:  # rosbags' own errors, and whatever a damaged file makes its parsers raise
        cut = any(w in str(exc).lower() for w in ("index", "end magic", "header could not"))
        hint = (
            (
                " (cut off while recording? `mcap recover` rewrites a whole MCAP from what it holds)"
                if path.suffix.lower() == ".mcap"
                else " (cut off while recording? `rosbag reindex` rebuilds a ROS 1 bag's index)"
                if path.suffix.lower() == ".bag"
                else ""
            )
            if cut
            else ""
        )
        raise DatasetError(f"{path}: cannot read it as a bag ({_why(exc)}){hint}") from None
    try:
        _register_missing(reader)
    except Exception as exc:
        reader.close()
        raise DatasetError(f"{path}: its message definitions cannot be used ({_why(exc)})") from None
    return reader


def raw_stamp(raw: bytes | memoryview, ros2: bool) -> int | None:
    """The header stamp (ns) of a serialized message whose first field is a std_msgs/Header: CDR
    (ROS 2: 4 bytes of encapsulation, int32 sec, uint32 nanosec) or ROS 1 (uint32 seq, sec, nsec)."""
    if len(raw) < 12:
        return None
    sec, nsec = struct.unpack_from(("<iI" if raw[1] & 1 else ">iI") if ros2 else "<II", raw, 4)
    return sec * 1_000_000_000 + nsec if nsec < 1_000_000_000 else None


def _stamp_of(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def pose_matrix(p: Any) -> np.ndarray:
    """geometry_msgs Pose / Transform -> 4x4 (ValueError where it is no rigid pose)."""
    t = getattr(p, "position", None) or p.translation
    q = p.orientation if hasattr(p, "orientation") else p.rotation
    quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    trans = np.array([t.x, t.y, t.z], dtype=np.float64)
    n = np.linalg.norm(quat) if np.all(np.isfinite(quat)) and np.abs(quat).max() < 1e6 else 0.0
    if not (n > 1e-8 and np.all(np.isfinite(trans))):
        raise ValueError("NaN, infinite or zero-norm pose")
    from workbench.core.geometry import quat_to_matrix

    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat / n)
    T[:3, 3] = trans
    return T
