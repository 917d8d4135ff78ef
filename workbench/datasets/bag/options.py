"""The bag format's own options (light: nothing of rosbags is imported)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from workbench.core.options import option, switch
from workbench.datasets.bag.reader import BAG_SUFFIXES, DEFAULT_SYNC_TOLERANCE
from workbench.datasets.user_objects import ObjectOptions

log = logging.getLogger("workbench.bag")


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
