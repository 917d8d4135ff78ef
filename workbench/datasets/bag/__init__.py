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

from workbench.datasets.bag.camera import Undistort, camera_of  # noqa: F401
from workbench.datasets.bag.dataset import BagDataset, Entry, open_bag  # noqa: F401
from workbench.datasets.bag.decoding import COMPRESSED_DEPTH_HEADER, compressed_size, decode_color, decode_depth  # noqa: F401
from workbench.datasets.bag.messages import HYPOTHESIS_COUNTS, boxes_of, hypotheses_of  # noqa: F401
from workbench.datasets.bag.options import BagOptions, is_bag  # noqa: F401
from workbench.datasets.bag.poses import PoseSeries, TfTree, pair_stamps  # noqa: F401
from workbench.datasets.bag.reader import (  # noqa: F401
    BAG_SUFFIXES,
    CAMERA_INFO,
    COLOR_ENCODINGS,
    COMPRESSED,
    DEFAULT_SYNC_TOLERANCE,
    DEPTH_ENCODINGS,
    DETECTIONS_2D,
    DETECTIONS_3D,
    IMAGE,
    ODOMETRY,
    ODOMETRY_MAX_GAP_S,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    SMALL_TYPES,
    TF,
    TF2_MSGS,
    VISION_MSGS,
    open_reader,
    pose_matrix,
    raw_stamp,
    typestore,
)
from workbench.datasets.bag.topics import Selection, Topic, bag_default_frontend, listing, scan, select, topic_listing  # noqa: F401
