"""Frame-to-frame RGB-D odometry with Open3D, and a dataset wrapper that feeds it to the back ends.

Open3D's conventions, checked numerically (tests/test_rgbd_odometry.py, open3d 0.20):
- `compute_rgbd_odometry(source, target, ...)` returns T that maps source-camera points into the
  target camera: with source = previous frame and target = current frame, T = T_cur_prev, so the
  current camera's pose in the previous camera's frame is `inv(T)`: the BetweenFactorPose3
  measurement `inv(T_wc_prev) @ T_wc_cur` of workbench.backend.slam.
- Its 6x6 information matrix is I + sum over correspondences of G^T G with G = [-[p]x | I]
  (Open3D's CreateInformationMatrix), p the matched point in the *target* camera: a left
  perturbation T_true = Exp(xi) T in the current camera's frame, xi ordered (rotation,
  translation), for unit (1 m) point noise. Then inv(T_true) = inv(T) Exp(-xi): the same xi (up
  to sign) is gtsam's BetweenFactor error Logmap(measured^-1 * between(X_prev, X_cur)), so
  `point_sigma**2 * inv(information)` is the covariance in gtsam's tangent order and frame, with
  no adjoint needed. (With source = current frame the adjoint of the motion would be needed.)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Iterator, Literal

import numpy as np

from workbench.core.geometry import inv, make_pose, project_to_so3
from workbench.core.records import CameraIntrinsics, Frame, SkippedFrame
from workbench.datasets.base import Dataset, OdometryNoise

log = logging.getLogger("workbench.datasets.odometry")

ODOMETRY_SOURCE = "rgbd-open3d"


@dataclass(frozen=True)
class RgbdOdometryParams:
    """Settings of `RgbdOdometry`; lengths in metres, angles in radians."""

    # "hybrid": photometric and depth residuals (Park et al. 2017, Open3D's default); "color":
    # photometric only (Steinbruecker et al. 2011), depth used for the warp alone.
    jacobian: Literal["hybrid", "color"] = "hybrid"
    depth_min: float = 0.1
    depth_max: float = 3.0  # YCB-Video's table tops lie at 0.5-1.6 m; far Kinect depth is noisy
    # A correspondence's largest depth gap (Open3D's default). Keep it above a step's depth change:
    # with "hybrid", steps beyond it land off by about half and still report success (built-in
    # scene, 5 cm steps: 3 cm off at 0.03, 2 mm at 0.07).
    depth_diff_max: float = 0.03
    iterations: tuple[int, ...] = (20, 10, 5)  # Gauss-Newton steps per pyramid level, coarsest first
    # The wrapper's starting guess of each step: the last measured motion, or none. Hybrid needs a
    # guess once steps reach ~0.1 m (the built-in scene at 0.1-0.2 m per frame, depth_diff_max 0.07:
    # from the identity it lands 2-19 cm off and reports success); colour alone copes there.
    initial_guess: Literal["constant-velocity", "identity"] = "constant-velocity"
    min_valid_depth: float = 0.05  # fraction of pixels with depth in range, below which a frame is unusable
    min_correspondences: float = 0.05  # fraction of pixels matched at the result, below which it failed
    max_translation: float = 0.3  # per step: beyond this a "success" is a divergence
    max_rotation: float = 0.5
    # Open3D's information assumes 1 m point noise; the covariance is point_sigma**2 * inv(info).
    # Calibrated on YCB-Video 0000/0002/0050 frames 1-20 against the ground truth (benchmarks/
    # rgbd_odometry.py): no axis of the whitened step error has a variance above 1 (the largest,
    # tz, ~0.97; mean squared Mahalanobis distance ~3 of an expected 6). The ground truth's own
    # ~1 mm jitter is in those errors, so this errs wide.
    point_sigma: float = 0.3
    # Failed steps: the previous motion again ("constant-velocity") or none ("identity"), with
    # these wide sigmas (rotation, translation) so the back end leans on the object factors.
    fallback: Literal["constant-velocity", "identity"] = "constant-velocity"
    fallback_sigmas: tuple[float, float] = (0.5, 0.5)
    # The per-frame sigmas for a back end with one fixed odometry noise: the measured frame-to-frame
    # error on those frames (RPE 1.2-2.6 mm, 0.07-0.16 deg) equals ORB-SLAM3's within the ground
    # truth's jitter, so the same sigmas as ycbv.ORBSLAM3_NOISE.
    noise: OdometryNoise = field(default_factory=lambda: OdometryNoise(rotation=0.003, translation=0.005))

    def fallback_covariance(self) -> np.ndarray:
        r, t = self.fallback_sigmas
        return np.diag([r * r] * 3 + [t * t] * 3)


@dataclass(frozen=True)
class RelativeMotion:
    """One registration. On success `T` is T_prev_cur (the current camera's pose in the previous
    camera's frame) and `covariance` its 6x6 covariance in gtsam's tangent (rotation, translation)
    and frame; on failure both are None and `failure` says why."""

    T: np.ndarray | None
    covariance: np.ndarray | None
    correspondences: int = 0
    failure: str | None = None

    @property
    def ok(self) -> bool:
        return self.failure is None


class RgbdOdometry:
    def __init__(self, intrinsics: CameraIntrinsics, params: RgbdOdometryParams | None = None):
        import open3d as o3d

        self.o3d = o3d
        self.intrinsics = intrinsics
        self.params = p = params or RgbdOdometryParams()
        if p.jacobian not in ("hybrid", "color"):
            raise ValueError(f"jacobian must be 'hybrid' or 'color', got {p.jacobian!r}")
        for name in ("initial_guess", "fallback"):
            if getattr(p, name) not in ("constant-velocity", "identity"):
                raise ValueError(f"{name} must be 'constant-velocity' or 'identity', got {getattr(p, name)!r}")
        odo = o3d.pipelines.odometry
        self._jacobian = odo.RGBDOdometryJacobianFromHybridTerm() if p.jacobian == "hybrid" else odo.RGBDOdometryJacobianFromColorTerm()
        self._option = odo.OdometryOption(o3d.utility.IntVector(list(p.iterations)), p.depth_diff_max, p.depth_min, p.depth_max)

    def unusable(self, frame: Frame) -> str | None:
        """Why this frame cannot be registered at all (no images, wrong size, too little depth), or None."""
        K = frame.intrinsics or self.intrinsics
        if frame.rgb is None or frame.depth is None:
            return "no colour or depth image"
        if frame.rgb.shape != (K.height, K.width, 3) or frame.depth.shape != (K.height, K.width):
            return f"images are {frame.rgb.shape[:2]} / {frame.depth.shape}, expected {K.height}x{K.width}"
        if not frame.rgb.any():  # Open3D normalises intensity by its mean: black gives NaN
            return "colour image is all black"
        d = frame.depth
        valid = float(np.mean(np.isfinite(d) & (d >= self.params.depth_min) & (d <= self.params.depth_max)))
        if valid < self.params.min_valid_depth:
            return f"{valid:.1%} of pixels have depth in {self.params.depth_min}-{self.params.depth_max} m (need {self.params.min_valid_depth:.0%})"
        return None

    def _rgbd(self, frame: Frame):
        o3d = self.o3d
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0.0).astype(np.float32)
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.rgb, dtype=np.uint8)),
            o3d.geometry.Image(depth),
            depth_scale=1.0,
            depth_trunc=self.params.depth_max,
            convert_rgb_to_intensity=True,
        )

    def relative(self, prev: Frame, cur: Frame, init: np.ndarray | None = None) -> RelativeMotion:
        """The motion from `prev` to `cur`; `init` a guess of T_prev_cur (e.g. the last motion).
        Never raises for bad images or a failed registration: the result says why."""
        p = self.params
        K = cur.intrinsics or self.intrinsics
        if (prev.intrinsics or self.intrinsics) != K:
            return RelativeMotion(None, None, failure="the two frames have different intrinsics")
        for name, f in (("previous", prev), ("current", cur)):
            why = self.unusable(f)
            if why is not None:
                return RelativeMotion(None, None, failure=f"{name} frame: {why}")
        o3d = self.o3d
        pinhole = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
        odo_init = np.eye(4) if init is None else inv(np.asarray(init, dtype=np.float64))
        # Open3D warns "no solution" itself; the failure is reported in the result instead.
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            ok, T_cur_prev, info = o3d.pipelines.odometry.compute_rgbd_odometry(
                self._rgbd(prev), self._rgbd(cur), pinhole, odo_init, self._jacobian, self._option
            )
        # The information's translation block is (1 + #correspondences) I. Open3D 0.20 can report
        # success with an all-zero information (depth holes spread by its 3x3 smoothing): 0 here.
        n = max(0, int(round(info[3, 3] - 1.0))) if np.isfinite(info[3, 3]) else 0
        if not ok:
            return RelativeMotion(None, None, failure="open3d found no solution")
        if not (np.all(np.isfinite(T_cur_prev)) and np.all(np.isfinite(info))):
            return RelativeMotion(None, None, failure="open3d returned non-finite values")
        if n < p.min_correspondences * K.width * K.height:
            return RelativeMotion(
                None, None, n, f"{n} correspondences at the result ({n / (K.width * K.height):.1%} of pixels, need {p.min_correspondences:.0%})"
            )
        # Open3D keeps composing onto the guess; a rotation a hair off SO(3) in the guess grows ~4x
        # per step when each result seeds the next, so it is projected back.
        T = inv(make_pose(project_to_so3(T_cur_prev[:3, :3]), T_cur_prev[:3, 3]))
        angle = float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
        dist = float(np.linalg.norm(T[:3, 3]))
        if dist > p.max_translation or angle > p.max_rotation:
            return RelativeMotion(
                None, None, n, f"implausible step of {dist:.3f} m, {angle:.3f} rad (limits {p.max_translation} m, {p.max_rotation} rad)"
            )
        cov = p.point_sigma**2 * np.linalg.inv(info)
        return RelativeMotion(T, 0.5 * (cov + cov.T), n)


@dataclass(frozen=True)
class OdometryFailure:
    index: int  # the frame whose motion from the previous frame was not measured
    source: str
    reason: str


class RgbdOdometryDataset:
    """`dataset`'s frames with `odometry_pose` from chained RGB-D odometry (first frame identity)
    and `odometry_covariance`, the 6x6 covariance of the motion from the previous frame (gtsam
    order; None on the first frame). Other attributes are the wrapped dataset's.

    A failed step gets the fallback motion (`params.fallback`) with `params.fallback_sigmas` and is
    listed in `failures`. A frame that cannot be registered at all (no images, no depth) is never a
    reference: the next usable frame is matched to the last usable one and chained from it, so the
    trajectory does not inherit the fallback's guess; that step's own covariance is the fallback's,
    since the motion from the unusable frame was not measured (counted in `bridged`). SkippedFrames
    pass through unchanged and are not a step. Counters restart with each iteration.
    """

    odometry_source: str | None = ODOMETRY_SOURCE
    has_odometry = True

    def __init__(self, dataset: Dataset, params: RgbdOdometryParams | None = None):
        self._inner = dataset
        self.estimator = RgbdOdometry(dataset.intrinsics, params)
        self.odometry_noise = self.estimator.params.noise
        self.failures: list[OdometryFailure] = []
        self.steps = 0
        self.bridged = 0
        self.seconds: list[float] = []  # registration time of each attempted step

    # the wrapped dataset's members, forwarded one by one (workbench.datasets.base.Dataset)
    name = property(lambda self: self._inner.name)
    intrinsics = property(lambda self: self._inner.intrinsics)
    models = property(lambda self: self._inner.models)
    classes = property(lambda self: self._inner.classes)
    gt_landmarks = property(lambda self: self._inner.gt_landmarks)
    object_scale = property(lambda self: self._inner.object_scale)
    scene_id = property(lambda self: self._inner.scene_id)
    obj_ids = property(lambda self: self._inner.obj_ids)
    has_camera_truth = property(lambda self: self._inner.has_camera_truth)
    has_object_truth = property(lambda self: self._inner.has_object_truth)
    default_frontend = property(lambda self: self._inner.default_frontend)
    absolute_stamps = property(lambda self: self._inner.absolute_stamps)
    has_boxes = property(lambda self: self._inner.has_boxes)

    @property
    def inner(self) -> Dataset:
        return self._inner

    def __len__(self) -> int:
        return len(self._inner)

    @property
    def failed_steps(self) -> int:
        return len(self.failures)

    def odometry_summary(self) -> dict[str, object]:
        return {
            "odometry_source": self.odometry_source,
            "odometry_steps": self.steps,
            "odometry_failed_steps": self.failed_steps,
            "odometry_bridged_steps": self.bridged,
            "odometry_fallback": self.estimator.params.fallback,
            "odometry_failures": [f"frame {f.index} ({f.source}): {f.reason}" for f in self.failures],
        }

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        params = self.estimator.params
        self.failures, self.steps, self.bridged, self.seconds = [], 0, 0, []
        pose: np.ndarray | None = None  # the previous yielded frame's odometry pose
        ref: Frame | None = None  # the last usable frame
        ref_pose = np.eye(4)
        ref_is_previous = False
        velocity = np.eye(4)  # the last measured frame-to-frame motion
        guess = params.initial_guess == "constant-velocity"
        for frame in self._inner:
            if isinstance(frame, SkippedFrame):
                yield frame
                continue
            why = self.estimator.unusable(frame)
            if pose is None:
                pose, cov = np.eye(4), None
            else:
                self.steps += 1
                rel: RelativeMotion | None = None
                if why is None and ref is not None:
                    # The guess: the last motion, from where the chain has put the previous frame.
                    init = inv(ref_pose) @ pose @ velocity if guess else None
                    t0 = time.perf_counter()
                    rel = self.estimator.relative(ref, frame, init=init)
                    self.seconds.append(time.perf_counter() - t0)
                if rel is not None and rel.T is not None:
                    pose = ref_pose @ rel.T
                    if ref_is_previous:
                        velocity, cov = rel.T, rel.covariance
                    else:
                        self.bridged += 1
                        cov = params.fallback_covariance()
                else:
                    reason = rel.failure if rel is not None else why or "no earlier usable frame to match"
                    self.failures.append(OdometryFailure(frame.index, frame.source, str(reason)))
                    pose = pose @ (velocity if params.fallback == "constant-velocity" else np.eye(4))
                    cov = params.fallback_covariance()
            ref_is_previous = why is None
            if ref_is_previous:
                ref, ref_pose = frame, pose
            frame.odometry_pose, frame.odometry_covariance = pose, cov
            yield frame
        if self.steps and self.failed_steps > 0.2 * self.steps:
            log.warning(
                "%s: RGB-D odometry failed on %d of %d steps (each kept the last motion, with a wide covariance); first: %s",
                self.name,
                self.failed_steps,
                self.steps,
                self.failures[0].reason,
            )


def with_rgbd_odometry(dataset: Dataset, params: RgbdOdometryParams | None = None) -> RgbdOdometryDataset:
    """`dataset` with its odometry replaced by frame-to-frame RGB-D odometry (see RgbdOdometryDataset)."""
    return RgbdOdometryDataset(dataset, params)
