"""What the writer process is told: once, the recording's layout (`RecordingLayout`); then one
message per frame, log line, final estimate and the close. Plain arrays only (pickled through its pipe)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.core.records import CameraIntrinsics, Detection, FrameErrors, ObjectModel, PoseHypotheses, SwitchEvent


@dataclass(frozen=True)
class ModelLayout:
    """What the writer draws of one object model: subsets of its points (3D and projected)."""

    points: np.ndarray  # (M, 3) float32
    points_2d: np.ndarray  # (M', 3) float64, fewer: the ones projected onto the image
    color: tuple[int, int, int]
    diameter: float


@dataclass
class RecordingLayout:
    """What the writer needs to know once: the back ends and their colours, the models, the camera."""

    backends: tuple[str, ...] = ()
    focus: str | None = None  # the back end shown in 3D and projected on the image
    colors: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # back end / trajectory -> colour
    show_frontend: bool = False  # log the front end's hypotheses before ICP too (with --icp)
    objects: list | None = None  # ground-truth landmark positions (the 3D eye)
    models: dict[str, ModelLayout] = field(default_factory=dict)
    intrinsics: CameraIntrinsics | None = None
    depth_step: int = 2  # depth is logged at 1/depth_step resolution (keeps recordings small)
    trajectory_every: int = 10  # frames between whole-trajectory logs
    columns_every: int = 50  # frames of transforms / scalars buffered before one send_columns per entity
    columns_seconds: float | None = None  # ... or this long (set for a live viewer, so that it lags at most about this much)
    absent: dict[str, str] = field(default_factory=dict)  # error series without ground truth -> why (shown in place of its plot)
    absolute_time: bool = False  # the frames' times are wall-clock stamps: also on a `timestamp` timeline (shown as dates)
    failures: bool = False  # the run will mark its failures (FailureMarks at the end): the layout shows their series


def layout_models(models: dict[str, ObjectModel], points_3d: int = 100, points_2d: int = 40) -> dict[str, ModelLayout]:
    return {
        n: ModelLayout(
            points=m.points[:: max(1, len(m.points) // points_3d)].astype(np.float32),
            points_2d=m.points[:: max(1, len(m.points) // points_2d)].astype(np.float64),
            color=tuple(int(c) for c in m.color),
            diameter=float(m.diameter),
        )
        for n, m in models.items()
    }


# -- messages from the run to the writer process (pickled through its pipe) -----------------------
@dataclass(frozen=True)
class TextMessage:
    text: str
    level: str = "INFO"


@dataclass(frozen=True)
class StepMessage:
    """One back end's part of a frame."""

    camera: np.ndarray  # online T_wc
    landmarks: dict[str, np.ndarray]  # online T_wo
    active: dict[str, int | None]  # object -> component in use
    has_branches: bool  # per-branch status exists (max-mixture, hybrid)
    switches: tuple[SwitchEvent, ...]
    errors: FrameErrors


@dataclass(frozen=True)
class FrameMessage:
    """One frame, as plain arrays: the writer builds every Rerun archetype itself."""

    frame: int
    time: float | None
    intrinsics: CameraIntrinsics | None  # the frame's own camera (BOP); None: the layout's
    gt_camera: np.ndarray | None  # T_wc
    rgb: np.ndarray | None
    depth: np.ndarray | None  # at 1/depth_step resolution
    detections: tuple[Detection, ...]
    gt_objects: dict[str, np.ndarray]  # T_wo
    frontend: tuple[PoseHypotheses, ...]  # before ICP
    hypotheses: tuple[PoseHypotheses, ...]  # what the back ends used
    odometry_camera: np.ndarray | None
    steps: dict[str, StepMessage]


@dataclass(frozen=True)
class FinalMessage:
    trajectories: dict[str, np.ndarray]  # name -> (N, 3) positions
    landmarks: dict[str, dict[str, np.ndarray]]  # back end -> object -> T_wo
    switches: dict[str, tuple[SwitchEvent, ...]] = field(default_factory=dict)  # back end -> its final re-check's switches


@dataclass(frozen=True)
class FailureMarks:
    """The failures of the focus back end, for the `frame` timeline (workbench.analysis.failures.failure_marks)."""

    backend: str
    kinds: tuple[str, ...]  # one series each
    frames: np.ndarray  # (F,) every frame with an observation
    counts: np.ndarray  # (F, len(kinds)) failures of each kind at each frame
    entries: tuple[tuple[int, str, str, str, str], ...]  # (frame, kind, object, level, text): one text-log entry per failure


@dataclass(frozen=True)
class CloseMessage:
    pass


Message = TextMessage | FrameMessage | FinalMessage | FailureMarks | CloseMessage
