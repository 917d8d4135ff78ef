"""Plain data records passed between the stages. No gtsam, torch or rerun here.

Poses are 4x4 float64 matrices; see `workbench.geometry` for the conventions
(quaternions (w, x, y, z) with w >= 0, T_wc camera-in-world, T_co object-in-camera).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """Pixel coordinates (M, 2) of camera-frame points (M, 3); z must be > 0."""
        z = points_c[:, 2]
        return np.stack([self.fx * points_c[:, 0] / z + self.cx, self.fy * points_c[:, 1] / z + self.cy], axis=1)


@dataclass(frozen=True)
class Symmetry:
    """What makes an object's pose ambiguous, in the object frame.

    axis: continuous rotational symmetry about this axis (can, bowl), or None.
    discrete: rotations (3x3) that map the object onto itself or a look-alike (box flips,
        the clamp's mirror pose); the identity is not listed.
    feature: for objects that are symmetric about `axis` except for one feature (the mug's
        handle): the feature's direction. The object is unambiguous when the feature faces
        the camera and ambiguous about `axis` when it is hidden.
    feature_hidden_cos: the feature counts as hidden when the cosine between the feature and
        the direction to the camera, both projected on the plane normal to `axis`, is below this.
    adds: whether ADD-S (not ADD) is this object's metric.
    """

    axis: tuple[float, float, float] | None = None
    discrete: tuple[tuple[tuple[float, ...], ...], ...] = ()
    feature: tuple[float, float, float] | None = None
    feature_hidden_cos: float = -0.5
    adds: bool = False

    @property
    def is_ambiguous(self) -> bool:
        return self.axis is not None or len(self.discrete) > 0

    def discrete_rotations(self) -> list[np.ndarray]:
        return [np.array(R, dtype=np.float64) for R in self.discrete]


@dataclass
class ObjectModel:
    name: str
    points: np.ndarray  # (M, 3) model points in the object frame, metres
    mesh: Any = None  # trimesh.Trimesh in the same frame, or None
    diameter: float = 0.0
    symmetry: Symmetry = field(default_factory=Symmetry)
    color: tuple[int, int, int] = (200, 200, 200)


@dataclass
class Detection:
    object: str  # class name
    box: tuple[float, float, float, float]  # x1, y1, x2, y2 in pixels
    visibility: float | None = None  # visible fraction of the object, where known
    score: float = 1.0

    @property
    def area(self) -> float:
        x1, y1, x2, y2 = self.box
        return max(0.0, x2 - x1) * max(0.0, y2 - y1)


@dataclass
class Frame:
    index: int  # 0-based position in the sequence
    timestamp: float | None = None  # seconds, where the dataset has them
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no reading
    label: np.ndarray | None = None  # (H, W) uint8/uint16 class index image (dataset's own indexing)
    detections: list[Detection] = field(default_factory=list)
    gt_camera_pose: np.ndarray | None = None  # T_wc
    gt_object_poses: dict[str, np.ndarray] = field(default_factory=dict)  # name -> T_co
    odometry_pose: np.ndarray | None = None  # camera pose in the odometry's own frame
    source: str = ""  # file or frame id, for messages
    warnings: list[str] = field(default_factory=list)  # problems the reader worked around

    def detection(self, name: str) -> Detection | None:
        return next((d for d in self.detections if d.object == name), None)


@dataclass
class PoseHypotheses:
    """N pose hypotheses camera->object (T_co) for one object in one frame."""

    object: str
    poses: np.ndarray  # (N, 4, 4)
    weights: np.ndarray | None = None  # (N,), sums to 1; None = equal weights

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
            if len(w) != len(self.poses) or np.any(~np.isfinite(w)) or np.any(w <= 0):
                raise ValueError(
                    f"{self.object}: hypothesis weights must be {len(self.poses)} finite values > 0, got {np.round(w, 6).tolist()} "
                    "(a weight of 0 would make the max-mixture's -log w infinite: leave that hypothesis out instead)"
                )
            self.weights = w / w.sum()

    @property
    def n(self) -> int:
        return len(self.poses)

    def weights_or_equal(self) -> np.ndarray:
        return np.full(self.n, 1.0 / self.n) if self.weights is None else self.weights


@dataclass
class SkippedFrame:
    """A frame a reader could not use; the run goes on and counts it."""

    index: int
    source: str
    reason: str

    def __str__(self) -> str:
        return f"frame {self.index} ({self.source}): {self.reason}"
