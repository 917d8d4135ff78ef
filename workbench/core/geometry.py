"""Rotation and SE(3) helpers: the one place for the project's conventions.

Conventions (used everywhere in the workbench):
- Quaternions are (w, x, y, z) with w >= 0, unit norm, as in the paper. scipy uses
  (x, y, z, w); convert only through `quat_to_matrix` / `matrix_to_quat`.
- Poses are 4x4 homogeneous float64 matrices. `T_ab` maps points from frame b to frame a,
  so `T_wc` is the camera pose in the world and `T_co` the object pose in the camera
  (the front ends' hypotheses and YCB-Video's `poses` are camera->object, T_co).
- Cameras follow OpenCV: x right, y down, z forward.
- Tangent vectors of SE(3) are ordered (rotation, translation), as in gtsam.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from workbench.core.errors import InputError


class QuaternionError(InputError):
    """A quaternion that cannot be a rotation (NaN, infinite or zero norm)."""


def _check_quat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise QuaternionError(f"quaternion must have 4 components (w, x, y, z), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise QuaternionError("quaternion has NaN or infinite components")
    with np.errstate(over="ignore"):
        norm = np.linalg.norm(q, axis=-1)
    if np.any(norm < 1e-8):
        raise QuaternionError("quaternion has zero norm")
    if not np.all(np.isfinite(norm)):  # components near the float limit: the norm overflows
        q = q / np.max(np.abs(q), axis=-1, keepdims=True)
        norm = np.linalg.norm(q, axis=-1)
    return q / norm[..., None]


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z) with w >= 0 (q and -q are the same rotation)."""
    q = _check_quat(q)
    sign = np.where(q[..., :1] < 0, -1.0, 1.0)
    return q * sign


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(w, x, y, z) -> 3x3 rotation matrix (also batched: (..., 4) -> (..., 3, 3))."""
    q = _check_quat(q)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> (w, x, y, z) with w >= 0 (batched over leading axes)."""
    xyzw = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return canonical_quat(xyzw[..., [3, 0, 1, 2]])


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def pose_from_quat(q_wxyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(w, x, y, z) and a translation -> 4x4 pose (also batched: (..., 4), (..., 3) -> (..., 4, 4))."""
    R = quat_to_matrix(q_wxyz)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = np.asarray(t, dtype=np.float64).reshape(R.shape[:-2] + (3,))
    T[..., 3, 3] = 1.0
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (batched over leading axes)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (M, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle between two rotations, in degrees."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def chordal_distance(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Frobenius norm ||Ra - Rb||_F, the paper's landmark rotation metric (0 .. 2*sqrt(2))."""
    return float(np.linalg.norm(np.asarray(Ra) - np.asarray(Rb)))


def symmetric_chordal_distance(R_est: np.ndarray, R_gt: np.ndarray, discrete=(), axis=None) -> float:
    """min over the symmetry group of ||R_est - R_gt S||_F: S = D R_axis(theta), D in {I} u
    `discrete` (object-frame rotations), theta free when `axis` is given (continuous symmetry).

    ||A - B||_F^2 = 6 - 2 tr(A^T B); with C = R_est^T R_gt D and a unit axis a,
    tr(C R_a(theta)) = a'Ca + cos(theta) (tr C - a'Ca) + sin(theta) tr(C [a]x), whose maximum over
    theta is a'Ca + sqrt(p^2 + q^2): closed form, no sampling."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    best = -np.inf
    for D in [np.eye(3), *[np.asarray(d, dtype=np.float64) for d in discrete]]:
        C = R_est.T @ R_gt @ D
        if axis is None:
            tr = float(np.trace(C))
        else:
            a = np.asarray(axis, dtype=np.float64)
            a = a / np.linalg.norm(a)
            ax = skew(a)
            aca = float(a @ C @ a)
            tr = aca + float(np.hypot(np.trace(C) - aca, np.trace(C @ ax)))
        best = max(best, tr)
    return float(np.sqrt(max(6.0 - 2.0 * best, 0.0)))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation to a 3x3 matrix in the Frobenius norm (SVD, det = +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def chordal_mean_rotation(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations (K, 3, 3): the weighted mean matrix projected onto SO(3)."""
    Rs = np.asarray(Rs, dtype=np.float64)
    w = np.full(len(Rs), 1.0 / len(Rs)) if weights is None else np.asarray(weights) / np.sum(weights)
    return project_to_so3(np.einsum("k,kij->ij", w, Rs))


def average_poses(Ts: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean pose: chordal mean of the rotations, (weighted) mean of the translations."""
    Ts = np.asarray(Ts, dtype=np.float64)
    w = np.full(len(Ts), 1.0 / len(Ts)) if weights is None else np.asarray(weights) / np.sum(weights)
    return make_pose(chordal_mean_rotation(Ts[:, :3, :3], w), np.einsum("k,ki->i", w, Ts[:, :3, 3]))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def exp_so3(omega: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(omega, dtype=np.float64)).as_matrix()


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotations (..., 3, 3), angle in [0, pi]: exp_so3's inverse.
    atan2 of the skew part's norm and the trace (accurate near 0; 5x scipy's from_matrix on a batch,
    which max-mixture's re-checks run every frame); within 0.01 rad of pi, where the skew part loses
    the axis, scipy's."""
    R = np.asarray(R, dtype=np.float64)
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.linalg.norm(w, axis=-1)
    theta = np.arctan2(s, 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0))
    tiny = s < 1e-12
    w = w * np.where(tiny, 1.0 + theta**2 / 6.0, theta / np.where(tiny, 1.0, s))[..., None]
    far = (theta > np.pi - 1e-2).reshape(-1)
    if far.any():
        flat, Rs = w.reshape(-1, 3), R.reshape(-1, 3, 3)
        flat[far] = Rotation.from_matrix(Rs[far]).as_rotvec()
        w = flat.reshape(w.shape)
    return w


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x, the cross-product matrix of a 3-vector (skew(a) @ b == a x b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def interpolate_pose(A: np.ndarray, B: np.ndarray, alpha: float) -> np.ndarray:
    """The pose a fraction `alpha` of the way from A to B: rotation slerp, translation linear."""
    T = np.eye(4)
    T[:3, :3] = A[:3, :3] @ exp_so3(alpha * Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec())
    T[:3, 3] = (1 - alpha) * A[:3, 3] + alpha * B[:3, 3]
    return T


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera pose T_wc (OpenCV axes) at `eye` looking at `target` with world `up`."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def medoid_index(poses: np.ndarray) -> int:
    """Index of the pose whose translation is the medoid of the translations (least summed distance)."""
    t = poses[:, :3, 3]
    return int(np.argmin(np.linalg.norm(t[:, None] - t[None], axis=2).sum(axis=1)))
