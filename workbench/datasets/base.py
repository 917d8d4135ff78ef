"""What every dataset reader offers; `open_dataset` picks one by name or path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

from workbench.core.errors import InputError, WorkbenchError
from workbench.core.geometry import transform_points
from workbench.core.records import IN_FRONT_M, CameraIntrinsics, Detection, Frame, ObjectModel, SkippedFrame


class DatasetError(WorkbenchError, RuntimeError):
    """A problem that stops the run (not a dataset, missing video, unreadable model, ...)."""


class FrameError(InputError):
    """One frame's files are unusable; the run skips it."""


@dataclass
class OdometryNoise:
    """Per-frame odometry standard deviations the back end assumes: radians, metres."""

    rotation: float = 0.01
    translation: float = 0.01

    def sigmas(self) -> np.ndarray:
        return np.array([self.rotation] * 3 + [self.translation] * 3)


class Dataset(Protocol):
    name: str
    intrinsics: CameraIntrinsics
    models: dict[str, ObjectModel]
    classes: list[str]  # class index i (1-based, as in label images) is classes[i - 1]
    odometry_noise: OdometryNoise
    gt_landmarks: dict[str, np.ndarray]  # static object world poses T_wo, where known
    has_odometry: bool  # frames carry odometry_pose
    object_scale: float  # object size / YCB-Video's (scales PoseCNN's thresholds: the built-in scene is x5)
    odometry_source: str | None  # "file", "rgbd" (estimated from the frames), None: none
    scene_id: int  # the scene id of its BOP results rows (BOP's own; a YCB-Video video's number; else 0)
    obj_ids: dict[str, int]  # name -> BOP obj_id
    has_camera_truth: bool  # frames may carry gt_camera_pose (False: a robot's own recording; metrics that need it are absent)
    has_object_truth: bool  # frames may carry gt_object_poses
    default_frontend: str | None  # a front end the dataset brings its own hypotheses for (a bag's Detection3DArray); None: none
    absolute_stamps: bool  # frame stamps are wall-clock times (epoch seconds: a bag, a TUM sequence), not seconds from the start
    has_boxes: bool  # its frames bring the objects' boxes (False: a detector gives them, where one knows the objects)

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame | SkippedFrame]: ...

    def odometry_summary(self) -> dict | None:
        """How its odometry was made, for summary.json (RGB-D odometry: steps, failures); None: read from a file."""
        ...


class DatasetDefaults:
    """What most readers share: real-size objects, odometry from a file, obj_id = class index + 1
    (YCB-Video class i is BOP ycbv obj_id i), scene 0. A reader overrides what differs."""

    object_scale = 1.0
    scene_id = 0
    has_camera_truth = True
    has_object_truth = True
    default_frontend = None
    absolute_stamps = False
    has_boxes = True

    @property
    def odometry_source(self) -> str | None:
        return "file" if self.has_odometry else None

    @property
    def obj_ids(self) -> dict[str, int]:
        return {n: i + 1 for i, n in enumerate(self.classes)}

    def odometry_summary(self) -> dict | None:
        return None


class FramesFromFiles:
    """A reader of one folder of numbered frames (YCB-Video's video, a BOP scene): frame k is
    `self._frame(k, self.ids[k])`; one whose files cannot be used (FrameError) is skipped, named."""

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        for k, fid in enumerate(self.ids):
            try:
                yield self._frame(k, fid)
            except FrameError as exc:
                yield SkippedFrame(k, f"{self.dir}/{fid:06d}", str(exc))


def label_box(label: np.ndarray, value: int) -> tuple[float, float, float, float] | None:
    """The pixel box (x1, y1, x2, y2; x2, y2 exclusive) of `label == value`, None where no pixel has it.
    Rows first, then columns within those rows: 20x np.nonzero's index arrays on a 640x480 frame."""
    mask = label == value
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask[rows[0] : rows[-1] + 1].any(axis=0))
    return (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def whole_box(K: CameraIntrinsics, points: np.ndarray, T_co: np.ndarray) -> tuple[float, float, float, float]:
    """The whole object's projected box, clipped to the image (amodal, as YCB-Video's -box.txt and
    BOP's bbox_obj: an occluded object keeps its full box)."""
    pc = transform_points(T_co, points)
    uv = K.project(pc[pc[:, 2] > IN_FRONT_M])
    x1, y1 = np.clip(uv.min(axis=0), 0, [K.width, K.height])
    x2, y2 = np.clip(uv.max(axis=0), 0, [K.width, K.height])
    return float(x1), float(y1), float(x2), float(y2)


def in_view_detection(K: CameraIntrinsics, name: str, points: np.ndarray, T_co: np.ndarray, min_fraction: float) -> Detection | None:
    """A detection for frames without images: the object counts as seen where at least
    `min_fraction` of its model points lie in front of the camera and inside the image."""
    pc = transform_points(T_co, points)
    front = pc[:, 2] > IN_FRONT_M
    if front.sum() < min_fraction * len(pc):
        return None
    uv = K.project(pc[front])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    frac = float(inside.sum() / len(pc))
    if frac < min_fraction:
        return None
    (x1, y1), (x2, y2) = uv[inside].min(axis=0), uv[inside].max(axis=0)
    return Detection(name, (float(x1), float(y1), float(x2), float(y2)), visibility=frac)
