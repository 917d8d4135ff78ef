"""Plain data records passed between the stages. No gtsam, torch or rerun here.

Poses are 4x4 float64 matrices; see `workbench.core.geometry` for the conventions
(quaternions (w, x, y, z) with w >= 0, T_wc camera-in-world, T_co object-in-camera).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

# A point counts as in front of the camera beyond this depth: nearer, its projection is far off
# the image and unstable, and it is no visible object's (boxes, detections, drawn hypotheses).
IN_FRONT_M = 0.05
# The floor under a front end's hypothesis weights (MHPE's softmax can underflow; a BOP score,
# relative to its group's best, can be 0 or negative): the back ends take -log w.
MIN_WEIGHT = 1e-6
# A hypothesis's pose in tables (hypotheses.parquet, hypothesis files): quaternion (w, x, y, z), translation (m).
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
TRANSLATION_COLUMNS = ("tx", "ty", "tz")
POSE_COLUMNS = QUATERNION_COLUMNS + TRANSLATION_COLUMNS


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
        """Pixel coordinates (M, 2) of camera-frame points (M, 3); z must be > 0 (see IN_FRONT_M)."""
        z = points_c[:, 2]
        return np.stack([self.fx * points_c[:, 0] / z + self.cx, self.fy * points_c[:, 1] / z + self.cy], axis=1)


@dataclass(frozen=True)
class Symmetry:
    """What makes an object's pose ambiguous, in the object frame.

    axis: continuous rotational symmetry about this axis (can, bowl), or None.
    discrete: rotations (3x3) that map the object onto itself or a look-alike (box flips,
        the clamp's mirror pose); the identity is not listed.
    discrete_offsets: the translation (metres, object frame) that goes with each discrete
        rotation (BOP's `symmetries_discrete` are 4x4: x -> R x + t); empty = all zero.
    feature: for objects that are symmetric about `axis` except for one feature (the mug's
        handle): the feature's direction. The object is unambiguous when the feature faces
        the camera and ambiguous about `axis` when it is hidden.
    feature_hidden_cos: the feature counts as hidden when the cosine between the feature and
        the direction to the camera, both projected on the plane normal to `axis`, is below this.
    adds: whether ADD-S (not ADD) is this object's metric.
    """

    axis: tuple[float, float, float] | None = None
    discrete: tuple[tuple[tuple[float, ...], ...], ...] = ()
    discrete_offsets: tuple[tuple[float, float, float], ...] = ()
    feature: tuple[float, float, float] | None = None
    feature_hidden_cos: float = -0.5
    adds: bool = False

    @property
    def is_ambiguous(self) -> bool:
        return self.axis is not None or len(self.discrete) > 0

    def discrete_rotations(self) -> list[np.ndarray]:
        return [np.array(R, dtype=np.float64) for R in self.discrete]

    def discrete_transforms(self) -> list[np.ndarray]:
        """The discrete symmetries as 4x4 transforms of the object frame (identity not included)."""
        out = []
        for k, R in enumerate(self.discrete_rotations()):
            T = np.eye(4)
            T[:3, :3] = R
            if k < len(self.discrete_offsets):
                T[:3, 3] = self.discrete_offsets[k]
            out.append(T)
        return out


# Textures are held at most this many pixels a side (larger maps are downsampled on load): a
# 4096² map is 48 MB in memory and a render of a 640x480 frame samples it at far less than that.
MAX_TEXTURE_SIDE = 2048


@dataclass(frozen=True, eq=False)
class Appearance:
    """What an object looks like, per vertex of its mesh (`ObjectModel.mesh`): a texture map with
    UVs (an OBJ's `map_Kd`, a glTF's base colour texture) or colours (a BOP PLY's vertex colours).

    texture: (H, W, 3) uint8, row 0 the image's top row (as image files store it), or None.
    uv: (V, 2) float32 texture coordinates per mesh vertex, OpenGL's convention (v = 0 at the
        texture's bottom row; OBJ and trimesh use it), with `texture`.
    vertex_colors: (V, 3) uint8 per mesh vertex, where there is no texture.
    source: the file the appearance came from (for messages).
    """

    texture: np.ndarray | None = None
    uv: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    source: str = ""

    @property
    def kind(self) -> str:
        return "texture" if self.texture is not None else "vertex colours"


@dataclass
class ObjectModel:
    name: str
    points: np.ndarray  # (M, 3) model points in the object frame, metres
    mesh: trimesh.Trimesh | None = None  # in the same frame
    diameter: float = 0.0
    symmetry: Symmetry = field(default_factory=Symmetry)
    color: tuple[int, int, int] = (200, 200, 200)
    appearance: Appearance | None = None  # its print, where the model file has one (None: rendered with a pattern)
    appearance_problem: str | None = None  # why a texture the model names was not used (missing, unreadable, absurd)


@dataclass
class Detection:
    object: str  # class name
    box: tuple[float, float, float, float]  # x1, y1, x2, y2 in pixels
    visibility: float | None = None  # visible fraction of the object, where known
    score: float | None = None  # the detector's confidence, where a detector gave the box


@dataclass
class Frame:
    index: int  # 0-based position in this run's sequence
    image_id: int | None = None  # the dataset's own, stable frame id (YCB-Video file number, BOP im_id); None = index
    timestamp: float | None = None  # seconds, where the dataset has them
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no reading
    label: np.ndarray | None = None  # (H, W) uint8/uint16 class index image (dataset's own indexing)
    detections: list[Detection] = field(default_factory=list)
    gt_camera_pose: np.ndarray | None = None  # T_wc
    gt_object_poses: dict[str, np.ndarray] = field(default_factory=dict)  # name -> T_co
    odometry_pose: np.ndarray | None = None  # camera pose in the odometry's own frame
    odometry_covariance: np.ndarray | None = (
        None  # 6x6 covariance (rotation, translation) of the motion from the previous frame; None: the dataset's fixed noise
    )
    source: str = ""  # file or frame id, for messages
    annotated: list[Detection] | None = None  # the dataset's own boxes, where a detector's replaced them in `detections`
    warnings: list[str] = field(default_factory=list)  # problems the reader worked around
    intrinsics: CameraIntrinsics | None = None  # this frame's camera (BOP: per image); None = the dataset's
    mask_visible: dict[str, np.ndarray] | None = None  # object -> (H, W) bool visible mask, where the dataset has them

    def __post_init__(self) -> None:
        if self.image_id is None:
            self.image_id = self.index

    @property
    def stamp(self) -> float:
        """Its time on the run's timelines and trajectories: the dataset's timestamp, else its index."""
        return self.timestamp if self.timestamp is not None else float(self.index)

    def detection(self, name: str) -> Detection | None:
        return next((d for d in self.detections if d.object == name), None)


@dataclass
class PoseHypotheses:
    """N pose hypotheses camera->object (T_co) for one object in one frame.

    Beside the poses, what a front end knows of them (each None where it does not):
    weights: what the back ends use (a learned front end's: its network weight combined with the
        depth check, `workbench.core.uncertainty.combine_weights`);
    covariances (N, 6, 6): each hypothesis's covariance in gtsam's Pose3 local coordinates at that
        pose (rotation rad, then translation metres, both in the object frame);
    network_weights: the network's own weights, before the depth check;
    depth_scores (N, 3): fractions of each hypothesis's visible model points that agree with the
        measured depth, are hidden behind something nearer, or violate free space;
    appearance_scores (N,): how well each hypothesis's visible print correlates with the image
        (`workbench.verify.appearance`; NaN where too little of it is visible);
    twins (N,): the look-alike twin the appearance check put in each pose's place (0: none), and
        twin_margins (N,): by how much the best twin's score beat the runner-up's.
    """

    object: str
    poses: np.ndarray  # (N, 4, 4)
    weights: np.ndarray | None = None  # (N,), sums to 1; None = equal weights
    covariances: np.ndarray | None = None
    network_weights: np.ndarray | None = None
    depth_scores: np.ndarray | None = None
    appearance_scores: np.ndarray | None = None
    twins: np.ndarray | None = None
    twin_margins: np.ndarray | None = None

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
        if self.covariances is not None:
            c = np.asarray(self.covariances, dtype=np.float64).reshape(-1, 6, 6)
            if len(c) != len(self.poses) or not np.all(np.isfinite(c)) or np.any(np.linalg.eigvalsh((c + c.transpose(0, 2, 1)) / 2)[:, 0] <= 0):
                raise ValueError(f"{self.object}: hypothesis covariances must be {len(self.poses)} finite positive-definite 6x6 matrices")
            self.covariances = c

    @property
    def n(self) -> int:
        return len(self.poses)

    def subset(self, keep: np.ndarray) -> "PoseHypotheses":
        """The hypotheses where `keep` (bool (N,) or indices), with everything known of them."""
        pick = lambda a: None if a is None else np.asarray(a)[keep]  # noqa: E731
        return PoseHypotheses(
            self.object,
            self.poses[keep],
            pick(self.weights),
            pick(self.covariances),
            pick(self.network_weights),
            pick(self.depth_scores),
            pick(self.appearance_scores),
        )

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


@dataclass(slots=True)  # one per frame and back end, kept for the whole run
class FrameErrors:
    """One back end's errors at one frame against ground truth (None where it is unknown)."""

    camera_rotation_deg: float | None = None
    camera_translation_m: float | None = None
    landmark_m: float | None = None  # mean translation error over the landmarks with ground truth


@dataclass
class SwitchEvent:
    """An earlier observation whose active component changed at frame `frame`."""

    frame: int  # the frame whose re-check made it (the last frame for the final re-check's)
    object: str
    observed_at: int  # the frame of the observation
    old: int | None
    new: int | None
    final: bool = False  # made by the re-check at the final estimate (Backend.finish)


@dataclass
class BackendStep:
    """What one back end made of one frame, right after its update."""

    camera: np.ndarray  # online T_wc
    landmarks: dict[str, np.ndarray]  # online T_wo
    active: dict[str, int | None]  # this frame's observations: object -> component in use (None: no choice, e.g. averaging)
    null_index: dict[str, int | None]  # object -> index of the null component, where the observation has one
    has_branches: bool  # whether its choice can change (max-mixture, hybrid)
    switches: list[SwitchEvent]
    errors: FrameErrors
    seconds: float


@dataclass
class FrameResult:
    """One frame's trip through the run: what the metrics, the tables and the recorder read."""

    frame: Frame
    frontend: list[PoseHypotheses]  # the front end's hypotheses (screened; before ICP)
    hypotheses: list[PoseHypotheses]  # what the back ends used (after ICP where on)
    icp: dict[str, list] | None  # object -> ICP results per hypothesis, with --icp
    steps: dict[str, BackendStep]
    odometry_camera: np.ndarray | None = None  # the odometry input, anchored at the first camera (display)
