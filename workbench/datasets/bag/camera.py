"""The camera of a bag: its CameraInfo's intrinsics and, where it has distortion, the undistortion
every image and box gets."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.core.records import CameraIntrinsics
from workbench.datasets.bag.topics import Topic
from workbench.datasets.base import DatasetError

log = logging.getLogger("workbench.bag")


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
