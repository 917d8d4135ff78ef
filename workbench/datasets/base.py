"""What every dataset reader offers; `open_dataset` picks one by name or path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

from workbench.records import CameraIntrinsics, Frame, ObjectModel, SkippedFrame


class DatasetError(RuntimeError):
    """A problem that stops the run (not a dataset, missing video, unreadable model, ...)."""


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

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame | SkippedFrame]: ...
