"""ICP refinement of pose hypotheses against the depth image (open3d).

Each hypothesis is registered point-to-point: the object's depth points (inside its label mask,
or its box where there is no mask) are the source, the model points placed by the hypothesis
the target. Scene points all lie on the model's surface, so matching them to the full model is
right even though the camera sees one side only. The correspondence distance is capped at
`max_distance_rel` x the object's diameter, so ICP polishes a hypothesis but does not jump to
another basin: it cannot undo an ambiguity, only sharpen each branch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from workbench.core.geometry import inv, transform_points
from workbench.core.options import option
from workbench.core.records import CameraIntrinsics, Frame, ObjectModel, PoseHypotheses


@dataclass
class IcpParams:
    """ICP's settings (--icp turns it on); each names its flag (workbench.core.options)."""

    max_distance_rel: float = option(
        0.1,
        "--icp-max-distance",
        low=1e-6,
        high=10.0,
        metavar="X",
        help="--icp: correspondences at most X object diameters apart (default 0.1): it polishes a branch, never jumps to another",
    )
    max_iterations: int = option(30, "--icp-iterations", low=1, high=10_000, help="--icp: iterations per hypothesis (default 30)")
    max_points: int = option(2000, "--icp-points", low=10, high=1_000_000, help="--icp: depth points used, a random subset (default 2000)")
    min_points: int = option(
        50, "--icp-min-points", low=1, high=1_000_000, help="--icp: with fewer depth points on the object a hypothesis is left as it is (default 50)"
    )


@dataclass
class IcpResult:
    pose: np.ndarray  # refined T_co
    fitness: float  # fraction of depth points with a model point within the max distance
    inlier_rmse: float  # metres
    points: int  # depth points used


def object_depth_points(frame: Frame, name: str, label_value: int | None, K: CameraIntrinsics, max_points: int, seed: int = 0) -> np.ndarray:
    """Camera-frame 3D points of the object's pixels with a depth reading."""
    if frame.depth is None:
        return np.zeros((0, 3))
    if frame.label is not None and label_value is not None and np.any(frame.label == label_value):
        mask = frame.label == label_value
    else:
        det = frame.detection(name)
        if det is None:
            return np.zeros((0, 3))
        x1, y1, x2, y2 = (int(round(v)) for v in det.box)
        mask = np.zeros(frame.depth.shape, dtype=bool)
        mask[max(y1, 0) : max(y2, 0), max(x1, 0) : max(x2, 0)] = True
    mask &= frame.depth > 0
    v, u = np.nonzero(mask)
    if len(u) > max_points:
        keep = np.random.default_rng(seed).choice(len(u), max_points, replace=False)
        u, v = u[keep], v[keep]
    z = frame.depth[v, u].astype(np.float64)
    return np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], axis=1)


def refine_hypotheses(
    frame: Frame,
    hyps: PoseHypotheses,
    model: ObjectModel,
    K: CameraIntrinsics,
    label_value: int | None = None,
    params: IcpParams | None = None,
) -> tuple[PoseHypotheses, list[IcpResult]]:
    import open3d as o3d

    p = params or IcpParams()
    scene = object_depth_points(frame, hyps.object, label_value, K, p.max_points, seed=frame.index)
    if len(scene) < p.min_points:
        res = [IcpResult(T.copy(), 0.0, float("nan"), len(scene)) for T in hyps.poses]
        return hyps, res
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene))
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=p.max_iterations)
    max_d = p.max_distance_rel * max(model.diameter, 1e-3)
    out, covs, results = [], [], []
    for j, T in enumerate(hyps.poses):
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(transform_points(T, model.points)))
        r = reg.registration_icp(src, tgt, max_d, np.eye(4), reg.TransformationEstimationPointToPoint(), crit)
        # r.transformation maps the scene onto the model placed at T: the object is at inv(M) @ T.
        M = np.asarray(r.transformation)
        refined = inv(M) @ T
        out.append(refined)
        results.append(IcpResult(refined, float(r.fitness), float(r.inlier_rmse), len(scene)))
        info = np.asarray(reg.get_information_matrix_from_point_clouds(src, tgt, max_d, M))
        prior = None if hyps.covariances is None else hyps.covariances[j]
        covs.append(registration_covariance(info, M, refined, float(r.inlier_rmse), max_d, prior))
    return replace(hyps, poses=np.stack(out), covariances=np.stack(covs)), results  # every other field carried


ICP_SIGMA_SCALE = 2.0  # see registration_covariance


def registration_covariance(
    info: np.ndarray, M: np.ndarray, refined: np.ndarray, rmse: float, max_distance: float, prior: np.ndarray | None = None
) -> np.ndarray:
    """The refined pose's covariance (gtsam's local coordinates at `refined`) from the registration's
    information matrix (open3d: rotation then translation, of the scene's correction M in the camera
    frame, one unit per point and axis), scaled by the inliers' squared RMSE as the point noise.

    The matrix sums over every correspondence as if each point's error were independent; a depth
    camera's errors and a mesh's are not (they bend whole surfaces), and taken as they are the
    covariance put the refined best hypothesis inside its chi2 95 % region for none of the real
    frames' objects. So the information is that of one point's worth: divided by the number of
    correspondences (its translation block's trace / 3), as if the points agreed as one measurement,
    and its sigmas widened by ICP_SIGMA_SCALE: fitted on semi-real renders (video 0048's camera path,
    120 frames, the shipped YCB-Video model with --icp; never the real frames it is measured on),
    where 2x puts the refined best hypothesis within 1 sigma per axis for 73 % and inside chi2(6) 95 %
    for 85 % (1x: 49 / 23 %).

    Directions the points do not fix (a can's rotation about its axis) get no information; there the
    prior covariance (the network's, where it has one) stands, else a sigma of max_distance (and
    1 rad): ICP cannot move a pose further than that, so it can say nothing beyond it."""
    noise = max(rmse, 1e-4) ** 2
    info = np.asarray(info, dtype=np.float64)
    info = info / max(np.trace(info[3:, 3:]) / 3.0, 1.0) / ICP_SIGMA_SCALE**2
    fallback = np.diag([1.0] * 3 + [max_distance**2] * 3) if prior is None else prior
    info_right = info / noise
    # the correction's information, moved to the refined object's frame (right perturbation):
    # xi = Ad(refined^-1) Ad(M^-1) delta, so the information is B^T I B with B = Ad(M) Ad(refined)
    from gtsam import Pose3

    B = Pose3(np.asarray(M, dtype=np.float64)).AdjointMap() @ Pose3(np.asarray(refined, dtype=np.float64)).AdjointMap()
    info_right = B.T @ info_right @ B
    info_right = (info_right + info_right.T) / 2 + np.linalg.inv(fallback)
    return np.linalg.inv(info_right)


def refine_frame(dataset, frame: Frame, hyps: list[PoseHypotheses], params: IcpParams):
    """Every object's hypotheses of a frame refined by ICP (unchanged where there is no model or no depth); the ICP results by object."""
    out, res = [], {}
    for h in hyps:
        model = dataset.models.get(h.object)
        if model is None or frame.depth is None:
            out.append(h)
            continue
        label = dataset.classes.index(h.object) + 1 if h.object in dataset.classes else None
        refined, results = refine_hypotheses(frame, h, model, frame.intrinsics or dataset.intrinsics, label, params)
        out.append(refined)
        res[h.object] = results
    return out, res
