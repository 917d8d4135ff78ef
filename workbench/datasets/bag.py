"""Robot recordings as a workbench Dataset (format `bag`): a ROS 2 bag folder (metadata.yaml with
.db3 or .mcap storage), a bare .mcap or .db3 file, or a ROS 1 .bag, read with `rosbags`
(`rosbags.highlevel.AnyReader`: pure Python, no ROS install).

What it reads (README "Robot recordings (bags)"; `workbench.datasets.bag_writer` writes all of it):

- colour (`--color-topic`): sensor_msgs/Image rgb8, bgr8, rgba8, bgra8 or mono8, or
  sensor_msgs/CompressedImage (JPEG / PNG);
- depth (`--depth-topic`), registered to the colour camera: Image 16UC1 / mono16 (mm) or 32FC1
  (m; NaN and inf are "no reading"), or CompressedImage in compressed_depth_image_transport's format
  ("16UC1; compressedDepth png" / "32FC1; compressedDepth png": a 12-byte header, then a PNG;
  "rvl" is refused). Colour and depth are paired by header stamp, each with its nearest partner
  where they are each other's nearest within `--sync-tolerance` (default 0.02 s); the rest are
  counted (the first frame's warnings: summary.json `warnings`). Without a depth topic the frames
  have none;
- intrinsics (`--camera-info-topic`, sensor_msgs/CameraInfo, its first message): K and the image
  size. Non-zero distortion (plumb_bob, rational_polynomial) is UNDISTORTED: every colour and depth
  image is remapped to the same K without distortion (cv2.initUndistortRectifyMap; depth with
  nearest-neighbour, so no depth is blended across an edge) and each box from the bag or the boxes
  CSV is moved with it (the bounds of its undistorted outline); a fisheye (equidistant) model is
  refused;
- odometry (`--odometry-topic`: nav_msgs/Odometry, geometry_msgs/PoseStamped or
  PoseWithCovarianceStamped; or `--odometry-frame F`: F's pose in its tf root): sampled at each
  frame's stamp (interpolated between the two nearest messages up to ODOMETRY_MAX_GAP_S apart);
  where tf_static links the odometry's child frame to the camera's frame, that offset is
  applied, else the odometry is taken as the camera's own. None: `has_odometry` is False (the run
  estimates RGB-D odometry from the frames);
- ground truth, only with `--groundtruth-frame G`: G's pose in its tf root is the camera's true
  pose; tf frames named after a model's class, in the same tree, are the objects' true poses;
- boxes: vision_msgs/Detection2DArray (`--detections-topic`; each detection's best result names
  the class) or `--boxes CSV` (workbench.datasets.user_objects);
- hypotheses: vision_msgs/Detection3DArray (`--hypotheses-topic`) as vision_msgs 4.x (ROS 2 Humble)
  defines it: every result of one object's detection is one hypothesis (results[i].pose.pose is
  T_co in the camera's optical frame, results[i].hypothesis.score its weight, .class_id the class).
  The `bag-hypotheses` front end (workbench.frontends.bag) serves them; a bag with such a topic
  uses it by default.

Where a kind of topic is not named, the bag's only topic of that kind is used; none or several is
an error listing the topics with their types and counts (`--list-topics` prints that listing).
Frames keep the bag's stamps: `Frame.timestamp` is the colour header stamp in seconds and
`Frame.image_id` the same stamp in integer nanoseconds (what hypothesis files key by). Message
definitions come from the bag; types a bag does not define are taken from rosbags' ROS 2 Humble
(or ROS 1 Noetic) store and vision_msgs 4.x (VISION_MSGS).

The bag is read twice: once when it is opened (every stamp, and the small messages: camera info,
odometry, tf, boxes, hypotheses) and once frame by frame (the images, decoded as each frame is
yielded). A damaged bag is an error naming the file where nothing can be read, else the damaged
messages are counted and the frames whose images cannot be read are skipped.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from workbench.datasets.base import DatasetDefaults, DatasetError, FrameError, OdometryNoise
from workbench.datasets.user_objects import BoxTable, ObjectOptions, load_model_set, nearest_index
from workbench.geometry import interpolate_pose, inv
from workbench.options import option, switch
from workbench.records import CameraIntrinsics, Detection, Frame, ObjectModel, PoseHypotheses, SkippedFrame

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


@dataclass
class BagOptions(ObjectOptions):
    """The `bag` format's options (besides --models / --boxes): which topics and frames hold what."""

    color_topic: str | None = option(
        None, "--color-topic", help="bag: the colour topic (sensor_msgs/Image rgb8/bgr8/mono8 or CompressedImage); default: the bag's only one"
    )
    depth_topic: str | None = option(
        None,
        "--depth-topic",
        help="bag: the depth topic, registered to the colour camera (Image 16UC1 mm / 32FC1 m, or compressedDepth); default: the only one",
    )
    camera_info_topic: str | None = option(
        None,
        "--camera-info-topic",
        help="bag: the colour camera's sensor_msgs/CameraInfo topic; default: the only one (or the colour topic's sibling)",
    )
    odometry_topic: str | None = option(
        None, "--odometry-topic", help="bag: nav_msgs/Odometry or geometry_msgs/PoseStamped topic; default: the only one (none: RGB-D odometry)"
    )
    odometry_frame: str | None = option(
        None, "--odometry-frame", help="bag: take the odometry from tf instead: this child frame's pose in its tf root (e.g. base_link)"
    )
    groundtruth_frame: str | None = option(
        None,
        "--groundtruth-frame",
        help="bag: the tf child frame of the camera's true pose (tf frames named after classes: the objects'); default: no ground truth",
    )
    detections_topic: str | None = option(
        None, "--detections-topic", help="bag: the vision_msgs/Detection2DArray topic of the boxes; default: the only one"
    )
    hypotheses_topic: str | None = option(
        None,
        "--hypotheses-topic",
        help="bag: the vision_msgs/Detection3DArray topic of pose hypotheses (--frontend bag-hypotheses); default: the only one",
    )
    sync_tolerance: float = option(
        DEFAULT_SYNC_TOLERANCE,
        "--sync-tolerance",
        low=0.0,
        high=10.0,
        bounds_text="0 to 10 seconds",
        help=f"bag: pair colour, depth, boxes and hypotheses whose stamps differ by at most this (s, default {DEFAULT_SYNC_TOLERANCE})",
    )
    odometry_sigmas: tuple[float, float] = (
        0.01,
        0.01,
    )  # the odometry's default noise per frame (rad, m); --odometry-sigmas overrides it for any format
    list_topics: bool = switch("--list-topics", help="bag: print its topics (type, count, what the reader makes of them) and exit")


def is_bag(spec: str) -> bool:
    """A .bag / .mcap / .db3 file, or a ROS 2 bag folder (metadata.yaml)."""
    p = Path(spec)
    if p.is_file():
        return p.suffix.lower() in BAG_SUFFIXES
    return p.is_dir() and (p / "metadata.yaml").is_file()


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
    from workbench.geometry import quat_to_matrix

    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quat / n)
    T[:3, 3] = trans
    return T


# --- the topics -----------------------------------------------------------------------------------


@dataclass
class Topic:
    """One topic of the bag, as the first read saw it."""

    name: str
    msgtype: str
    count: int
    connections: list
    encoding: str | None = None  # images: the first readable message's encoding / format
    size: tuple[int, int] | None = None  # images: (width, height) of that message (None: it does not decode)
    frame_id: str | None = None
    stamps: list[int] = field(default_factory=list)  # images: header stamps (ns) in bag order
    logtimes: list[int] = field(default_factory=list)  # images: the bag's receive times (ns) of the same messages
    messages: list[tuple[int, Any]] = field(default_factory=list)  # small types: (stamp ns, message)
    damaged: int = 0  # messages that could not be read

    @property
    def role(self) -> str | None:
        """ "color", "depth", "unreadable" (an image encoding the reader cannot read) or None (not an image)."""
        if self.msgtype == COMPRESSED:
            return None if self.encoding is None else ("depth" if "compresseddepth" in self.encoding.lower() else "color")
        if self.msgtype != IMAGE or self.encoding is None:
            return None
        enc = self.encoding.lower()
        return "color" if enc in COLOR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else "unreadable"

    def describe(self) -> str:
        extra = [e for e in (self.encoding, f"{self.size[0]}x{self.size[1]}" if self.size else None) if e]
        return f"{self.name} ({self.msgtype.replace('/msg/', '/')}{', ' + ' '.join(extra) if extra else ''}, {self.count} msgs)"


def listing(topics: dict[str, Topic]) -> str:
    """The bag's topics, one a line: name, type, count, what the reader makes of it."""
    role = {"color": "colour", "depth": "depth", "unreadable": "image of an encoding it cannot read"}
    kind = {
        CAMERA_INFO: "camera info",
        ODOMETRY: "odometry",
        POSE_STAMPED: "odometry (pose)",
        POSE_COV_STAMPED: "odometry (pose)",
        TF: "tf",
        DETECTIONS_2D: "boxes",
        DETECTIONS_3D: "hypotheses",
    }
    rows = [
        (
            t.name,
            t.msgtype.replace("/msg/", "/"),
            str(t.count),
            role.get(t.role or "") or kind.get(t.msgtype, "-"),
            " ".join(e for e in (t.encoding, f"{t.size[0]}x{t.size[1]}" if t.size else None) if e),
        )
        for t in topics.values()
    ]
    w = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(("topic", "type", "messages", "read as", "encoding"))]
    lines = ["  ".join(h.ljust(w[i]) for i, h in enumerate(("topic", "type", "messages", "read as", "encoding"))).rstrip()]
    lines += ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    return "\n".join(lines)


def scan(reader, path: Path) -> tuple[dict[str, Topic], list[str]]:
    """The first read: every topic, the stamps of its images, its small messages deserialized;
    and warnings (damaged messages, a read that stopped early)."""
    topics = {name: Topic(name, info.msgtype or "", info.msgcount, list(info.connections)) for name, info in sorted(reader.topics.items())}
    wanted = [c for t in topics.values() if t.msgtype in (IMAGE, COMPRESSED) + SMALL_TYPES for c in t.connections]
    warnings: list[str] = []
    n = 0
    try:
        for conn, logtime, raw in reader.messages(connections=wanted) if wanted else ():
            n += 1
            _scan_one(reader, topics[conn.topic], conn.msgtype, raw, logtime)
    except Exception as exc:
        if n == 0:
            raise DatasetError(f"{path}: no message can be read ({_why(exc)})") from None
        warnings.append(f"{path.name}: the bag cannot be read past message {n} ({_why(exc)}): what follows is left out")
    for t in topics.values():
        if t.damaged:
            warnings.append(f"{path.name}: {t.damaged} of the {t.count} messages of {t.name} could not be read (left out)")
    return topics, warnings


def _scan_one(reader, topic: Topic, msgtype: str, raw: bytes, logtime: int) -> None:
    if msgtype in (IMAGE, COMPRESSED):
        stamp = raw_stamp(raw, reader.is2)
        if stamp is None:
            topic.damaged += 1
            return
        if topic.encoding is None:  # what the topic holds, from its first readable message (a damaged one is skipped as a frame later)
            try:
                msg = reader.deserialize(raw, msgtype)
                topic.encoding = str(msg.format if msgtype == COMPRESSED else msg.encoding)
                topic.size = compressed_size(msg) if msgtype == COMPRESSED else (int(msg.width), int(msg.height))
                topic.frame_id = str(msg.header.frame_id).lstrip("/")
            except Exception:
                topic.encoding = topic.size = topic.frame_id = None
        topic.stamps.append(stamp)
        topic.logtimes.append(logtime)
        return
    try:
        msg = reader.deserialize(raw, msgtype)
        stamp = 0 if msgtype == TF else _stamp_of(msg)
    except Exception:
        topic.damaged += 1
        return
    topic.messages.append((stamp, msg))


def _choose(path: Path, topics: dict[str, Topic], given: str | None, flag: str, what: str, fits, required: bool, prefer=None) -> Topic | None:
    """The topic named by `flag`, or the bag's only one that `fits`; DatasetError listing the topics where that fails."""
    every = "; ".join(t.describe() for t in topics.values()) or "none"
    if given is not None:
        if given not in topics:
            raise DatasetError(f"{path}: {flag} {given}: no such topic; the bag's topics: {every}")
        if not fits(topics[given]):
            raise DatasetError(f"{path}: {flag} {given}: {topics[given].describe()} is not {what}")
        return topics[given]
    found = [t for t in topics.values() if fits(t) and (t.stamps or t.messages)]
    if len(found) > 1 and prefer is not None:
        found = [t for t in found if prefer(t)] or found
    if len(found) == 1:
        return found[0]
    if not found:
        if required:
            raise DatasetError(f"{path}: no {what} topic; the bag's topics: {every}")
        return None
    raise DatasetError(
        f"{path}: {len(found)} {what} topics: {'; '.join(t.describe() for t in found)}: choose one with {flag} (--list-topics lists them all)"
    )


@dataclass
class Selection:
    color: Topic
    depth: Topic | None
    camera_info: Topic
    odometry: Topic | None
    detections: Topic | None
    hypotheses: Topic | None


def _select_odometry(path: Path, topics: dict[str, Topic], own: BagOptions) -> Topic | None:
    """The odometry topic: the one named, else the only Odometry, else the only pose topic (None: from tf or none)."""
    if own.odometry_topic is not None and own.odometry_frame is not None:
        raise DatasetError(f"{path}: give --odometry-topic or --odometry-frame, not both")
    odometry = None
    if own.odometry_frame is None:
        named = own.odometry_topic is not None  # a named topic may be any of the three; found alone, Odometry first
        kinds = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED) if named else (ODOMETRY,)
        odometry = _choose(
            path,
            topics,
            own.odometry_topic,
            "--odometry-topic",
            "odometry (nav_msgs/Odometry, geometry_msgs/PoseStamped)",
            lambda t: t.msgtype in kinds,
            required=False,
        )
        if odometry is None and own.odometry_topic is None:  # no Odometry: the only pose topic, where there is one
            odometry = _choose(
                path,
                topics,
                None,
                "--odometry-topic",
                "pose (geometry_msgs/PoseStamped)",
                lambda t: t.msgtype in (POSE_STAMPED, POSE_COV_STAMPED),
                required=False,
            )
    return odometry


def select(path: Path, topics: dict[str, Topic], own: BagOptions) -> Selection:
    """The topics of each kind (DatasetError where a kind is missing, ambiguous, or of an encoding the reader cannot read)."""
    unreadable = [t for t in topics.values() if t.role == "unreadable"]
    color = _choose(
        path,
        topics,
        own.color_topic,
        "--color-topic",
        "colour image (sensor_msgs/Image rgb8, bgr8, rgba8, bgra8, mono8 or CompressedImage)",
        lambda t: t.role == "color",
        required=not (own.color_topic is None and unreadable),
        prefer=lambda t: (t.encoding or "").lower() != "mono8",
    )  # a camera's infrared images (mono8) beside its colour ones
    if color is None:
        raise DatasetError(
            f"{path}: no colour image topic it can read: {'; '.join(t.describe() for t in unreadable)}: "
            f"colour images must be rgb8, bgr8, rgba8, bgra8, mono8 or a CompressedImage"
        )
    if own.depth_topic is not None and own.depth_topic in topics and topics[own.depth_topic].role in ("unreadable", "color"):
        raise DatasetError(
            f"{path}: --depth-topic {own.depth_topic}: a depth encoding it cannot read ({topics[own.depth_topic].encoding}): "
            "depth must be 16UC1 / mono16 (mm), 32FC1 (m) or a compressedDepth PNG"
        )
    depth = _choose(
        path,
        topics,
        own.depth_topic,
        "--depth-topic",
        "depth image (Image 16UC1 / mono16 / 32FC1, or compressedDepth)",
        lambda t: t.role == "depth",
        required=False,
        prefer=lambda t: t.size == color.size,
    )  # only one the colour's size can be registered to it
    if depth is not None and depth.msgtype == COMPRESSED and "rvl" in (depth.encoding or "").lower():
        raise DatasetError(
            f"{path}: {depth.describe()}: a depth encoding it cannot read (compressedDepth rvl): record it as compressedDepth png or raw"
        )
    ns = color.name.rsplit("/", 1)[0]
    info = _choose(
        path,
        topics,
        own.camera_info_topic,
        "--camera-info-topic",
        "sensor_msgs/CameraInfo",
        lambda t: t.msgtype == CAMERA_INFO,
        required=True,
        prefer=lambda t: ns.startswith(t.name.rsplit("/", 1)[0]),
    )
    odometry = _select_odometry(path, topics, own)
    if own.boxes is not None and own.detections_topic is not None:
        raise DatasetError(f"{path}: give --boxes or --detections-topic, not both")
    detections = (
        None
        if own.boxes is not None
        else _choose(
            path,
            topics,
            own.detections_topic,
            "--detections-topic",
            "vision_msgs/Detection2DArray",
            lambda t: t.msgtype == DETECTIONS_2D,
            required=False,
        )
    )
    hypotheses = _choose(
        path, topics, own.hypotheses_topic, "--hypotheses-topic", "vision_msgs/Detection3DArray", lambda t: t.msgtype == DETECTIONS_3D, required=False
    )
    return Selection(color, depth, info, odometry, detections, hypotheses)


def topic_listing(source: str) -> str:
    """`--list-topics`: the bag's topics and what the reader makes of them."""
    path = Path(source)
    reader = open_reader(path)
    try:
        topics, warnings = scan(reader, path)
    finally:
        reader.close()
    return "\n".join([f"{path}: {len(topics)} topics", listing(topics), *warnings])


def bag_default_frontend(source: str, own: BagOptions | None) -> str | None:
    """The `bag` format's default front end: `bag-hypotheses` where the bag has a Detection3DArray
    topic (or --hypotheses-topic names one); None otherwise (also where it cannot be read: opening it says why)."""
    if own is not None and own.hypotheses_topic is not None:
        return "bag-hypotheses"
    try:
        reader = open_reader(Path(source))
    except DatasetError:
        return None
    try:
        return "bag-hypotheses" if any(info.msgtype == DETECTIONS_3D and info.msgcount for info in reader.topics.values()) else None
    finally:
        reader.close()


# --- images ---------------------------------------------------------------------------------------

_RAW_LAYOUT = {
    "rgb8": (3, np.uint8),
    "bgr8": (3, np.uint8),
    "rgba8": (4, np.uint8),
    "bgra8": (4, np.uint8),
    "mono8": (1, np.uint8),
    "16uc1": (1, np.uint16),
    "mono16": (1, np.uint16),
    "32fc1": (1, np.float32),
}
COMPRESSED_DEPTH_HEADER = 12  # compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]


def _raw_pixels(msg: Any) -> np.ndarray:
    """An Image's pixels as (H, W, C) of its encoding's type, in this machine's byte order."""
    enc = str(msg.encoding).lower()
    if enc not in _RAW_LAYOUT:
        raise FrameError(f"image encoding {msg.encoding!r}: cannot read it")
    channels, dtype = _RAW_LAYOUT[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row = w * channels * np.dtype(dtype).itemsize
    if h <= 0 or w <= 0 or step < row or data.size < step * h:
        raise FrameError(f"a {w}x{h} {msg.encoding} image whose data ({data.size} bytes, step {step}) does not hold it")
    rows = data[: step * h].reshape(h, step)[:, :row]
    px = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")).reshape(h, w, channels)
    return px.astype(dtype, copy=False)


def _imdecode(data: Any, flags: int) -> np.ndarray:
    import cv2

    try:
        img = cv2.imdecode(np.frombuffer(bytes(data), dtype=np.uint8), flags)
    except Exception:
        img = None
    if img is None:
        raise FrameError("a compressed image that does not decode (corrupt or truncated)")
    return img


def compressed_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) of a CompressedImage (colour or compressedDepth); None where it does not decode."""
    import cv2

    data = bytes(msg.data)
    if "compresseddepth" in str(msg.format).lower():
        data = data[COMPRESSED_DEPTH_HEADER:]
    try:
        img = _imdecode(data, cv2.IMREAD_UNCHANGED)
    except FrameError:
        return None
    return img.shape[1], img.shape[0]


def decode_color(msg: Any, msgtype: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of an Image (rgb8, bgr8, rgba8, bgra8, mono8) or a CompressedImage."""
    import cv2

    if msgtype == COMPRESSED:
        return np.ascontiguousarray(_imdecode(msg.data, cv2.IMREAD_COLOR)[:, :, ::-1])
    px = _raw_pixels(msg)
    enc = str(msg.encoding).lower()
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc not in COLOR_ENCODINGS:
        raise FrameError(f"image encoding {msg.encoding!r} is not a colour encoding")
    return np.array(px[:, :, 2::-1] if enc.startswith("bgr") else px[:, :, :3], order="C")  # a copy: the message's buffer is read-only


def decode_depth(msg: Any, msgtype: str) -> np.ndarray:
    """Depth in metres (float32 (H, W), 0 = no reading) of an Image (16UC1 / mono16 mm, 32FC1 m) or
    a CompressedImage (compressed_depth_image_transport's PNG: 16-bit mm, or 32FC1's quantised
    inverse depth A / (v - B); a plain 16-bit PNG is read as mm)."""
    import cv2

    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        enc = fmt.split(";")[0].strip()
        data = bytes(msg.data)
        if "compresseddepth" in fmt:
            if "rvl" in fmt:
                raise FrameError(f"depth format {msg.format!r}: RVL cannot be read (compressedDepth png can)")
            if len(data) <= COMPRESSED_DEPTH_HEADER:
                raise FrameError(f"a compressedDepth message of {len(data)} bytes: no room for its header and image")
            _, quant_a, quant_b = struct.unpack_from("<iff", data, 0)
            v = _imdecode(data[COMPRESSED_DEPTH_HEADER:], cv2.IMREAD_UNCHANGED)
        else:
            quant_a = quant_b = None
            v = _imdecode(data, cv2.IMREAD_UNCHANGED)
        if v.ndim != 2 or v.dtype != np.uint16:
            raise FrameError(
                f"depth format {msg.format!r}: its image is {v.dtype} with {1 if v.ndim == 2 else v.shape[2]} channels, not 16-bit single-channel"
            )
        if enc == "32fc1" and quant_a is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.where(v > 0, np.float32(quant_a) / (v.astype(np.float32) - np.float32(quant_b)), 0).astype(np.float32)
        else:
            d = v.astype(np.float32) * np.float32(1e-3)
    else:
        enc = str(msg.encoding).lower()
        if enc not in DEPTH_ENCODINGS:
            raise FrameError(f"image encoding {msg.encoding!r} is not a depth encoding (16UC1, mono16 or 32FC1)")
        px = _raw_pixels(msg)[:, :, 0]
        d = px.astype(np.float32) * np.float32(DEPTH_ENCODINGS[enc]) if enc != "32fc1" else px.astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0)).astype(np.float32, copy=False)


class Undistort:
    """Remaps images with distortion to the same K without it, and moves boxes with them."""

    def __init__(self, K: np.ndarray, D: np.ndarray, size: tuple[int, int]):
        import cv2

        self.K, self.D, self.size = K, D, size
        self.maps = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_16SC2)

    def color(self, img: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(img, *self.maps, cv2.INTER_LINEAR)

    def depth(self, d: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(d, *self.maps, cv2.INTER_NEAREST)

    def box(self, box: tuple[float, float, float, float]) -> tuple[float, float, float, float] | None:
        import cv2

        x1, y1, x2, y2 = box
        s = np.linspace(0.0, 1.0, 9)
        outline = np.concatenate(
            [
                np.c_[x1 + s * (x2 - x1), np.full(9, y1)],
                np.c_[x1 + s * (x2 - x1), np.full(9, y2)],
                np.c_[np.full(9, x1), y1 + s * (y2 - y1)],
                np.c_[np.full(9, x2), y1 + s * (y2 - y1)],
            ]
        )
        p = cv2.undistortPoints(outline.reshape(-1, 1, 2).astype(np.float64), self.K, self.D, P=self.K).reshape(-1, 2)
        w, h = self.size
        lo, hi = np.clip(p.min(axis=0), 0, [w, h]), np.clip(p.max(axis=0), 0, [w, h])
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])) if np.all(hi > lo) else None


def camera_of(path: Path, info: Topic, size: tuple[int, int] | None) -> tuple[CameraIntrinsics, Undistort | None]:
    """The intrinsics of the first CameraInfo message (its image size, or the colour images' where
    it gives 0), and the undistortion its distortion asks for; DatasetError where they are unusable."""
    if not info.messages:
        raise DatasetError(f"{path}: {info.name} has no readable sensor_msgs/CameraInfo message: the intrinsics are unknown")
    msg = info.messages[0][1]
    K = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(-1)
    D = np.asarray(getattr(msg, "d", None) if hasattr(msg, "d") else msg.D, dtype=np.float64).reshape(-1)
    w, h = int(msg.width), int(msg.height)
    if (w, h) == (0, 0) and size is not None:
        w, h = size
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0 or w <= 0 or h <= 0:
        raise DatasetError(
            f"{path}: {info.name}: unusable intrinsics (K {np.round(K, 3).tolist()}, {w}x{h}): fx and fy must be > 0, the image size known"
        )
    if size is not None and size != (w, h):
        raise DatasetError(
            f"{path}: {info.name} is for {w}x{h} images, the colour images are {size[0]}x{size[1]}: give the colour camera's --camera-info-topic"
        )
    K3 = K.reshape(3, 3)
    intr = CameraIntrinsics(float(K3[0, 0]), float(K3[1, 1]), float(K3[0, 2]), float(K3[1, 2]), w, h)
    model = str(msg.distortion_model).lower()
    if D.size == 0 or not np.any(np.abs(D) > 1e-12):
        return intr, None
    if not np.all(np.isfinite(D)):
        raise DatasetError(f"{path}: {info.name}: non-finite distortion coefficients {D.tolist()}")
    if model not in ("plumb_bob", "rational_polynomial") or D.size not in (4, 5, 8, 12, 14):
        raise DatasetError(
            f"{path}: {info.name}: distortion model {msg.distortion_model!r} with {D.size} coefficients: cannot undistort it "
            "(plumb_bob and rational_polynomial can be; rectify the images first, e.g. with image_proc)"
        )
    return intr, Undistort(K3, D, (w, h))


# --- poses: odometry and tf -----------------------------------------------------------------------


@dataclass
class PoseSeries:
    """Poses at stamps (ns, increasing), sampled at any stamp."""

    stamps: np.ndarray
    poses: np.ndarray

    @classmethod
    def of(cls, pairs: list[tuple[int, np.ndarray]]) -> "PoseSeries":
        pairs = sorted(pairs, key=lambda p: p[0])
        keep = [p for i, p in enumerate(pairs) if i == 0 or p[0] != pairs[i - 1][0]]  # one pose per stamp (the first)
        return cls(np.array([p[0] for p in keep], dtype=np.int64), np.array([p[1] for p in keep]).reshape(-1, 4, 4))

    def at(self, t: int, tolerance_ns: int) -> np.ndarray | None:
        """The pose at `t`: exact, interpolated between neighbours at most ODOMETRY_MAX_GAP_S apart,
        or the nearest end within `tolerance_ns`; None beyond."""
        s = self.stamps
        if not len(s):
            return None
        i = int(np.searchsorted(s, t))
        if i < len(s) and s[i] == t:
            return self.poses[i]
        if 0 < i < len(s) and s[i] - s[i - 1] <= ODOMETRY_MAX_GAP_S * 1e9:
            return interpolate_pose(self.poses[i - 1], self.poses[i], (t - s[i - 1]) / (s[i] - s[i - 1]))
        j = int(nearest_index(s, np.array([t]))[0])
        return self.poses[j] if abs(int(s[j]) - t) <= tolerance_ns else None


class TfTree:
    """The bag's tf: each child frame's parent, its static transform or its transforms over time."""

    def __init__(self, topics: list[Topic]):
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        links: dict[str, list[tuple[int, np.ndarray]]] = {}
        self.damaged = self.conflicts = 0
        for topic in topics:
            static = topic.name.rstrip("/").endswith("tf_static")
            for _, msg in topic.messages:
                for tr in msg.transforms:
                    try:
                        child, parent = str(tr.child_frame_id).lstrip("/"), str(tr.header.frame_id).lstrip("/")
                        T, stamp = pose_matrix(tr.transform), _stamp_of(tr)
                    except Exception:
                        self.damaged += 1
                        continue
                    if self.parent.setdefault(child, parent) != parent or child == parent:
                        self.conflicts += 1  # tf gives a frame one parent: the first one stays
                        continue
                    if static:
                        self.static[child] = T
                    else:
                        links.setdefault(child, []).append((stamp, T))
        self.dynamic = {c: PoseSeries.of(v) for c, v in links.items() if c not in self.static}

    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def root_pose(self, frame: str, t: int, tolerance_ns: int) -> tuple[str, np.ndarray] | None:
        """(the tree's root, frame's pose in it) at `t`; None where a link has no pose near `t`."""
        T, f, seen = np.eye(4), frame, set()
        while f in self.parent:
            if f in seen:
                return None  # a loop: no root
            seen.add(f)
            link = self.static.get(f)
            if link is None:
                link = self.dynamic[f].at(t, tolerance_ns) if f in self.dynamic else None
            if link is None:
                return None
            T, f = link @ T, self.parent[f]
        return f, T

    def root_of(self, frame: str) -> str | None:
        f, seen = frame, set()
        while f in self.parent and f not in seen:
            seen.add(f)
            f = self.parent[f]
        return None if f in seen else f

    def static_offset(self, ancestor: str, frame: str) -> np.ndarray | None:
        """frame's pose in `ancestor` through static transforms only (identity for the frame itself); None where there is no such chain."""
        T, f = np.eye(4), frame
        for _ in range(len(self.parent) + 1):
            if f == ancestor:
                return T
            if f not in self.static:
                return None
            T, f = self.static[f] @ T, self.parent[f]
        return None


# --- pairing --------------------------------------------------------------------------------------


def pair_stamps(a: list[int], b: list[int], tolerance_ns: int) -> np.ndarray:
    """For each stamp of `a`, the index in `b` of its partner (-1: none): the two are each other's
    nearest and at most `tolerance_ns` apart."""
    A, B = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    out = np.full(len(A), -1, dtype=np.int64)
    if not len(A) or not len(B):
        return out
    ob, oa = np.argsort(B, kind="stable"), np.argsort(A, kind="stable")
    ab = ob[nearest_index(B[ob], A)]  # a's nearest b
    ba = oa[nearest_index(A[oa], B)]  # b's nearest a
    mutual = (ba[ab] == np.arange(len(A))) & (np.abs(A - B[ab]) <= tolerance_ns)
    out[mutual] = ab[mutual]
    return out


# --- boxes and hypotheses -------------------------------------------------------------------------


def _class_and_score(result: Any) -> tuple[str, float]:
    """vision_msgs 4.x: result.hypothesis.{class_id, score}; earlier layouts: result.{id, score}."""
    h = getattr(result, "hypothesis", None)
    if h is not None:
        return str(h.class_id), float(h.score)
    return str(result.id), float(result.score)


def _box_of(bbox: Any) -> tuple[float, float, float, float]:
    c = bbox.center
    p = getattr(c, "position", c)  # 4.x: center.position.x; earlier: center.x
    cx, cy, sx, sy = float(p.x), float(p.y), float(bbox.size_x), float(bbox.size_y)
    return cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2


def boxes_of(msg: Any, classes: set[str], size: tuple[int, int], counts: dict[str, int]) -> list[Detection]:
    """A Detection2DArray's boxes of known classes, clipped to the image; one per class (the first:
    the workbench tracks one instance per object); the rest counted in `counts`."""
    out: dict[str, Detection] = {}
    w, h = size
    for det in msg.detections:
        counts["boxes"] += 1
        try:
            results = [_class_and_score(r) for r in det.results]
            x1, y1, x2, y2 = _box_of(det.bbox)
        except Exception:
            counts["dropped_unreadable"] += 1
            continue
        if not results:
            counts["dropped_no_class"] += 1
            continue
        name, score = max(results, key=lambda r: r[1] if np.isfinite(r[1]) else -np.inf)
        x1, x2 = np.clip([x1, x2], 0, w) if np.all(np.isfinite([x1, x2])) else (0.0, 0.0)
        y1, y2 = np.clip([y1, y2], 0, h) if np.all(np.isfinite([y1, y2])) else (0.0, 0.0)
        if name not in classes:
            counts["dropped_unknown_class"] += 1
        elif not (x2 > x1 and y2 > y1):
            counts["dropped_empty_box"] += 1
        elif name in out:
            counts["dropped_second_instance"] += 1
        else:
            out[name] = Detection(name, (float(x1), float(y1), float(x2), float(y2)), score=score if np.isfinite(score) else None)
    return list(out.values())


HYPOTHESIS_COUNTS = ("rows", "dropped_nan", "dropped_zero_norm", "dropped_unknown_object", "dropped_second_instance", "normalised", "weights_floored")


def hypotheses_of(msg: Any, classes: set[str], counts: dict[str, int]) -> list[PoseHypotheses]:
    """A Detection3DArray's hypotheses: every result of one detection is one (pose T_co, score =
    weight, grouped by class_id); unusable results are dropped and counted in `counts`."""
    from workbench.geometry import quat_to_matrix
    from workbench.records import MIN_WEIGHT

    out: dict[str, tuple[list, list]] = {}
    seen: set[str] = set()
    for det in msg.detections:
        here: dict[str, tuple[list, list]] = {}
        for r in det.results:
            counts["rows"] += 1
            try:
                name, score = _class_and_score(r)
                p = r.pose.pose
                q = np.array([p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z], dtype=np.float64)
                t = np.array([p.position.x, p.position.y, p.position.z], dtype=np.float64)
            except Exception:
                counts["dropped_nan"] += 1
                continue
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and np.isfinite(score) and np.abs(t).max() < 1e6 and np.abs(q).max() < 1e6):
                counts["dropped_nan"] += 1
            elif np.linalg.norm(q) < 1e-8:
                counts["dropped_zero_norm"] += 1
            elif name not in classes:
                counts["dropped_unknown_object"] += 1
            elif name in seen:
                counts["dropped_second_instance"] += 1
            else:
                counts["normalised"] += int(abs(np.linalg.norm(q) - 1) > 1e-3)
                counts["weights_floored"] += int(score < MIN_WEIGHT)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = quat_to_matrix(q / np.linalg.norm(q)), t
                here.setdefault(name, ([], []))[0].append(T)
                here[name][1].append(max(score, MIN_WEIGHT))
        for name, v in here.items():
            out[name] = v
        seen |= set(here)
    return [PoseHypotheses(n, np.stack(poses), np.array(w)) for n, (poses, w) in out.items()]


# --- the dataset ----------------------------------------------------------------------------------


@dataclass
class Entry:
    """One frame: its colour message (and depth partner) by position in their topics, its stamp."""

    color: int
    depth: int | None
    stamp: int  # ns
    skip: str | None = None  # why it is skipped (stamps going backwards, no odometry at its stamp)
    odometry: np.ndarray | None = None
    gt_camera: np.ndarray | None = None
    gt_objects: dict[str, np.ndarray] = field(default_factory=dict)
    boxes: list[Detection] = field(default_factory=list)


class BagDataset(DatasetDefaults):
    """A bag's frames (see the module's docstring). `warnings`: what the reader counted or worked
    around (also the first frame's warnings); `hypotheses`: image_id -> the Detection3DArray's
    PoseHypotheses where the bag has that topic, with `hypothesis_counts`."""

    def __init__(self, path: Path, own: BagOptions | None = None, frames: int | None = None, load_images: bool = True):
        self.path = path = Path(path)
        self.own = own = own or BagOptions()
        self.load_images = load_images
        self.name = f"bag/{path.stem if path.is_file() else path.name}"
        if own.odometry_sigmas is None or len(own.odometry_sigmas) != 2 or not all(np.isfinite(s) and s > 0 for s in own.odometry_sigmas):
            raise DatasetError(f"--odometry-sigmas {own.odometry_sigmas}: two finite values > 0 (rad, m per frame)")
        self.odometry_noise = OdometryNoise(rotation=float(own.odometry_sigmas[0]), translation=float(own.odometry_sigmas[1]))
        self.tolerance_ns = int(round(own.sync_tolerance * 1e9))
        reader = open_reader(path)
        try:
            self.topics, self.warnings = scan(reader, path)
            self.ros2 = bool(reader.is2)
        finally:
            reader.close()
        self.sel = sel = select(path, self.topics, own)
        self.classes, self.models = self._models()
        self.intrinsics, self.undistort = camera_of(path, sel.camera_info, sel.color.size)
        if sel.depth is not None and sel.depth.size is not None and sel.depth.size != (self.intrinsics.width, self.intrinsics.height):
            raise DatasetError(
                f"{path}: mismatched colour and depth sizes: {sel.color.describe()} but {sel.depth.describe()}: "
                "the depth must be registered to the colour camera (e.g. a RealSense's aligned_depth_to_color)"
            )
        self.tf = TfTree([t for t in self.topics.values() if t.msgtype == TF])
        self.camera_frame = sel.color.frame_id or ""
        self.entries = self._pair(frames)
        self._odometry()
        self._ground_truth()
        self._boxes()
        self.hypotheses, self.hypothesis_counts = self._hypotheses()
        for w in self.warnings:
            log.warning("%s", w)

    # what the run reads
    def __len__(self) -> int:
        return len(self.entries)

    @property
    def has_odometry(self) -> bool:
        return self._odometry_source is not None

    @property
    def odometry_source(self) -> str | None:
        return self._odometry_source

    @property
    def default_frontend(self) -> str | None:
        return "bag-hypotheses" if self.sel.hypotheses is not None else None

    def _models(self) -> tuple[list[str], dict[str, ObjectModel]]:
        if self.own.models is None:
            return [], {}
        try:
            return load_model_set(self.own.models)
        except DatasetError:
            raise
        except Exception as exc:  # ModelError and what a model file's reader raises
            raise DatasetError(f"--models {self.own.models}: {exc}") from None

    def _pair(self, frames: int | None) -> list[Entry]:
        """Colour messages with their depth partners (counting the unpaired), in bag order; a stamp
        not after the last frame's is a skipped frame."""
        color, depth = self.sel.color, self.sel.depth
        partner = pair_stamps(color.stamps, depth.stamps, self.tolerance_ns) if depth is not None else None
        entries, last = [], None
        for i, stamp in enumerate(color.stamps):
            j = None if partner is None else int(partner[i])
            if j is not None and j < 0:
                continue
            e = Entry(i, j, stamp)
            if last is not None and stamp <= last:
                e.skip = f"its stamp {stamp / 1e9:.6f} s is not after the previous frame's {last / 1e9:.6f} s (stamps going backwards)"
            else:
                last = stamp
            entries.append(e)
        if partner is not None:
            n_c, n_d = int((partner < 0).sum()), len(depth.stamps) - int((partner >= 0).sum())
            if n_c or n_d:
                self.warnings.append(
                    f"{self.path.name}: {n_c} of {len(color.stamps)} colour messages ({color.name}) and {n_d} of {len(depth.stamps)} "
                    f"depth messages ({depth.name}) have no partner within --sync-tolerance {self.own.sync_tolerance:g} s: left out"
                )
        else:
            odd = [t.describe() for t in self.topics.values() if t.role == "unreadable"]
            self.warnings.append(
                f"{self.path.name}: no depth topic: the frames have no depth"
                + (f" (images of encodings it cannot read: {'; '.join(odd)})" if odd else "")
            )
        if not entries:
            raise DatasetError(
                f"{self.path}: no frame: none of the {len(color.stamps)} colour messages of {color.name} has a depth partner "
                f"within --sync-tolerance {self.own.sync_tolerance:g} s"
                if color.stamps
                else f"{self.path}: {color.name} has no readable message"
            )
        return entries[: max(0, int(frames))] if frames is not None else entries

    def _offset(self, child: str | None) -> np.ndarray:
        """The camera's pose in `child` through tf_static (identity where it is the camera, or no chain links them)."""
        if not child or child == self.camera_frame:
            return np.eye(4)
        T = self.tf.static_offset(child, self.camera_frame)
        if T is None:
            self.warnings.append(
                f"{self.path.name}: no tf_static chain from {child} to the camera's frame {self.camera_frame or '(none)'}: "
                f"{child}'s pose is taken as the camera's"
            )
            return np.eye(4)
        return T

    def _odometry(self) -> None:
        """Each frame's odometry pose (camera in the odometry frame); a frame without one is skipped."""
        own, topic = self.own, self.sel.odometry
        self._odometry_source: str | None = None
        if own.odometry_frame is not None:
            if own.odometry_frame not in self.tf.parent:
                raise DatasetError(
                    f"{self.path}: --odometry-frame {own.odometry_frame}: no such tf child frame (the bag's tf frames: {', '.join(self.tf.frames()) or 'none'})"
                )
            self._odometry_source = f"bag tf frame {own.odometry_frame}"
            offset = self._offset(own.odometry_frame)

            def sample(t: int) -> np.ndarray | None:
                found = self.tf.root_pose(own.odometry_frame, t, self.tolerance_ns)
                return None if found is None else found[1] @ offset
        elif topic is not None:
            self._odometry_source = f"bag topic {topic.name}"
            pairs = []
            for stamp, msg in topic.messages:
                try:
                    pairs.append((stamp, pose_matrix(msg.pose if topic.msgtype == POSE_STAMPED else msg.pose.pose)))
                except Exception:
                    topic.damaged += 1
            child = str(topic.messages[0][1].child_frame_id).lstrip("/") if topic.msgtype == ODOMETRY and topic.messages else None
            series, offset = PoseSeries.of(pairs), self._offset(child)

            def sample(t: int) -> np.ndarray | None:
                T = series.at(t, self.tolerance_ns)
                return None if T is None else T @ offset
        else:
            return
        for e in self.entries:
            e.odometry = sample(e.stamp)
            if e.odometry is None and e.skip is None:
                e.skip = (
                    f"no odometry at its stamp {e.stamp / 1e9:.6f} s ({self._odometry_source}: none within {ODOMETRY_MAX_GAP_S:g} s on both sides)"
                )

    def _ground_truth(self) -> None:
        """With --groundtruth-frame: the camera's true pose per frame, the objects' (tf frames named after classes)."""
        self.gt_landmarks: dict[str, np.ndarray] = {}
        g = self.own.groundtruth_frame
        self.has_camera_truth = self.has_object_truth = g is not None
        if g is None:
            return
        if g not in self.tf.parent:
            raise DatasetError(
                f"{self.path}: --groundtruth-frame {g}: no such tf child frame (the bag's tf frames: {', '.join(self.tf.frames()) or 'none'})"
            )
        root = self.tf.root_of(g)
        objects = [c for c in self.classes if c in self.tf.parent and self.tf.root_of(c) == root]
        for e in self.entries:
            found = self.tf.root_pose(g, e.stamp, self.tolerance_ns)
            if found is None:
                continue
            e.gt_camera = found[1]
            for c in objects:
                obj = self.tf.root_pose(c, e.stamp, self.tolerance_ns)
                if obj is not None:
                    self.gt_landmarks.setdefault(c, obj[1])
                    e.gt_objects[c] = inv(e.gt_camera) @ obj[1]
        self.has_object_truth = bool(self.gt_landmarks)  # the objects' tf frames, where the bag has them
        missing = sum(e.gt_camera is None for e in self.entries)
        if missing:
            self.warnings.append(
                f"{self.path.name}: {missing} of {len(self.entries)} frames have no ground truth (tf {g} has no pose near their stamps)"
            )

    def _boxes(self) -> None:
        counts = dict.fromkeys(
            ("boxes", "dropped_unreadable", "dropped_no_class", "dropped_unknown_class", "dropped_empty_box", "dropped_second_instance"), 0
        )
        size, known = (self.intrinsics.width, self.intrinsics.height), set(self.classes)
        if self.own.boxes is not None:
            table = BoxTable.read(self.own.boxes, self.classes if self.models else None)
            for e in self.entries:
                e.boxes = [
                    d for d in (self._undistorted(d) for d in table.at(e.stamp / 1e9, self.own.sync_tolerance)) if d is not None and d.object in known
                ]
            if not self.models:
                self.warnings.append(f"{self.own.boxes}: no --models: its boxes are left out (every class is unknown)")
            return
        topic = self.sel.detections
        if topic is None:
            return
        series = _Nearest(topic.messages)
        for e in self.entries:
            msg = series.at(e.stamp, self.tolerance_ns)
            if msg is not None:
                e.boxes = [d for d in (self._undistorted(d) for d in boxes_of(msg, known, size, counts)) if d is not None]
        dropped = {k: v for k, v in counts.items() if k != "boxes" and v}
        if dropped:
            self.warnings.append(
                f"{self.path.name}: {topic.name}: of {counts['boxes']} boxes, "
                + ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items())
                + ("" if self.models else " (no --models: every class is unknown)")
            )

    def _undistorted(self, det: Detection) -> Detection | None:
        if self.undistort is None:
            return det
        box = self.undistort.box(det.box)
        return None if box is None else dataclasses.replace(det, box=box)

    def _hypotheses(self) -> tuple[dict[int, list[PoseHypotheses]], dict[str, int] | None]:
        topic = self.sel.hypotheses
        if topic is None:
            return {}, None
        counts = dict.fromkeys(HYPOTHESIS_COUNTS, 0)
        series, known, out = _Nearest(topic.messages), set(self.classes), {}
        for e in self.entries:
            msg = series.at(e.stamp, self.tolerance_ns)
            if msg is not None:
                out[e.stamp] = hypotheses_of(msg, known, counts)
        return out, counts

    # --- frames ---------------------------------------------------------------------------------

    def frame(self, k: int, rgb: np.ndarray | None = None, depth: np.ndarray | None = None) -> Frame:
        e = self.entries[k]
        return Frame(
            index=k,
            image_id=e.stamp,
            timestamp=e.stamp / 1e9,
            rgb=rgb,
            depth=depth,
            detections=list(e.boxes),
            gt_camera_pose=e.gt_camera,
            gt_object_poses=dict(e.gt_objects),
            odometry_pose=e.odometry,
            source=self._source(e),
            intrinsics=self.intrinsics,
        )

    def _source(self, e: Entry) -> str:
        return f"{self.path.name} {self.sel.color.name} #{e.color} ({e.stamp / 1e9:.6f} s)"

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        first = True
        for item in self._frames():
            if isinstance(item, Frame) and first:
                item.warnings[:0] = self.warnings  # the reader's counts reach summary.json with the first frame
                first = False
            yield item

    def _frames(self) -> Iterator[Frame | SkippedFrame]:
        if not self.load_images:
            for k, e in enumerate(self.entries):
                yield SkippedFrame(k, self._source(e), e.skip) if e.skip else self.frame(k)
            return
        yield from _ImageStream(self).frames()


class _Nearest:
    """Messages by stamp: the one nearest a stamp, within a tolerance."""

    def __init__(self, messages: list[tuple[int, Any]]):
        order = sorted(range(len(messages)), key=lambda i: messages[i][0])
        self.stamps = np.array([messages[i][0] for i in order], dtype=np.int64)
        self.messages = [messages[i][1] for i in order]

    def at(self, t: int, tolerance_ns: int) -> Any | None:
        if not len(self.stamps):
            return None
        j = int(nearest_index(self.stamps, np.array([t]))[0])
        return self.messages[j] if abs(int(self.stamps[j]) - t) <= tolerance_ns else None


class _ImageStream:
    """The second read: the colour and depth messages of the frames, in bag order, each frame yielded
    (decoded) once both its messages have come; a frame whose images cannot be used is skipped."""

    def __init__(self, ds: BagDataset):
        self.ds = ds
        sel = ds.sel
        self.want: dict[tuple[str, int], int] = {}
        for k, e in enumerate(ds.entries):
            if e.skip is None:
                self.want[(sel.color.name, e.color)] = k
                if e.depth is not None:
                    self.want[(sel.depth.name, e.depth)] = k
        self.raw: dict[int, dict[str, tuple[str, bytes]]] = {}
        ends = [sel.color.logtimes[e.color] for e in ds.entries] + [sel.depth.logtimes[e.depth] for e in ds.entries if e.depth is not None]
        self.stop = max(ends) + 1

    def frames(self) -> Iterator[Frame | SkippedFrame]:
        ds, sel = self.ds, self.ds.sel
        topics = [sel.color] + ([sel.depth] if sel.depth is not None else [])
        seen = {t.name: 0 for t in topics}
        nxt, broken = 0, None
        reader = open_reader(ds.path)
        try:
            names = {t.name for t in topics}  # this reader's connections (those of the first read belong to its reader)
            for conn, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic in names], stop=self.stop):
                if raw_stamp(raw, reader.is2) is None:
                    continue  # not counted in the first read either
                key = (conn.topic, seen[conn.topic])
                seen[conn.topic] += 1
                k = self.want.get(key)
                if k is not None:
                    self.raw.setdefault(k, {})["color" if conn.topic == sel.color.name else "depth"] = (conn.msgtype, raw)
                while nxt < len(ds.entries) and self._ready(nxt):
                    yield self._item(reader, nxt)
                    nxt += 1
        except Exception as exc:
            broken = f"the bag cannot be read past this point ({_why(exc)})"
        finally:
            reader.close()
        for k in range(nxt, len(ds.entries)):
            yield self._item(None, k, broken or "its images were not found on the second read")

    def _ready(self, k: int) -> bool:
        e = self.ds.entries[k]
        got = self.raw.get(k, {})
        return e.skip is not None or ("color" in got and (e.depth is None or "depth" in got))

    def _item(self, reader, k: int, missing: str | None = None) -> Frame | SkippedFrame:
        ds, e = self.ds, self.ds.entries[k]
        got = self.raw.pop(k, {})
        if e.skip is not None:
            return SkippedFrame(k, ds._source(e), e.skip)
        if reader is None or "color" not in got or (e.depth is not None and "depth" not in got):
            return SkippedFrame(k, ds._source(e), missing or "its images are missing")
        try:
            rgb, depth = self._decode(reader, got)
        except FrameError as exc:
            return SkippedFrame(k, ds._source(e), str(exc))
        return ds.frame(k, rgb, depth)

    def _decode(self, reader, got: dict[str, tuple[str, bytes]]) -> tuple[np.ndarray, np.ndarray | None]:
        ds = self.ds
        K = ds.intrinsics
        try:
            msgtype, raw = got["color"]
            rgb = decode_color(reader.deserialize(raw, msgtype), msgtype)
            depth = None
            if "depth" in got:
                msgtype, raw = got["depth"]
                depth = decode_depth(reader.deserialize(raw, msgtype), msgtype)
        except FrameError:
            raise
        except Exception as exc:
            raise FrameError(f"a damaged image message ({_why(exc)})") from None
        if rgb.shape[:2] != (K.height, K.width):
            raise FrameError(f"its colour image is {rgb.shape[1]}x{rgb.shape[0]}, the camera info's {K.width}x{K.height}")
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise FrameError(
                f"its depth image is {depth.shape[1]}x{depth.shape[0]}, its colour image {rgb.shape[1]}x{rgb.shape[0]} (mismatched colour / depth sizes)"
            )
        if ds.undistort is not None:
            rgb, depth = ds.undistort.color(rgb), None if depth is None else ds.undistort.depth(depth)
        return rgb, depth


def open_bag(spec: str, opts, own: BagOptions | None) -> BagDataset:
    """The `bag` format (workbench.datasets.DATASETS)."""
    return BagDataset(Path(spec), own or BagOptions(), frames=opts.frames, load_images=opts.images)
