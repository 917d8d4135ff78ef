"""A bag's topics: what each holds, its listing, and the choice of one topic of each kind."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.datasets.bag.decoding import compressed_size
from workbench.datasets.bag.options import BagOptions
from workbench.datasets.bag.reader import (
    CAMERA_INFO,
    COLOR_ENCODINGS,
    COMPRESSED,
    DEPTH_ENCODINGS,
    DETECTIONS_2D,
    DETECTIONS_3D,
    IMAGE,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    SMALL_TYPES,
    TF,
    _stamp_of,
    _why,
    open_reader,
    raw_stamp,
)
from workbench.datasets.base import DatasetError

log = logging.getLogger("workbench.bag")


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
    depth = _select_depth(path, topics, own, color)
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


def _select_depth(path: Path, topics: dict[str, Topic], own: BagOptions, color: Topic) -> Topic | None:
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
    return depth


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
