"""The max-mixture factor (Olson & Agarwal, RSS 2012 / IJRR 2013) on the relative pose camera->object.

The measurement model is the paper's h(X) = T_wc^-1 T_wo; component j has measurement Z_j (one
pose hypothesis), weight w_j and covariance S_j. At each linearisation only the component that
maximises w_j N(r_j; 0, S_j) is active, i.e. the one with the smallest

    0.5 |L_j e_j|^2 + c_j,   e_j = Local(Z_j, h),  L_j^T L_j = S_j^-1,  c_j = -log w_j + 0.5 log det S_j.

The factor returns that component's whitened residual L_j e_j and its Jacobians, plus one constant
row sqrt(2 (c_j - min_k c_k)) so that its error 0.5|r|^2 is comparable across components (the
problem stays a nonlinear least-squares one). Local is gtsam's Pose3::localCoordinates, the same
error a BetweenFactorPose3 uses, so with one component this factor equals a BetweenFactor.

Two ways to put it in iSAM2 (MaxMixtureParams.factor): `max_mixture_factor`, a Python
`CustomFactor` that re-selects each time iSAM2 linearises it (every factor of a landmark, each time
the landmark is relinearised: its cost grows with the map); or `component_factor`, the active
component as a plain C++ `BetweenFactorPose3`, swapped by the back end (iSAM2's
removeFactorIndices) when a re-check at the current estimate finds another component ahead.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from workbench.core.geometry import inv, log_so3

_SQRT_INFO: dict[bytes, np.ndarray] = {}


def _shared_sqrt_information(cov: np.ndarray) -> np.ndarray:
    key = np.ascontiguousarray(cov, dtype=np.float64).tobytes()
    L = _SQRT_INFO.get(key)
    if L is None:
        if len(_SQRT_INFO) > 10_000:  # per-observation covariances (not this project's): do not hoard
            _SQRT_INFO.clear()
        L = _SQRT_INFO[key] = sqrt_information(cov)
        L.setflags(write=False)  # shared: nobody may change it in place
    return L


def sqrt_information(cov: np.ndarray) -> np.ndarray:
    """Upper-triangular L with L^T L = cov^-1."""
    return np.linalg.cholesky(np.linalg.inv(cov)).T


@dataclass
class NullHypothesis:
    """An extra wide component meaning 'all N hypotheses are wrong' (beyond the paper; off by default).

    Tuned on seeds 10-11 of the built-in scene over inclusion rates 0.9-0.1 and a harsh front end
    (benchmarks/degradation.py --tune): the weight and width that kept max-mixture closest to
    odometry alone at its worst condition."""

    weight: float = 0.005
    sigma_scale: float = 30.0  # its covariance is the components' scaled by sigma_scale**2


class MaxMixture:
    """Components of one max-mixture observation, and the selection rule. No gtsam keys here."""

    def __init__(
        self,
        measurements: np.ndarray,
        covariances: np.ndarray,
        weights: np.ndarray | None = None,
        null: NullHypothesis | None = None,
        null_measurement: np.ndarray | None = None,
    ):
        Z = np.asarray(measurements, dtype=np.float64).reshape(-1, 4, 4)
        n = len(Z)
        covs = np.asarray(covariances, dtype=np.float64)
        covs = np.broadcast_to(covs, (n, 6, 6)) if covs.shape == (6, 6) else covs.reshape(n, 6, 6)
        w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64) / np.sum(weights)
        self.n_hypotheses = n
        if null is not None:
            centre = Z[0] if null_measurement is None else null_measurement
            Z = np.concatenate([Z, centre[None]])
            covs = np.concatenate([covs, covs[:1] * null.sigma_scale**2])
            w = np.append(w * (1.0 - null.weight), null.weight)
        if np.any(w <= 0):
            raise ValueError("max-mixture weights must be > 0")
        self.measurements = [gtsam.Pose3(z) for z in Z]
        self._inv_z: np.ndarray | None = None  # `stacked`'s, made when first re-checked
        # one shared (6, 6) array per distinct covariance: every observation of an object has the
        # same, and a long run holds millions of components (a copy each was 1.3 KB per record)
        self.sqrt_info = [_shared_sqrt_information(c) for c in covs]
        logdet = np.array([np.linalg.slogdet(c)[1] for c in covs])
        self.log_norm = -np.log(w) + 0.5 * logdet
        self.norm_rows = np.sqrt(2.0 * (self.log_norm - self.log_norm.min()))

    @classmethod
    def from_arrays(cls, measurements: np.ndarray, sqrt_info: list[np.ndarray], log_norm: np.ndarray, n_hypotheses: int) -> MaxMixture:
        """A mixture rebuilt from its stored parts (workbench.backend.archive), nothing recomputed."""
        m = cls.__new__(cls)
        m.n_hypotheses = n_hypotheses
        m.measurements = [gtsam.Pose3(z) for z in measurements]
        m._inv_z = None
        m.sqrt_info = list(sqrt_info)
        m.log_norm = np.asarray(log_norm, dtype=np.float64)
        m.norm_rows = np.sqrt(2.0 * (m.log_norm - m.log_norm.min()))
        return m

    @property
    def null_index(self) -> int | None:
        return self.n_hypotheses if len(self.measurements) > self.n_hypotheses else None

    def whitened(self, h: gtsam.Pose3) -> list[np.ndarray]:
        """Each component's whitened residual L_j Local(Z_j, h)."""
        return [self.sqrt_info[j] @ z.localCoordinates(h) for j, z in enumerate(self.measurements)]

    def scores(self, h: gtsam.Pose3) -> np.ndarray:
        """Negative log-likelihood (up to a constant) of each component at relative pose h."""
        return np.array([0.5 * float(r @ r) for r in self.whitened(h)]) + self.log_norm

    def select(self, h: gtsam.Pose3) -> int:
        return int(np.argmin(self.scores(h)))

    def mahalanobis(self, h: gtsam.Pose3) -> np.ndarray:
        """Mahalanobis distance of h to each component."""
        return np.array([np.linalg.norm(r) for r in self.whitened(h)])

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4, 4) inverse measurements and (K, 6, 6) square-root informations, for `select_many`;
        the second shared by every mixture of the same covariances."""
        inv_z = self._inv_z
        if inv_z is None:
            inv_z = self._inv_z = inv(np.stack([z.matrix() for z in self.measurements]))
        key = tuple(id(L) for L in self.sqrt_info)
        hit = _STACKED.get(key)
        if hit is None:
            if len(_STACKED) > 10_000:
                _STACKED.clear()
            hit = _STACKED[key] = (tuple(self.sqrt_info), np.stack(self.sqrt_info))
        return inv_z, hit[1]


# keyed by the shared arrays' ids; each entry holds the arrays too, so no id is reused while it stands
_STACKED: dict[tuple[int, ...], tuple[tuple[np.ndarray, ...], np.ndarray]] = {}


def se3_log(T: np.ndarray) -> np.ndarray:
    """(..., 6) gtsam's Pose3.Logmap of (..., 4, 4) poses (rotation first), batched: with gtsam's
    Expmap chart, Z.localCoordinates(h) = se3_log(Z^-1 h)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = log_so3(R)
    theta = np.linalg.norm(w, axis=-1, keepdims=True)
    small = theta < 1e-10
    safe = np.where(small, 1.0, theta)
    W = w / safe
    WT = _cross(W, t)
    u = t - 0.5 * safe * WT + (1.0 - safe / (2.0 * np.tan(0.5 * safe))) * _cross(W, WT)
    return np.concatenate([w, np.where(small, t, u)], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # np.cross's checks cost more than the products here
    return np.stack(
        [a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2], a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]],
        axis=-1,
    )


def select_many(mixtures: list[MaxMixture], relative: np.ndarray) -> np.ndarray:
    """`select` of each mixture at its (4, 4) relative pose camera->object, in one batch per
    number of components: the switch re-checks' cost in numpy rather than per component."""
    out = np.empty(len(mixtures), dtype=np.int64)
    sizes = np.array([len(m.measurements) for m in mixtures])
    for k in np.unique(sizes):
        idx = np.flatnonzero(sizes == k)
        parts = [mixtures[i].stacked() for i in idx]
        inv_z = np.stack([p[0] for p in parts])  # (R, K, 4, 4)
        Ls = np.stack([p[1] for p in parts])  # (R, K, 6, 6)
        e = se3_log(inv_z @ relative[idx][:, None])  # (R, K, 6)
        r = np.einsum("rkij,rkj->rki", Ls, e)
        scores = 0.5 * np.einsum("rki,rki->rk", r, r) + np.stack([mixtures[i].log_norm for i in idx])
        out[idx] = np.argmin(scores, axis=1)
    return out


def component_distances(mixtures: list[MaxMixture], relative: np.ndarray, components: list[int]) -> np.ndarray:
    """Squared Mahalanobis distance of each mixture's component `components[i]` at its (4, 4)
    relative pose camera->object, in one batch (the hybrid back end's re-open gate)."""
    if not mixtures:
        return np.zeros(0)
    parts = [m.stacked() for m in mixtures]
    inv_z = np.stack([p[0][j] for p, j in zip(parts, components)])  # (R, 4, 4)
    Ls = np.stack([p[1][j] for p, j in zip(parts, components)])  # (R, 6, 6)
    r = np.einsum("rij,rj->ri", Ls, se3_log(inv_z @ relative))
    return np.einsum("ri,ri->r", r, r)


_NOISE: dict[bytes, gtsam.noiseModel.Gaussian] = {}


def component_factor(key_camera: int, key_object: int, mixture: MaxMixture, j: int) -> gtsam.BetweenFactorPose3:
    """Component j alone, as a C++ factor: the max-mixture factor's residual with j active (its
    constant normalisation row aside, which moves no estimate)."""
    L = mixture.sqrt_info[j]
    key = L.tobytes()
    noise = _NOISE.get(key)
    if noise is None:
        if len(_NOISE) > 10_000:
            _NOISE.clear()
        noise = _NOISE[key] = gtsam.noiseModel.Gaussian.SqrtInformation(np.ascontiguousarray(L))
    return gtsam.BetweenFactorPose3(key_camera, key_object, mixture.measurements[j], noise)


def max_mixture_factor(key_camera: int, key_object: int, mixture: MaxMixture) -> gtsam.CustomFactor:
    """A gtsam factor on (T_wc, T_wo); its error dimension is 7 (6 + the normalisation row)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        want = H is not None
        h, Hc, Ho = _with_jacobians(values.atPose3(key_camera).between, values.atPose3(key_object), want)
        j = mixture.select(h)
        e, _, Hh = _with_jacobians(mixture.measurements[j].localCoordinates, h, want)
        L = mixture.sqrt_info[j]
        r = np.empty(7)
        r[:6] = L @ e
        r[6] = mixture.norm_rows[j]
        if want:
            J = L @ Hh
            zero = np.zeros((1, 6))
            H[0] = np.vstack([J @ Hc, zero])
            H[1] = np.vstack([J @ Ho, zero])
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(7), [key_camera, key_object], error)


def _with_jacobians(f, x, want: bool):
    """f(x), with gtsam's two 6x6 Jacobians (filled in place) where wanted: (value, H1, H2)."""
    if not want:
        return f(x), None, None
    H1, H2 = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    return f(x, H1, H2), H1, H2
