"""How sure a pose hypothesis is: its error in the frame its covariance is stated in, the depth
image's word on it, and the calibration figures that say how far to trust either. Pure numpy.

Frames and units (what `hypotheses.parquet`, the back ends and the recording all mean):
- A hypothesis T_co = (R, t) and the truth T_gt. Its error vector is e = (omega, dt): omega (rad)
  with R_gt = R Exp(omega), in the hypothesis's own object frame (the right perturbation gtsam's
  Pose3 uses); dt = t_gt - t (metres) in the camera frame. A learned uncertainty is one sigma per
  component of e (`sigmas`, (6,)).
- For the back ends (gtsam's Pose3 local coordinates at the hypothesis: rotation, then translation
  in the object frame), `pose_covariance` rotates the translation block into the object frame:
  blockdiag(diag(sr^2), R^T diag(st^2) R).
- Symmetric equivalents: a class with a continuous axis (can, bowl; not the mug, whose handle
  breaks it) has no rotation about it to be wrong about: e's rotation about the axis is removed,
  and its sigma there is `AXIS_SIGMA` (unobservable, not learned). A class whose metric is ADD-S
  (`Symmetry.adds`) takes its error to the nearest discrete equivalent of the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.core.geometry import exp_so3, log_so3, skew
from workbench.core.records import Symmetry

AXIS_SIGMA = np.pi  # rad: rotation about a continuous symmetry axis, which no image can fix


def continuous_axis(sym: Symmetry) -> np.ndarray | None:
    """The unit axis whose rotation no view can tell (None where there is none, or a feature breaks it)."""
    if sym.axis is None or sym.feature is not None:
        return None
    a = np.asarray(sym.axis, dtype=np.float64)
    return a / np.linalg.norm(a)


def _best_about_axis(C: np.ndarray, a: np.ndarray) -> np.ndarray:
    """C R_a(theta) with theta making it closest to the identity (max trace, closed form)."""
    aca = a @ C @ a
    theta = np.arctan2(np.trace(C @ skew(a)), np.trace(C) - aca)
    return C @ exp_so3(a * theta)


def error_vector(T_hyp: np.ndarray, T_gt: np.ndarray, sym: Symmetry = Symmetry()) -> np.ndarray:
    """e = (omega, dt) of one hypothesis (see the module docstring), to the nearest symmetric
    equivalent of the truth where the class has one."""
    R, t = T_hyp[:3, :3], T_hyp[:3, 3]
    a = continuous_axis(sym)
    cands = [np.eye(4)] + (sym.discrete_transforms() if sym.adds else [])
    best, best_cost = None, np.inf
    for S in cands:
        G = T_gt @ S
        C = R.T @ G[:3, :3]
        if a is not None:
            C = _best_about_axis(C, a)
        e = np.concatenate([log_so3(C), G[:3, 3] - t])
        cost = float(e[:3] @ e[:3])
        if cost < best_cost:
            best, best_cost = e, cost
    return best


def _axis_mask(a: np.ndarray | None) -> np.ndarray:
    """(3,) bool: which coordinate axis a unit axis `a` lies along (none where it lies along none)."""
    return np.zeros(3, bool) if a is None else np.abs(a) > 0.999


def masked_axes(sym: Symmetry) -> np.ndarray:
    """(3,) bool: the object-frame rotation axes not learned (a continuous symmetry axis that is a
    coordinate axis; the shipped classes' are z or y)."""
    return _axis_mask(continuous_axis(sym))


def with_unobservable_axis(sigmas: np.ndarray, model, frame_rotation: np.ndarray | None = None) -> np.ndarray:
    """Sigmas (..., 6) with the rotation about the model's continuous symmetry axis set to AXIS_SIGMA
    (the network learns no sigma there: no view can tell that rotation). The axis is the model's
    (its object frame); frame_rotation: as in pose_covariance, where the sigmas' frame is another."""
    out = np.array(sigmas, dtype=np.float64, copy=True)
    a = None if model is None else continuous_axis(model.symmetry)
    if a is not None and frame_rotation is not None:
        a = np.asarray(frame_rotation, dtype=np.float64) @ a  # the axis in the sigmas' frame
    out[..., :3][..., _axis_mask(a)] = AXIS_SIGMA
    return out


def pose_covariance(T_hyp: np.ndarray, sigmas: np.ndarray, frame_rotation: np.ndarray | None = None) -> np.ndarray:
    """The 6x6 covariance in gtsam's Pose3 local coordinates at T_hyp from the six sigmas
    (rotation rad in the object frame, translation metres in the camera frame). frame_rotation:
    where the sigmas' object frame is not T_hyp's (a dataset model registered onto the network's
    training mesh), the rotation from T_hyp's object frame to it."""
    s = np.asarray(sigmas, dtype=np.float64)
    R = np.asarray(T_hyp, dtype=np.float64)[:3, :3]
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.diag(s[:3] ** 2)
    if frame_rotation is not None:
        F = np.asarray(frame_rotation, dtype=np.float64)
        cov[:3, :3] = F.T @ cov[:3, :3] @ F
    cov[3:, 3:] = R.T @ np.diag(s[3:] ** 2) @ R
    return cov


def camera_translation_sigmas(T_hyp: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-axis translation sigmas (3,) in the camera frame of a Pose3 covariance (inverse of pose_covariance's block)."""
    R = np.asarray(T_hyp, dtype=np.float64)[:3, :3]
    return np.sqrt(np.clip(np.diag(R @ np.asarray(cov)[3:, 3:] @ R.T), 0.0, None))


# --- the depth image's word on a hypothesis --------------------------------------------------


@dataclass(frozen=True)
class DepthCheck:
    """What scoring against depth counts (see `depth_consistency`)."""

    cell_px: int = 3  # z-buffer cells: a model point is on the front surface if nearest in its cell
    tol_m: float = 0.005  # agreement: |measured - model| <= tol_m + tol_rel * z + tol_diameter * diameter
    tol_rel: float = 0.01
    tol_diameter: float = 0.02
    max_points: int = 600


def surface_samples(model) -> tuple[np.ndarray, np.ndarray]:
    """A model's points with outward normals (object frame), for the depth check: normals from each
    point's 12 nearest neighbours, turned away from the centre. The points, not a mesh: a dataset's
    models may be points only (YCB-Video's points.xyz), and renders and real frames are scored alike."""
    import open3d as o3d

    pts = np.asarray(model.points, dtype=np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    n = np.asarray(pc.normals).copy()
    n *= np.where(np.einsum("ij,ij->i", n, pts - pts.mean(axis=0)) < 0, -1.0, 1.0)[:, None]
    return pts, n


def depth_consistency(
    points_o: np.ndarray,
    poses: np.ndarray,
    depth: np.ndarray,
    K: tuple[float, float, float, float],
    diameter: float,
    check: DepthCheck = DepthCheck(),
    pixel_map: tuple[float, float, float] | None = None,
    normals_o: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 3) fractions of each hypothesis's visible model points that agree with the measured depth,
    are hidden behind something nearer, or violate free space (the measured surface lies behind
    where the model would be: the camera sees through it). Rows sum to 1, or to 0 where no point
    lands on a valid depth pixel.

    points_o (M, 3) object frame; poses (N, 4, 4) camera->object; depth (H, W) metres, 0 = none;
    K = fx, fy, cx, cy of the image the points project into; pixel_map (x0, y0, scale) maps those
    pixels into `depth`'s (a crop: (u - x0) * scale), None for the image itself. normals_o (M, 3):
    the points' outward normals (`surface_samples`): only points whose surface faces the camera
    count, so the model's far side, which a sparse z-buffer cannot hide, is not taken for surface."""
    pts = np.asarray(points_o, dtype=np.float64)
    nrm = None if normals_o is None else np.asarray(normals_o, dtype=np.float64)
    if len(pts) > check.max_points:
        step = -(-len(pts) // check.max_points)
        pts = pts[::step]
        nrm = None if nrm is None else nrm[::step]
    out = np.zeros((len(poses), 3))
    for j, T in enumerate(np.asarray(poses, dtype=np.float64)):
        out[j] = _depth_fractions(pts, nrm, T, depth, K, diameter, check, pixel_map)
    return out


def _depth_fractions(pts, nrm, T, depth, K, diameter: float, check: DepthCheck, pixel_map) -> tuple[float, float, float]:
    """One pose's (agree, hidden, free-space) fractions; zeros where no point lands on a valid depth pixel."""
    fx, fy, cx, cy = K
    H, W = depth.shape
    p = pts @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    ok = z > 1e-3
    if nrm is not None:
        ok &= np.einsum("ij,ij->i", nrm @ T[:3, :3].T, p) < 0  # facing the camera
    if not ok.any():
        return (0.0, 0.0, 0.0)
    u = fx * p[ok, 0] / z[ok] + cx
    v = fy * p[ok, 1] / z[ok] + cy
    zz = z[ok]
    if pixel_map is not None:
        x0, y0, s = pixel_map
        u, v = (u - x0) * s, (v - y0) * s
    ui, vi = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    if not inside.any():
        return (0.0, 0.0, 0.0)
    ui, vi, zz = ui[inside], vi[inside], zz[inside]
    cell_px = max(1, int(round(check.cell_px * (pixel_map[2] if pixel_map is not None else 1.0))))
    cell = (vi // cell_px) * (W // cell_px + 1) + ui // cell_px
    front = np.full(cell.max() + 1, np.inf)
    np.minimum.at(front, cell, zz)
    tol = check.tol_m + check.tol_rel * zz + check.tol_diameter * diameter
    surface = zz <= front[cell] + tol  # the model's own back faces are hidden by its front
    d = depth[vi[surface], ui[surface]]
    zs, ts = zz[surface], tol[surface]
    valid = d > 0
    n = int(valid.sum())
    if n == 0:
        return (0.0, 0.0, 0.0)
    d, zs, ts = d[valid], zs[valid], ts[valid]
    agree = np.abs(d - zs) <= ts
    hidden = d < zs - ts
    return (agree.sum() / n, hidden.sum() / n, (~agree & ~hidden).sum() / n)


# --- calibration --------------------------------------------------------------------------


def combine_weights(network: np.ndarray, depth: np.ndarray | None, coef: dict[str, float], appearance: np.ndarray | None = None) -> np.ndarray:
    """The weights the back ends use: softmax over a set's hypotheses of
    a * log(network weight) + b * agree - c * violate [+ d * appearance score] (the coefficients
    fitted on renders; without depth, a * log(network weight) alone, which is the network's weight
    sharpened or softened). An appearance score NaN (too little of the print visible) counts as the
    set's mean, so it moves no weight; with `coef` lacking "appearance" it is not used."""
    s = coef["network"] * np.log(np.clip(network, 1e-12, None))
    if depth is not None:
        s = s + coef["agree"] * depth[..., 0] - coef["violate"] * depth[..., 2]
    if appearance is not None and "appearance" in coef:
        s = s + coef["appearance"] * appearance_feature(appearance)
    return softmax(s)


def softmax(s: np.ndarray) -> np.ndarray:
    """Softmax over the last axis (a set's hypotheses), shifted by the max so no exp overflows."""
    w = np.exp(s - s.max(axis=-1, keepdims=True))
    return w / w.sum(axis=-1, keepdims=True)


def appearance_feature(scores: np.ndarray) -> np.ndarray:
    """Appearance scores (..., N) with each NaN replaced by its set's mean (0 where none is finite)."""
    a = np.asarray(scores, dtype=np.float64)
    fin = np.isfinite(a)
    n = fin.sum(axis=-1, keepdims=True)
    mean = np.where(n > 0, np.where(fin, a, 0.0).sum(axis=-1, keepdims=True) / np.maximum(n, 1), 0.0)
    return np.where(fin, a, mean)


def fit_weight_combination(
    network: np.ndarray, depth: np.ndarray | None, best: np.ndarray, iterations: int = 300, appearance: np.ndarray | None = None
) -> dict[str, float]:
    """Coefficients of `combine_weights` minimising the log loss of the best hypothesis
    (network (S, N), depth (S, N, 3) or None, appearance (S, N) or None, best (S,)): a
    conditional-logit fit by Newton steps."""
    logw = np.log(np.clip(network, 1e-12, None))
    feats = [logw] + ([depth[..., 0], -depth[..., 2]] if depth is not None else [])
    if appearance is not None:
        feats.append(appearance_feature(appearance))
    X = np.stack(feats, axis=-1)  # (S, N, F)
    beta = np.zeros(X.shape[-1])
    beta[0] = 1.0
    rows = np.arange(len(best))
    for _ in range(iterations):
        p = softmax(X @ beta)
        mean = np.einsum("sn,snf->sf", p, X)
        grad = (mean - X[rows, best]).mean(axis=0)
        dev = X - mean[:, None, :]
        hess = np.einsum("sn,snf,sng->fg", p, dev, dev) / len(best) + 1e-6 * np.eye(len(beta))
        step = np.linalg.solve(hess, grad)
        beta -= step
        if np.abs(step).max() < 1e-9:
            break
    out = {"network": float(beta[0])}
    if depth is not None:
        out.update(agree=float(beta[1]), violate=float(beta[2]))
    if appearance is not None:
        out["appearance"] = float(beta[-1])
    return out


def reliability(weights: np.ndarray, best: np.ndarray, bins: int = 10) -> dict:
    """How far the weights are a forecast of which hypothesis is best. weights (S, N), best (S,).

    log_loss: mean -ln(weight of the best) (uniform over N: ln N); ece: expected calibration error
    over every (set, hypothesis) pair, binned by weight; top_is_best: how often the top weight
    falls on the best; table: per weight bin its count, mean weight and how often it was the best."""
    w = np.asarray(weights, dtype=np.float64)
    S, N = w.shape
    is_best = np.zeros_like(w, dtype=bool)
    is_best[np.arange(S), best] = True
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(w.ravel(), edges) - 1, 0, bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        m = idx == b
        if not m.any():
            continue
        mean_w, freq = float(w.ravel()[m].mean()), float(is_best.ravel()[m].mean())
        table.append({"bin": f"{edges[b]:.1f}-{edges[b + 1]:.1f}", "count": int(m.sum()), "mean_weight": mean_w, "best_rate": freq})
        ece += m.sum() / w.size * abs(mean_w - freq)
    return {
        "sets": int(S),
        "log_loss": float(-np.log(np.clip(w[np.arange(S), best], 1e-12, None)).mean()),
        "uniform_log_loss": float(np.log(N)),
        "ece": float(ece),
        "top_is_best": float((w.argmax(axis=1) == best).mean()),
        "mean_top_weight": float(w.max(axis=1).mean()),
        "table": table,
    }


def coverage(errors: np.ndarray, sigmas: np.ndarray, masked: np.ndarray | None = None) -> dict[str, float]:
    """How often errors (S, 6) lie inside their sigmas (S, 6): per axis within 1 sigma (the mean
    over the axes), and the whole vector inside the chi-squared 95 % region (6 degrees of freedom
    less the masked axes, masked (S, 6) bool: rotation about a continuous symmetry axis)."""
    e, s = np.asarray(errors, dtype=np.float64), np.asarray(sigmas, dtype=np.float64)
    m = np.zeros_like(e, dtype=bool) if masked is None else np.asarray(masked, dtype=bool)
    z2 = np.where(m, 0.0, (e / s) ** 2)
    within = np.where(m, np.nan, (z2 <= 1.0).astype(float))
    from scipy.stats import chi2

    dof = 6 - m.sum(axis=1)
    inside95 = z2.sum(axis=1) <= chi2.ppf(0.95, dof)
    return {
        "sets": int(len(e)),
        "within_1sigma": float(np.nanmean(within)),
        "within_1sigma_rotation": float(np.nanmean(within[:, :3])),
        "within_1sigma_translation": float(np.nanmean(within[:, 3:])),
        "inside_chi2_95": float(inside95.mean()),
    }
