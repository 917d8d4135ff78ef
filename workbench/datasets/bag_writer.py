"""Frames written as a robot recording, with exactly the messages `workbench.datasets.bag` reads:
a ROS 2 bag (MCAP storage, the message definitions in it) or a ROS 1 bag, by `rosbags`.

    python -m workbench.generate synthetic --format mcap --out DIR      # DIR/synthetic/ (metadata.yaml + synthetic.mcap)
    python -m workbench.generate synthetic --format rosbag1 --out DIR   # DIR/synthetic.bag
    # both: DIR/models/<class>/points.xyz + textured_simple.obj (--models DIR/models)

Topics (TOPICS), every message stamped with its frame's stamp (header and bag time alike):

  /camera/color/image_raw                    sensor_msgs/Image rgb8 (or bgr8; CompressedImage "rgb8; jpeg compressed bgr8" / png)
  /camera/aligned_depth_to_color/image_raw   sensor_msgs/Image 32FC1, metres (exact); or 16UC1 mm (within 0.5 mm), or
                                             CompressedImage "16UC1; compressedDepth png" / "32FC1; compressedDepth png"
  /camera/color/camera_info                  sensor_msgs/CameraInfo (plumb_bob, no distortion), one per frame
  /odom                                      nav_msgs/Odometry: frame odom, child the camera's optical frame, the dataset's odometry
  /detections                                vision_msgs/Detection2DArray: each box, class_id = class, score = 1
  /hypotheses                                vision_msgs/Detection3DArray (only with `hypotheses`): one Detection3D per object,
                                             each hypothesis a result (pose T_co, score = its weight)
  /tf                                        tf2_msgs/TFMessage: world -> camera_gt, the camera's true pose
  /tf_static                                 world -> <class>, each object's true pose (once, at the first stamp)

All frames are in the camera's optical frame `camera_color_optical_frame` (OpenCV axes).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from workbench.core.geometry import matrix_to_quat
from workbench.core.records import CameraIntrinsics, Frame, ObjectModel, PoseHypotheses
from workbench.datasets.base import DatasetError

TOPICS = {
    "color": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "odometry": "/odom",
    "detections": "/detections",
    "hypotheses": "/hypotheses",
    "tf": "/tf",
    "tf_static": "/tf_static",
}
CAMERA_FRAME, GROUNDTRUTH_FRAME, WORLD_FRAME, ODOMETRY_FRAME = "camera_color_optical_frame", "camera_gt", "world", "odom"
BAG_FORMATS = ("mcap", "rosbag1")  # what `generate --format` offers; "sqlite3" (a ROS 2 bag with .db3 storage) too, for tests
COLOR_FORMATS = ("rgb8", "bgr8", "jpeg", "png")
DEPTH_FORMATS = ("32FC1", "16UC1", "16UC1; compressedDepth png", "32FC1; compressedDepth png")
COMPRESSED_DEPTH_Z0, COMPRESSED_DEPTH_MAX = 100.0, 10.0  # compressed_depth_image_transport's defaults (depth_quantization, depth_max)


class _Out:
    """One bag being written: its connections, messages built from the typestore's classes."""

    def __init__(self, path: Path, fmt: str):
        from workbench.datasets.bag import typestore

        if fmt not in BAG_FORMATS + ("sqlite3",):
            raise DatasetError(f"bag format {fmt!r}: choose from {', '.join(BAG_FORMATS)}")
        self.ros2 = fmt != "rosbag1"
        self.ts = typestore(self.ros2)
        self.T = self.ts.types
        if self.ros2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.w = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
        else:
            from rosbags.rosbag1 import Writer

            self.w = Writer(path)
        self.w.open()
        self.conns: dict[str, Any] = {}

    def write(self, topic: str, msgtype: str, stamp: int, msg: Any) -> None:
        if topic not in self.conns:
            kw = {} if self.ros2 or not topic.endswith("tf_static") else {"latching": 1}
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts, **kw)
        data = self.ts.serialize_cdr(msg, msgtype) if self.ros2 else self.ts.serialize_ros1(msg, msgtype)
        self.w.write(self.conns[topic], stamp, data)

    def close(self) -> None:
        self.w.close()

    def make(self, msgtype: str, **fields: Any) -> Any:
        """A message of `msgtype` from fields named as in ROS 2 (ROS 1's CameraInfo spells D, K, R, P)."""
        names = {f[0] for f in self.ts.fielddefs[msgtype][1]}
        return self.T[msgtype](**{(k if k in names else k.upper()): v for k, v in fields.items()})

    def header(self, stamp: int, frame_id: str) -> Any:
        t = self.T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
        return self.make("std_msgs/msg/Header", stamp=t, frame_id=frame_id, **({} if self.ros2 else {"seq": 0}))

    def pose(self, T: np.ndarray) -> Any:
        q = matrix_to_quat(T[:3, :3])
        return self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](*map(float, T[:3, 3])),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
        )

    def transform(self, stamp: int, parent: str, child: str, T: np.ndarray) -> Any:
        q = matrix_to_quat(T[:3, :3])
        tr = self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](*map(float, T[:3, 3])),
            rotation=self.T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
        )
        return self.T["geometry_msgs/msg/TransformStamped"](header=self.header(stamp, parent), child_frame_id=child, transform=tr)

    def with_covariance(self, T: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(T), covariance=np.zeros(36))


def compressed_depth(depth: np.ndarray, fmt: str) -> bytes:
    """compressed_depth_image_transport's payload: its 12-byte header, then the PNG (16UC1: mm;
    32FC1: the inverse depth A / d + B quantised to uint16, 0 beyond COMPRESSED_DEPTH_MAX)."""
    import cv2

    if fmt.startswith("32FC1"):
        a = COMPRESSED_DEPTH_Z0 * (COMPRESSED_DEPTH_Z0 + 1.0)
        b = 1.0 - a / COMPRESSED_DEPTH_MAX
        with np.errstate(divide="ignore"):
            inv_depth = np.where((depth > 0) & (depth < COMPRESSED_DEPTH_MAX), a / np.maximum(depth, 1e-9) + b, 0)
        img, params = np.clip(inv_depth, 0, 65535).astype(np.uint16), (a, b)
    else:
        img, params = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16), (0.0, 0.0)
    ok, png = cv2.imencode(".png", img)
    assert ok
    return struct.pack("<iff", 0, *params) + png.tobytes()


def _image_messages(out: _Out, stamp: int, frame: Frame, color: str, depth: str, topics: dict[str, str] = TOPICS) -> list[tuple[str, str, Any]]:
    import cv2

    hdr = out.header(stamp, CAMERA_FRAME)
    msgs = []
    if frame.rgb is not None:
        if color in ("rgb8", "bgr8"):
            msgs.append(_raw_image(out, topics["color"], hdr, frame.rgb if color == "rgb8" else frame.rgb[:, :, ::-1], color))
        else:
            data = cv2.imencode(".jpg" if color == "jpeg" else ".png", frame.rgb[:, :, ::-1])[1].reshape(-1)
            msgs.append(_compressed_image(out, topics["color"], hdr, f"rgb8; {color} compressed bgr8", data))
    if frame.depth is not None:
        if "compressedDepth" in depth:
            msgs.append(_compressed_image(out, topics["depth"], hdr, depth, np.frombuffer(compressed_depth(frame.depth, depth), dtype=np.uint8)))
        else:
            px = frame.depth.astype("<f4") if depth == "32FC1" else np.clip(np.rint(frame.depth * 1000.0), 0, 65535).astype("<u2")
            msgs.append(_raw_image(out, topics["depth"], hdr, px, depth))
    return msgs


def _raw_image(out: _Out, topic: str, hdr: Any, px: np.ndarray, encoding: str) -> tuple[str, str, Any]:
    """A sensor_msgs/Image of the pixels `px` (H x W or H x W x C), row-major, little-endian."""
    px = np.ascontiguousarray(px)
    h, w = px.shape[:2]
    step = px.itemsize * (px.shape[2] if px.ndim == 3 else 1) * w
    msg = out.make(
        "sensor_msgs/msg/Image", header=hdr, height=h, width=w, encoding=encoding, is_bigendian=0, step=step, data=px.reshape(-1).view(np.uint8)
    )
    return topic, "sensor_msgs/msg/Image", msg


def _compressed_image(out: _Out, topic: str, hdr: Any, fmt: str, data: np.ndarray) -> tuple[str, str, Any]:
    return topic, "sensor_msgs/msg/CompressedImage", out.make("sensor_msgs/msg/CompressedImage", header=hdr, format=fmt, data=data)


def _camera_info(out: _Out, stamp: int, K: CameraIntrinsics, distortion: tuple[str, np.ndarray] | None = None) -> Any:
    P = np.zeros((3, 4))
    P[:3, :3] = K.K
    model, D = distortion or ("plumb_bob", np.zeros(5))
    roi = out.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return out.make(
        "sensor_msgs/msg/CameraInfo",
        header=out.header(stamp, CAMERA_FRAME),
        height=K.height,
        width=K.width,
        distortion_model=model,
        d=np.asarray(D, dtype=np.float64),
        k=K.K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def _odometry(out: _Out, stamp: int, T: np.ndarray) -> Any:
    V = out.T["geometry_msgs/msg/Vector3"]
    twist = out.T["geometry_msgs/msg/TwistWithCovariance"](
        twist=out.T["geometry_msgs/msg/Twist"](linear=V(0.0, 0.0, 0.0), angular=V(0.0, 0.0, 0.0)), covariance=np.zeros(36)
    )
    return out.make(
        "nav_msgs/msg/Odometry", header=out.header(stamp, ODOMETRY_FRAME), child_frame_id=CAMERA_FRAME, pose=out.with_covariance(T), twist=twist
    )


def _result(out: _Out, name: str, score: float, T: np.ndarray | None = None) -> Any:
    return out.T["vision_msgs/msg/ObjectHypothesisWithPose"](
        hypothesis=out.T["vision_msgs/msg/ObjectHypothesis"](class_id=name, score=float(score)),
        pose=out.with_covariance(np.eye(4) if T is None else T),
    )


def _detections(out: _Out, stamp: int, frame: Frame) -> Any:
    hdr, dets = out.header(stamp, CAMERA_FRAME), []
    for d in frame.detections:
        x1, y1, x2, y2 = d.box
        center = out.T["vision_msgs/msg/Pose2D"](position=out.T["vision_msgs/msg/Point2D"](x=(x1 + x2) / 2, y=(y1 + y2) / 2), theta=0.0)
        bbox = out.T["vision_msgs/msg/BoundingBox2D"](center=center, size_x=x2 - x1, size_y=y2 - y1)
        dets.append(
            out.T["vision_msgs/msg/Detection2D"](header=hdr, results=[_result(out, d.object, 1.0 if d.score is None else d.score)], bbox=bbox, id="")
        )
    return out.T["vision_msgs/msg/Detection2DArray"](header=hdr, detections=dets)


def _hypotheses(out: _Out, stamp: int, hyps: list[PoseHypotheses]) -> Any:
    hdr, dets = out.header(stamp, CAMERA_FRAME), []
    for h in hyps:
        bbox = out.T["vision_msgs/msg/BoundingBox3D"](center=out.pose(h.poses[0]), size=out.T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0))
        results = [_result(out, h.object, w, T) for T, w in zip(h.poses, h.weights_or_equal())]
        dets.append(out.T["vision_msgs/msg/Detection3D"](header=hdr, results=results, bbox=bbox, id=h.object))
    return out.T["vision_msgs/msg/Detection3DArray"](header=hdr, detections=dets)


def stamp_ns(frame: Frame) -> int:
    return int(round(frame.stamp * 1e9))


def write_bag(
    path: Path,
    frames: Iterable[Frame],
    intrinsics: CameraIntrinsics,
    fmt: str = "mcap",
    *,
    landmarks: dict[str, np.ndarray] | None = None,
    color: str = "rgb8",
    depth: str = "32FC1",
    hypotheses: Callable[[Frame], list[PoseHypotheses]] | None = None,
    groundtruth: bool = True,
    odometry: bool = True,
    boxes: bool = True,
    topics: dict[str, str] | None = None,
    distortion: tuple[str, np.ndarray] | None = None,
) -> Path:
    """Write `frames` as a bag at `path` (mcap: a ROS 2 bag folder; rosbag1: a .bag file); `landmarks`:
    the objects' true world poses (tf_static), `hypotheses(frame)`: a front end whose output is the
    Detection3DArray topic. Frames without images, odometry or ground truth leave those messages out.
    `topics` renames topics (TOPICS' keys); `distortion`: the camera info's (model, D) instead of none."""
    topics = TOPICS | (topics or {})
    path = Path(path)
    if fmt == "rosbag1" and path.suffix != ".bag":
        path = path.with_name(path.name + ".bag")  # rosbags (and ROS) know a ROS 1 bag by its suffix
    if color not in COLOR_FORMATS or depth not in DEPTH_FORMATS:
        raise DatasetError(f"colour {color!r} / depth {depth!r}: choose from {', '.join(COLOR_FORMATS)} / {', '.join(DEPTH_FORMATS)}")
    try:
        out = _Out(path, fmt)
    except DatasetError:
        raise
    except Exception as exc:  # rosbags' WriterError: the path exists
        raise DatasetError(f"{path}: cannot write the bag there ({exc})") from None
    first = True
    try:
        for frame in frames:
            t = stamp_ns(frame)
            if groundtruth:
                _write_truth(out, topics, t, frame, landmarks if first else None)
            first = False
            out.write(topics["camera_info"], "sensor_msgs/msg/CameraInfo", t, _camera_info(out, t, frame.intrinsics or intrinsics, distortion))
            for topic, msgtype, msg in _image_messages(out, t, frame, color, depth, topics):
                out.write(topic, msgtype, t, msg)
            if odometry and frame.odometry_pose is not None:
                out.write(topics["odometry"], "nav_msgs/msg/Odometry", t, _odometry(out, t, frame.odometry_pose))
            if boxes:
                out.write(topics["detections"], "vision_msgs/msg/Detection2DArray", t, _detections(out, t, frame))
            if hypotheses is not None:
                out.write(topics["hypotheses"], "vision_msgs/msg/Detection3DArray", t, _hypotheses(out, t, hypotheses(frame)))
    finally:
        out.close()
    return path


def _write_truth(out: _Out, topics: dict[str, str], t: int, frame: Frame, landmarks: dict[str, np.ndarray] | None) -> None:
    """The objects' true poses (tf_static, with the first frame) and the true camera (tf)."""
    tf = "tf2_msgs/msg/TFMessage"
    if landmarks:
        out.write(topics["tf_static"], tf, t, out.T[tf](transforms=[out.transform(t, WORLD_FRAME, name, T) for name, T in landmarks.items()]))
    if frame.gt_camera_pose is not None:
        out.write(topics["tf"], tf, t, out.T[tf](transforms=[out.transform(t, WORLD_FRAME, GROUNDTRUTH_FRAME, frame.gt_camera_pose)]))


def write_models(models: dict[str, ObjectModel], folder: Path) -> None:
    """Each model as folder/<class>/points.xyz (and textured_simple.obj with its print where it has a mesh): what --models reads."""
    from workbench.core.objects import write_model_folders

    write_model_folders(models, folder)


def generate_bag(config, root: Path, fmt: str, progress: bool = True, **kw: Any) -> tuple[Path, str]:
    """The built-in scene (workbench.datasets.synthetic, `config`) as a bag under `root` (see the
    module's docstring) with its models; (the bag's path, the command that runs it)."""
    from tqdm import tqdm

    from workbench.datasets.synthetic import SyntheticDataset

    config.render = True
    ds = SyntheticDataset(config)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    write_models(ds.models, root / "models")
    bag = root / ("synthetic" if fmt == "mcap" else "synthetic.bag")
    frames = tqdm(ds, total=len(ds), desc="generate", unit="frame", disable=not progress)
    write_bag(bag, frames, ds.intrinsics, fmt, landmarks=ds.gt_landmarks, **kw)
    noise = ds.odometry_noise
    return bag, (
        f"python -m workbench.process {bag} --models {root / 'models'} --groundtruth-frame {GROUNDTRUTH_FRAME} "
        f"--odometry-sigmas {noise.rotation:.6g},{noise.translation:.6g}"
    )
