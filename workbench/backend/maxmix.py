"""The max-mixture factor (Olson & Agarwal, RSS 2012 / IJRR 2013) on the relative pose camera->object.

The measurement model is the paper's h(X) = T_wc^-1 T_wo; component j has measurement Z_j (one
pose hypothesis), weight w_j and covariance S_j. At each linearisation only the component that
maximises w_j N(r_j; 0, S_j) is active, i.e. the one with the smallest

    0.5 |L_j e_j|^2 + c_j,   e_j = Local(Z_j, h),  L_j^T L_j = S_j^-1,  c_j = -log w_j + 0.5 log det S_j.

The factor returns that component's whitened residual L_j e_j and its Jacobians, plus one constant
row sqrt(2 (c_j - min_k c_k)) so that its error 0.5|r|^2 is comparable across components (the
problem stays a nonlinear least-squares one). Local is gtsam's Pose3::localCoordinates, the same
error a BetweenFactorPose3 uses, so with one component this factor equals a BetweenFactor.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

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
