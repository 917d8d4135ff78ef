"""BOP pose errors MSSD and MSPD and their average recall (BOP Challenge 2019/2020 protocol).

Definitions: Hodaň et al., "BOP Challenge 2020 on 6D Object Localization", ECCVW 2020, Sec. 2.2,
as implemented in the bop_toolkit (`bop_toolkit_lib/pose_error.py`: `mssd`, `mspd`;
`bop_toolkit_lib/misc.py`: `get_symmetry_transformations`). Re-implemented here from those
definitions: the toolkit is not installable (not on the package index, pins numpy<2).

Poses are object->camera (x_cam = R x_obj + t), metres; symmetries are 4x4 transforms of the
object frame (x -> R x + t), the identity first.
"""

from __future__ import annotations

import numpy as np

from workbench.core.geometry import rotation_about
from workbench.core.records import Symmetry

# BOP 2019 challenge thresholds: MSSD at 0.05..0.50 x the object diameter, MSPD at 5..50 px x r
# with r = image width / 640.
MSSD_THRESHOLD_FRACTIONS = np.round(np.arange(1, 11) * 0.05, 2)
MSPD_THRESHOLDS_PX = np.arange(1, 11) * 5.0
MSPD_REFERENCE_WIDTH = 640


def symmetry_transformations(symmetry: Symmetry, diameter: float, max_sym_disc_step: float = 0.01) -> list[np.ndarray]:
    """The object's symmetry transformations (4x4), identity first, as the toolkit's
    `misc.get_symmetry_transformations`: the identity and the discrete symmetries, each composed
    with every step of the discretised continuous symmetry (T_cont @ T_disc).

    The continuous symmetry about `symmetry.axis` (through the object origin) is split into as
    many steps as keep the vertex farthest from the axis (at most diameter / 2 from it) within
    max_sym_disc_step x diameter of travel per step: ceil(pi / max_sym_disc_step) steps, 315 at
    the default 0.01. An object with a `feature` (the mug's handle) is NOT continuously symmetric
    here: the feature tells the rotations about the axis apart whenever it is visible, and the
    BOP errors are not view-dependent, so only its discrete symmetries count. (The toolkit's
    ycbv parameters list the mug, object 14, among the symmetric objects: its scores here are
    stricter than an official YCB-V evaluation's.)
    """
    if not (np.isfinite(diameter) and diameter > 0 and np.isfinite(max_sym_disc_step) and max_sym_disc_step > 0):
        raise ValueError(f"diameter and max_sym_disc_step must be finite and > 0, got {diameter} and {max_sym_disc_step}")
    discrete = [np.eye(4)] + symmetry.discrete_transforms()
    if symmetry.axis is None or symmetry.feature is not None:
        return discrete
    steps = int(np.ceil(2 * np.pi * (diameter / 2) / (max_sym_disc_step * diameter)))
    out = []
    for T_disc in discrete:
        for k in range(steps):
            T_cont = np.eye(4)
            T_cont[:3, :3] = rotation_about(np.asarray(symmetry.axis, dtype=np.float64), 2 * np.pi * k / steps)
            out.append(T_cont @ T_disc)
    return out


class _SymmetricTruth:
    """The model points under the ground truth composed with each symmetry, in the camera (3D)
    or projected with K (2D), computed only where the search below needs them."""

    def __init__(self, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray, syms: list[np.ndarray], K: np.ndarray | None = None):
        S = np.asarray(syms, dtype=np.float64).reshape(-1, 4, 4)
        R_gt = np.asarray(R_gt, dtype=np.float64)
        self.A = R_gt @ S[:, :3, :3]  # x -> A x + b: the truth composed with each symmetry
        self.b = S[:, :3, 3] @ R_gt.T + np.reshape(t_gt, 3)
        self.points, self.K = points, K
        self.every = slice(None, None, 16)  # the points of the lower bounds
        self.coarse = self.coords(slice(None), self.every)

    def coords(self, rows, cols) -> np.ndarray:
        """(D, symmetries, points) coordinates of the chosen symmetries and points."""
        xyz = np.moveaxis(self.A[rows] @ self.points[cols].T + self.b[rows][:, :, None], 1, 0)
        return xyz if self.K is None else _project(self.K, xyz)

    def error(self, est: np.ndarray) -> float:
        """min over symmetries of the largest distance to est (D, M): exact, but the largest
        distance over every 16th point is a lower bound of each symmetry's error, so only the
        symmetries whose bound is below the full error of the most promising one need all points
        (about 1 in 20 of a discretised axis)."""

        def full(rows) -> np.ndarray:
            return (np.sum((self.coords(rows, slice(None)) - est[:, None, :]) ** 2, axis=0)).max(axis=1)

        lower = np.sum((self.coarse - est[:, None, self.every]) ** 2, axis=0).max(axis=1)
        upper = full([int(np.argmin(lower))])[0]
        rows = np.flatnonzero(lower < upper)
        return float(np.sqrt(min(upper, full(rows).min()) if rows.size else upper))


def _project(K: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixel coordinates (2, ...) of camera-frame coordinates (3, ...), as the toolkit's `misc.project_pts`."""
    uvw = np.tensordot(np.asarray(K, dtype=np.float64), xyz, axes=1)
    return uvw[:2] / uvw[2]


def _poses(R_est: np.ndarray, t_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(R_est, dtype=np.float64).reshape(-1, 3, 3), np.asarray(t_est, dtype=np.float64).reshape(-1, 3)


def mssd_batch(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray, syms: list[np.ndarray]) -> np.ndarray:
    """`mssd` of N estimates (R_est (N, 3, 3), t_est (N, 3)) of one object against one ground truth, (N,) metres."""
    points = np.asarray(points, dtype=np.float64)
    truth = _SymmetricTruth(R_gt, t_gt, points, syms)
    return np.array([truth.error((points @ R.T + t).T) for R, t in zip(*_poses(R_est, t_est))])


def mspd_batch(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray, points: np.ndarray, syms: list[np.ndarray]
) -> np.ndarray:
    """`mspd` of N estimates (R_est (N, 3, 3), t_est (N, 3)) of one object against one ground truth, (N,) pixels."""
    points = np.asarray(points, dtype=np.float64)
    truth = _SymmetricTruth(R_gt, t_gt, points, syms, K)
    return np.array([truth.error(_project(K, (points @ R.T + t).T)) for R, t in zip(*_poses(R_est, t_est))])


def mssd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray, syms: list[np.ndarray]) -> float:
    """Maximum Symmetry-Aware Surface Distance (metres): min over the symmetries S of the largest
    distance between a model point under the estimate and under the ground truth composed with S,
    e = min_S max_x ||R_est x + t_est - (R_gt (S_R x + S_t) + t_gt)|| (BOP 2020 Sec. 2.2; toolkit
    `pose_error.mssd`). points: (M, 3) metres; syms: 4x4, identity included."""
    return float(mssd_batch(R_est, t_est, R_gt, t_gt, points, syms)[0])


def mspd(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, K: np.ndarray, points: np.ndarray, syms: list[np.ndarray]
) -> float:
    """Maximum Symmetry-Aware Projection Distance (pixels): as `mssd` but between the points'
    projections with the 3x3 camera matrix K (BOP 2020 Sec. 2.2; toolkit `pose_error.mspd`)."""
    return float(mspd_batch(R_est, t_est, R_gt, t_gt, K, points, syms)[0])


def average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float:
    """Mean over the thresholds of the fraction of (estimate, ground truth) pairs with error <
    threshold. thresholds: (T,) shared, or (n, T) one row per pair (per-object scales). A missed
    object is an error of inf (or NaN): a failure at every threshold. NaN for no pairs."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return float("nan")
    e = np.where(np.isnan(e), np.inf, e)
    th = np.broadcast_to(np.asarray(thresholds, dtype=np.float64), (e.size, np.shape(thresholds)[-1]))
    return float(np.mean(e[:, None] < th))


def mssd_recall(errors: np.ndarray, diameters: float | np.ndarray) -> float:
    """BOP 2019 AR_MSSD: average recall at 0.05..0.50 x the object diameter (metres; one per pair or shared)."""
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), np.shape(errors)).reshape(-1, 1)
    return average_recall(errors, d * MSSD_THRESHOLD_FRACTIONS)


def mspd_recall(errors: np.ndarray, image_widths: float | np.ndarray) -> float:
    """BOP 2019 AR_MSPD: average recall at 5..50 px x image_width / 640 (one width per pair or shared)."""
    w = np.broadcast_to(np.asarray(image_widths, dtype=np.float64), np.shape(errors)).reshape(-1, 1)
    return average_recall(errors, w / MSPD_REFERENCE_WIDTH * MSPD_THRESHOLDS_PX)
