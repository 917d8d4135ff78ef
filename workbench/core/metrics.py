"""Pose metrics: ADD / ADD-S and their AUC (PoseCNN protocol), APE / RPE through evo, landmark errors."""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree

from workbench.core.geometry import chordal_distance, inv, symmetric_chordal_distance, transform_points
from workbench.core.records import FrameErrors


def add_error(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean distance between model points moved by the estimated and the true pose."""
    return float(np.linalg.norm(transform_points(T_est, points) - transform_points(T_gt, points), axis=1).mean())


def nearest_tree(points: np.ndarray) -> KDTree:
    """The exact nearest-neighbour search ADD-S uses: pykdtree (2.9x scipy's cKDTree on the mug's
    2,620 points x 5 hypotheses, identical distances; benchmarks/README.md "ADD-S per hypothesis")."""
    return KDTree(np.ascontiguousarray(points, dtype=np.float64))


def adds_error(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray, tree: KDTree | None = None) -> float:
    """ADD-S: mean distance from each true-pose point to the closest estimated-pose point.

    Computed in the estimate's object frame, so a KD-tree of the model points (`tree`) can be
    built once per model and reused."""
    gt_in_est = transform_points(inv(T_est) @ T_gt, points)
    d, _ = (tree if tree is not None else nearest_tree(points)).query(np.ascontiguousarray(gt_in_est), k=1)
    return float(d.mean())


def hypothesis_errors(poses: np.ndarray, T_gt: np.ndarray, points: np.ndarray, tree: KDTree) -> tuple[np.ndarray, np.ndarray]:
    """ADD and ADD-S (each (H,)) of all hypotheses `poses` (H, 4, 4) of one object at once: the
    same definitions as `add_error` and `adds_error`, one KD-tree query for every hypothesis (the
    tree of `points`, built once per model)."""
    poses = np.asarray(poses, dtype=np.float64)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    gt = points @ T_gt[:3, :3].T + T_gt[:3, 3]
    est = points @ R.transpose(0, 2, 1) + t[:, None]  # batched matmul (BLAS), not einsum: 1.3x the whole call
    add = np.linalg.norm(est - gt[None], axis=2).mean(axis=1)
    # the true points in each estimate's object frame: R_h^T (gt - t_h), as row vectors (gt - t_h) R_h
    local = (gt[None] - t[:, None]) @ R
    d, _ = tree.query(np.ascontiguousarray(local.reshape(-1, 3)), k=1)
    return add, d.reshape(len(poses), -1).mean(axis=1)


POSECNN_THRESHOLD_M = 0.1  # PoseCNN's AUC threshold, for YCB-sized objects


def scaled_threshold(object_scale: float = 1.0) -> float:
    """PoseCNN's threshold for objects `object_scale` x YCB size (the built-in scene: x5 -> 0.5 m)."""
    return POSECNN_THRESHOLD_M * float(object_scale)


def auc(errors: np.ndarray, max_threshold: float = 0.1) -> float:
    """Area under the accuracy-vs-threshold curve up to `max_threshold`, scaled to 0..100.

    PoseCNN protocol: errors above the threshold (and missed detections, given as inf/NaN) are
    failures. The curve is a step function, integrated exactly (VOC-style, no fixed step).
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    n = len(e)
    if n == 0:
        return float("nan")
    e = np.where(np.isfinite(e), e, np.inf)
    e = np.sort(e[e <= max_threshold])
    # accuracy(t) = #(e <= t) / n; integral over [0, T] = sum over sorted e_i of (T - e_i) / n.
    return float(100.0 * np.sum(max_threshold - e) / (n * max_threshold))


def trajectory_metrics(stamps: np.ndarray, est: np.ndarray, gt: np.ndarray, align: bool = False) -> dict[str, float]:
    """APE (translation RMSE, rotation mean) and RPE (translation RMSE, 1 frame) with evo.

    No alignment: every back end and the ground truth share the first camera's frame (the first
    camera is anchored at its ground-truth pose), which is what an online system must deliver.
    `align`: the estimate first aligned to the truth by evo's SE(3) Umeyama fit (for a truth that
    starts after the first frame, so the estimate shares no frame with it).
    """
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    t_est = PoseTrajectory3D(poses_se3=list(est), timestamps=np.asarray(stamps, float))
    t_gt = PoseTrajectory3D(poses_se3=list(gt), timestamps=np.asarray(stamps, float))
    if align:
        t_est.align(t_gt, correct_scale=False)
    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data((t_gt, t_est))
    ape_r = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((t_gt, t_est))
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
    rpe_t.process_data((t_gt, t_est))
    return dict(  # workbench.core.summary.BackendMetrics' fields
        ape_translation_rmse_m=float(ape_t.get_statistic(metrics.StatisticsType.rmse)),
        ape_rotation_mean_deg=float(ape_r.get_statistic(metrics.StatisticsType.mean)),
        rpe_translation_rmse_m=float(rpe_t.get_statistic(metrics.StatisticsType.rmse)),
    )


def landmark_errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """Per landmark: (translation error m, chordal distance ||R_est - R_gt||_F)."""
    return {n: (float(np.linalg.norm(T[:3, 3] - gt[n][:3, 3])), chordal_distance(T[:3, :3], gt[n][:3, :3])) for n, T in est.items() if n in gt}


def symmetric_landmark_error(T_est: np.ndarray, T_gt: np.ndarray, symmetry) -> float:
    """Chordal distance up to the object's symmetries (a `Symmetry`): its discrete rotations and
    its axis. An axis broken by a feature (the mug's handle) is not a symmetry of the object, so
    it does not count here."""
    axis = symmetry.axis if symmetry is not None and symmetry.feature is None else None
    discrete = symmetry.discrete_rotations() if symmetry is not None else ()
    return symmetric_chordal_distance(T_est[:3, :3], T_gt[:3, :3], discrete, axis)


def landmark_summary(est: dict[str, np.ndarray], gt: dict[str, np.ndarray], models: dict | None = None) -> dict[str, float | None]:
    """Mean landmark translation error, the paper's chordal distance, and (with models) the
    chordal distance up to each object's symmetries."""
    errs = landmark_errors(est, gt)
    if not errs:  # workbench.core.summary.BackendMetrics' fields
        return dict(landmark_translation_mean_m=None, landmark_chordal_mean=None, landmark_chordal_sym_mean=None)
    v = np.array(list(errs.values()))
    sym = None
    if models is not None:
        sym = float(np.mean([symmetric_landmark_error(est[n], gt[n], models[n].symmetry if n in models else None) for n in errs]))
    return dict(landmark_translation_mean_m=float(v[:, 0].mean()), landmark_chordal_mean=float(v[:, 1].mean()), landmark_chordal_sym_mean=sym)


def per_frame_camera_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) and translation (m) error of each camera pose."""
    rel = np.einsum("nij,njk->nik", inv(gt), est)
    c = (np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1))), np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)


def running_average(x: np.ndarray) -> np.ndarray:
    """The mean of the values so far, unknown ones (NaN: a frame without ground truth) left out;
    NaN until the first known value."""
    x = np.asarray(x, dtype=np.float64)
    seen = np.cumsum(np.isfinite(x))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(seen > 0, np.nancumsum(np.where(np.isfinite(x), x, np.nan)) / np.maximum(seen, 1), np.nan)


def frame_errors(
    camera: np.ndarray, landmarks: dict[str, np.ndarray], gt_camera: np.ndarray | None, gt_landmarks: dict[str, np.ndarray]
) -> FrameErrors:
    """One back end's errors at one frame: the only place they are computed (the recording, the
    frames table and the plots read them)."""
    out = FrameErrors()
    if gt_camera is not None:
        r, t = per_frame_camera_errors(camera[None], gt_camera[None])
        out.camera_rotation_deg, out.camera_translation_m = float(r[0]), float(t[0])
    le = landmark_errors(landmarks, gt_landmarks)
    if le:
        out.landmark_m = float(np.mean([e[0] for e in le.values()]))
    return out
