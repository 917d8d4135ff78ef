"""Back ends by name: the max-mixture method and the paper's baselines, on the same interface.

Every strategy sees the same hypotheses; they differ only in the factor they add per observation:
- max-mixture: one max-mixture factor over all N hypotheses (the method);
- averaging: a Gaussian factor on the mean hypothesis (chordal mean rotation, mean translation);
- random: a Gaussian factor on one hypothesis drawn uniformly (seeded) — a single-hypothesis system;
- single: a Gaussian factor on the first branch;
- hybrid: the max-mixture's components as the modes of a hybrid factor, solved by GTSAM's
  HybridSmoother (`workbench.backend.hybrid`): inference over the discrete choice itself;
- oracle: a Gaussian factor on the hypothesis closest to the ground truth (an upper bound);
- odometry: no object factors.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any

import gtsam
import numpy as np

from workbench.backend import BACKENDS, BackendContext, default_backends
from workbench.backend.base import Backend, Observation
from workbench.backend.builtins import AVERAGING, HYBRID, MAX_MIXTURE, ODOMETRY, ORACLE, RANDOM, SINGLE
from workbench.backend.hybrid import HybridSlam
from workbench.backend.maxmix import MaxMixture, NullHypothesis, max_mixture_factor
from workbench.backend.params import (
    BackendParams,
    MaxMixtureParams,
    NoiseParams,
)
from workbench.backend.slam import Isam2Slam
from workbench.core.geometry import average_poses, medoid_index
from workbench.core.metrics import add_error
from workbench.core.records import Frame, ObjectModel, PoseHypotheses


class GaussianStrategy:
    """One Gaussian between-factor per observation on the hypothesis `choose` picks (or the pose
    `measurement` returns): subclass it for a single-hypothesis back end (see README "Extending")."""

    name = ""
    switches = False

    def __init__(self, models: dict[str, ObjectModel], params: NoiseParams, seed: int = 0):
        self.models = models
        self.params = params
        self.seed = seed

    def covariance(self, obj: str) -> np.ndarray:
        """The fixed covariance (NoiseParams' sigmas, the translation scaled by the object's diameter)."""
        d = self.models[obj].diameter if obj in self.models else 1.0
        s = np.array(self.params.fixed_sigmas(d))
        return np.diag(s**2)

    def covariances(self, hyps: PoseHypotheses) -> np.ndarray:
        """(N, 6, 6): each hypothesis's own covariance (--observation-noise learned, where the front
        end gave them), else the fixed one for all."""
        if self.params.observation_noise == "learned" and hyps.covariances is not None:
            return hyps.covariances
        return np.broadcast_to(self.covariance(hyps.object), (hyps.n, 6, 6))

    def measurement_covariance(self, hyps: PoseHypotheses, chosen: int | None) -> np.ndarray:
        """The covariance of the factor on hypothesis `chosen` (None: the weighted mean pose, whose
        covariance is the weighted mean of the components')."""
        covs = self.covariances(hyps)
        if chosen is not None:
            return covs[chosen]
        return np.einsum("n,nij->ij", hyps.weights_or_equal(), covs)

    def choose(self, hyps: PoseHypotheses, frame: Frame) -> int | None:
        """The branch a single-hypothesis baseline uses (None: no factor)."""
        raise NotImplementedError

    def measurement(self, hyps: PoseHypotheses, frame: Frame) -> tuple[np.ndarray, int | None] | None:
        j = self.choose(hyps, frame)
        return None if j is None else (hyps.poses[j], j)

    def mixture(self, hyps: PoseHypotheses) -> MaxMixture:
        return MaxMixture(hyps.poses, self.covariances(hyps), hyps.weights)

    def observation(self, kc: int, ko: int, hyps: PoseHypotheses, frame: Frame) -> Observation | None:
        m = self.measurement(hyps, frame)
        if m is None:
            return None
        z, chosen = m
        noise = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(self.measurement_covariance(hyps, chosen)))
        factor = gtsam.BetweenFactorPose3(kc, ko, gtsam.Pose3(z), noise)
        return Observation(factor, self.mixture(hyps), chosen)

    def initial_relative_pose(self, hyps: PoseHypotheses, frame: Frame) -> np.ndarray | None:
        m = self.measurement(hyps, frame)
        return None if m is None else m[0]


class Averaging(GaussianStrategy):
    """A Gaussian factor on the mean hypothesis (chordal mean rotation, mean translation)."""

    name = AVERAGING

    def measurement(self, hyps, frame):
        return average_poses(hyps.poses, hyps.weights), None


class Random(GaussianStrategy):
    """A Gaussian factor on one hypothesis drawn uniformly (seeded)."""

    name = RANDOM

    def choose(self, hyps, frame):
        # Seeded per (run seed, frame, object), so a choice does not depend on what else was seen.
        rng = np.random.default_rng([self.seed, frame.index, zlib.crc32(hyps.object.encode())])
        return int(rng.integers(hyps.n))


class Single(GaussianStrategy):
    """A Gaussian factor on the first branch."""

    name = SINGLE

    def choose(self, hyps, frame):
        return 0


class Oracle(GaussianStrategy):
    """A Gaussian factor on the hypothesis closest to the ground truth (an upper bound)."""

    name = ORACLE

    def choose(self, hyps, frame):
        gt = frame.gt_object_poses.get(hyps.object)
        if gt is None or hyps.object not in self.models:
            return None
        pts = self.models[hyps.object].points
        return int(np.argmin([add_error(T, gt, pts) for T in hyps.poses]))


class OdometryOnly(GaussianStrategy):
    """Odometry only, no object factors."""

    name = ODOMETRY

    def observation(self, kc, ko, hyps, frame):
        return None

    def initial_relative_pose(self, hyps, frame):
        return None


class MaxMixtureStrategy(GaussianStrategy):
    """One max-mixture factor over all N hypotheses (the paper's method)."""

    name = MAX_MIXTURE
    switches = True

    def __init__(self, models, params, seed=0, null: NullHypothesis | None = None, factor: str = "custom"):
        super().__init__(models, params, seed)
        self.null = null
        if factor not in ("swap", "custom"):
            raise ValueError(f"max-mixture factor {factor!r}: swap or custom")
        self.swaps = factor == "swap"  # the back end installs the active component and swaps it (maxmix.component_factor)

    def mixture(self, hyps):
        return MaxMixture(
            hyps.poses,
            self.covariances(hyps),
            hyps.weights,
            null=self.null,
            null_measurement=average_poses(hyps.poses, hyps.weights) if self.null else None,
        )

    def observation(self, kc, ko, hyps, frame):
        mix = self.mixture(hyps)
        return Observation(None if self.swaps else max_mixture_factor(kc, ko, mix), mix)

    def initial_relative_pose(self, hyps, frame):
        # A new landmark starts at one hypothesis of its first observation: the most likely one
        # when the front end gives weights, else the translation medoid. Spurious hypotheses mostly
        # err in position while the near-truth and symmetric ones share the object's centre, so
        # the medoid starts the landmark where it is; a wrong orientation is then corrected by
        # component switches as later views disagree with it.
        if hyps.weights is not None and np.ptp(hyps.weights) > 1e-9:
            return hyps.poses[int(np.argmax(hyps.weights))]
        return hyps.poses[medoid_index(hyps.poses)]


class HybridStrategy(MaxMixtureStrategy):
    """Max-mixture's components as the modes of a hybrid factor, solved by GTSAM's HybridSmoother.

    The same components (and null component) and landmark start as max-mixture; the factor is
    built by `HybridSlam` from `mixture()`."""

    name = HYBRID

    def observation(self, kc, ko, hyps, frame):
        raise NotImplementedError("hybrid observations are built by workbench.backend.hybrid.HybridSlam")


def null_of(options: Any) -> NullHypothesis | None:
    """The null component a back end's own options ask for (MaxMixtureParams, HybridParams), or None."""
    if options is None or not getattr(options, "null_hypothesis", False):
        return None
    return NullHypothesis(options.null_weight, options.null_sigma_scale)


def strategy_backend(cls: type[GaussianStrategy]):
    """A `BackendSpec.make` for a strategy class: its factors on iSAM2 (`Isam2Slam`)."""

    def make(ctx: BackendContext) -> Isam2Slam:
        noise = ctx.params.noise
        if issubclass(cls, MaxMixtureStrategy):
            own = ctx.options if isinstance(ctx.options, MaxMixtureParams) else MaxMixtureParams()
            strategy = cls(ctx.models, noise, ctx.seed, null_of(ctx.options), own.factor_for(ctx.params.isam2.smoother))
        else:
            strategy = cls(ctx.models, noise, ctx.seed)
        return _with_archive(Isam2Slam(strategy, ctx.odometry_sigmas, noise, ctx.params.isam2), ctx)

    return make


def _hybrid(ctx: BackendContext) -> HybridSlam:
    noise = ctx.params.noise
    params = ctx.options if ctx.options is not None else ctx.params.hybrid
    return _with_archive(HybridSlam(HybridStrategy(ctx.models, noise, ctx.seed, null_of(params)), ctx.odometry_sigmas, noise, params), ctx)


def _with_archive(slam, ctx: BackendContext):
    """The back end retiring its observations where its context says (a run's folder), else in memory."""
    if ctx.archive is not None:
        slam.archive = ctx.archive
    return slam


make_max_mixture = strategy_backend(MaxMixtureStrategy)  # the registry's `make`s (workbench.backend.builtins)
make_averaging = strategy_backend(Averaging)
make_random = strategy_backend(Random)
make_single = strategy_backend(Single)
make_oracle = strategy_backend(Oracle)
make_odometry = strategy_backend(OdometryOnly)
make_hybrid = _hybrid


def make_backend(
    name: str,
    models: dict[str, ObjectModel],
    odometry_sigmas: np.ndarray,
    params: BackendParams | None = None,
    seed: int = 0,
    null: NullHypothesis | None = None,
    options: Any = None,
    archive: Any = None,
) -> Backend:
    """The registered back end `name` (an unknown name is an error listing the known ones). `null`: a
    null component for max-mixture or hybrid, as their own options' null_* fields say it."""
    spec = BACKENDS.get(name)
    if null is not None:
        if spec.options is None or not hasattr(spec.options, "null_weight"):
            raise ValueError(f"back end {name} has no null component")
        own = options if options is not None else spec.options()
        options = dataclasses.replace(own, null_hypothesis=True, null_weight=null.weight, null_sigma_scale=null.sigma_scale)
    return spec.make(BackendContext(models, odometry_sigmas, params or BackendParams(), seed, options, archive))


__all__ = ["BACKENDS", "GaussianStrategy", "MaxMixtureStrategy", "default_backends", "make_backend", "strategy_backend"]
