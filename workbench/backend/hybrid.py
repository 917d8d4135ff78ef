"""Hybrid inference over "which hypothesis is right": one discrete mode per observation.

Max-mixture picks, at every linearisation, the component that best explains the current estimate
(a max over modes inside a least-squares problem). Here each observation is a
`gtsam.HybridNonlinearFactor` with a discrete key M(k) of N modes (N + 1 with the null
component); mode j is the Gaussian between-factor on hypothesis j with the constant
-log w_j + 0.5 log det S_j (the same component constants as `MaxMixture`). GTSAM's
`HybridSmoother` eliminates the continuous variables and keeps the discrete posterior as a
decision tree; its MPE gives the modes and, given them, the continuous MAP.

Exact up to these approximations, each a parameter (`HybridParams`):
- pruning: after each update the discrete posterior keeps its `leaves` most probable
  joint assignments (HybridSmoother's maxNrLeaves);
- fixing: a mode whose marginal exceeds `fix_threshold` is fixed (HybridSmoother's
  marginalThreshold); measured on the built-in scene, 0.99 and 0.9999 give the same modes;
- commitment: after each frame its modes are committed to the MPE (the Bayes net is replaced by
  its Gaussian part for that assignment, `choose`): a frame's observations are decided jointly,
  with the continuous variables integrated out, and not revisited later (max-mixture can switch
  an old observation at any relinearisation). Without it the decision trees keep every pruned key
  and an update's cost grows with the run (measured: 0.2 s/frame at frame 50, 1.4 s at 250).
- relinearisation: HybridSmoother linearises each factor once, and its own `relinearize()`
  eliminates the whole graph without pruning; instead, every `relinearize_every` frames
  the smoother is rebuilt from the committed (now Gaussian) graph at the current estimate.

Observations enter one per update (an update with all of a frame's observations multiplies
their mode counts before pruning: 5^5 x the surviving leaves).
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

import gtsam
import numpy as np

from workbench.backend.base import ObservationRecord, Strategy
from workbench.backend.common import L, SlamBase, X
from workbench.backend.maxmix import MaxMixture
from workbench.backend.params import HybridParams, NoiseParams
from workbench.core.geometry import medoid_index
from workbench.core.records import Frame, PoseHypotheses

log = logging.getLogger("workbench.backend")

M = gtsam.symbol_shorthand.M  # discrete modes, one per observation


def hybrid_factor(key_camera: int, key_object: int, key_mode: int, mixture: MaxMixture) -> gtsam.HybridNonlinearFactor:
    """The observation's components as the modes of one hybrid factor."""
    comps = []
    for j, z in enumerate(mixture.measurements):
        S = mixture.sqrt_info[j]
        noise = gtsam.noiseModel.Gaussian.Information(S.T @ S)
        comps.append((gtsam.BetweenFactorPose3(key_camera, key_object, z, noise), float(mixture.log_norm[j] - mixture.log_norm.min())))
    return gtsam.HybridNonlinearFactor((key_mode, len(comps)), comps)


class MixtureStrategy(Strategy, Protocol):
    """A strategy whose observations are mixtures (`strategies.HybridStrategy`): the modes."""

    def mixture(self, hyps: PoseHypotheses) -> MaxMixture: ...


class HybridSlam(SlamBase):
    """The `Backend` (records, online and final estimates, switch events) on a
    `gtsam.HybridSmoother`; `active()` is the observation's mode in the current MPE."""

    strategy: MixtureStrategy

    def __init__(self, strategy: MixtureStrategy, odometry_sigmas: np.ndarray, noise: NoiseParams | None = None, params: HybridParams | None = None):
        self.params = params or HybridParams()
        super().__init__(strategy, odometry_sigmas, noise or NoiseParams(), self.params.switch_window)
        self._smoother = self._new_smoother()
        self._values = gtsam.Values()  # current estimate
        self._committed: dict[int, int] = {}  # mode key -> committed mode
        self._mpe: dict[int, int] = {}  # mode key -> mode in the latest MPE (committed ones included)
        self._n_modes = 0
        self._frames_since_relin = 0
        self._pending: dict[str, list] = {}  # new landmarks' held-back views: (frame, camera index, hypotheses)

    def _new_smoother(self) -> gtsam.HybridSmoother:
        return gtsam.HybridSmoother(self.params.fix_threshold)

    def _update(self, graph: gtsam.HybridNonlinearFactorGraph, values: gtsam.Values) -> None:
        self._smoother.update(graph, values, self.params.leaves)

    def _solve(self) -> None:
        hv = self._smoother.optimize()
        self._values = self._smoother.linearizationPoint().retract(hv.continuous())
        self._mpe = dict(self._committed)
        self._mpe.update({int(k): int(v) for k, v in hv.discrete().items()})

    def _assignment(self) -> gtsam.DiscreteValues:
        dv = gtsam.DiscreteValues()
        for k, v in self._mpe.items():
            dv[k] = v
        return dv

    def _commit(self) -> None:
        """Fix every open mode to the MPE: keep the Gaussian Bayes net of that assignment."""
        gbn = self._smoother.hybridBayesNet().choose(self._assignment())
        hbn = gtsam.HybridBayesNet()
        for k in range(gbn.size()):
            hbn.push_back(gbn.at(k))
        self._smoother.reInitialize(hbn)
        self._committed = dict(self._mpe)

    def _relinearize(self) -> None:
        """Rebuild from the committed graph, linearised at the current estimate."""
        graph = self._smoother.allFactors().restrict(self._assignment())
        # Old cameras first, the landmarks and the newest camera last: the next updates touch only
        # those, so they re-eliminate the end of the Bayes net, not the chain behind it.
        order = gtsam.Ordering()
        n = len(self.frame_indices) + 1 if self._values.exists(X(len(self.frame_indices))) else len(self.frame_indices)
        for k in range(n - 1):
            order.push_back(X(k))
        for key in self.landmark_keys.values():
            order.push_back(key)
        order.push_back(X(n - 1))
        self._smoother = self._new_smoother()
        self._smoother.update(graph, self._values, self.params.leaves, order)
        self._solve()
        self._frames_since_relin = 0

    def _lin(self, key: int) -> gtsam.Pose3:
        return self._smoother.linearizationPoint().atPose3(key)

    def _update_frame(self, frame: Frame, hypotheses: list[PoseHypotheses], first_pose: np.ndarray | None) -> None:
        t0 = time.perf_counter()
        i = len(self.frame_indices)
        xi = X(i)
        graph = gtsam.HybridNonlinearFactorGraph()
        values = gtsam.Values()
        factor, T_wc = self._camera_factor(frame, first_pose)
        graph.add(factor)
        if i > 0:
            values.insert(X(i - 1), self._lin(X(i - 1)))  # the smoother linearises new factors at these
        values.insert(xi, gtsam.Pose3(T_wc))
        self._update(graph, values)
        new_records: list[ObservationRecord] = []
        for hyps in hypotheses:
            if hyps.object in self.landmark_keys:
                rec = self._observe(frame, i, hyps, None)
                if rec is not None:
                    new_records.append(rec)
                continue
            # A new landmark's first view cannot tell its modes apart (any mode fits a free
            # landmark exactly), so committing it alone would be a coin toss: hold its views back
            # until it has been seen in init_views frames, then add them together.
            pending = self._pending.setdefault(hyps.object, [])
            pending.append((frame, i, hyps))
            if len(pending) >= self.params.init_views:
                T_wo = self._landmark_start(pending, T_wc)
                for f, ik, h in self._pending.pop(hyps.object):
                    rec = self._observe(f, ik, h, T_wo if hyps.object not in self.landmark_keys else None)
                    if rec is not None:
                        new_records.append(rec)
        self._solve()
        self._commit()
        self._frames_since_relin += 1
        if self._frames_since_relin >= self.params.relinearize_every:
            self._relinearize()
        late = any(r.frame != frame.index for r in new_records)
        self.records.extend(new_records)
        if late:  # held-back views of an earlier frame: keep the records in frame order
            self.records.sort(key=lambda r: r.camera)
        self._frame_done(frame, self._values.atPose3(xi).matrix(), {n: self._values.atPose3(k).matrix() for n, k in self.landmark_keys.items()}, t0)
        self._recheck(frame.index, {r.object for r in new_records}, self.online_landmarks[-1])
        for rec in new_records:
            rec.active_online = rec.active_now = self._mpe.get(rec.mode_key)
            self._by_object.setdefault(rec.object, []).append(rec)

    def _landmark_start(self, pending: list, T_wc_now: np.ndarray | None) -> np.ndarray:
        """Where a new landmark starts: the world pose, among all hypotheses of its held-back
        views, whose translation is the medoid (the views agree where the object is; a single
        view's hypotheses may all be off)."""
        poses = []
        for _, ik, h in pending:
            T_wc = self.online_cameras[ik] if ik < len(self.online_cameras) else T_wc_now
            poses.append(T_wc @ h.poses)
        poses = np.concatenate(poses)
        return poses[medoid_index(poses)]

    def _observe(self, frame: Frame, i: int, hyps: PoseHypotheses, T_wo: np.ndarray | None) -> ObservationRecord | None:
        """Add one observation (camera X(i)) as a hybrid factor; T_wo: the start of a new landmark."""
        key = self.landmark_keys.get(hyps.object, L(len(self.landmark_keys)))
        mix = self.strategy.mixture(hyps)
        mk = M(self._n_modes)
        graph = gtsam.HybridNonlinearFactorGraph()
        graph.add(hybrid_factor(X(i), key, mk, mix))
        values = gtsam.Values()
        values.insert(X(i), self._lin(X(i)))
        values.insert(key, gtsam.Pose3(T_wo) if T_wo is not None else self._lin(key))
        try:
            self._update(graph, values)
        except RuntimeError as exc:
            # The smoother records a factor before eliminating it: rebuild without it.
            self._drop_last(frame, hyps.object, exc)
            return None
        if T_wo is not None:
            self.landmark_keys[hyps.object] = key
        self._n_modes += 1
        return ObservationRecord(frame.index, i, hyps.object, mix, None, mode_key=mk)

    def _drop_last(self, frame: Frame, obj: str, exc: Exception) -> None:
        msg = (
            f"frame {frame.index}: {obj}: hybrid update failed ({type(exc).__name__}: {str(exc).strip().splitlines()[0][:120]}); observation dropped"
        )
        self.faults.append(msg)
        log.warning("%s: %s", self.name, msg)
        graph = self._smoother.allFactors()
        keep = gtsam.HybridNonlinearFactorGraph()
        for f in range(graph.size() - 1):
            keep.push_back(graph.at(f))
        values = self._smoother.linearizationPoint()
        used = keep.keys()
        init = gtsam.Values()
        for k in values.keys():
            if used.exists(k):
                init.insert(k, values.atPose3(k))
        self._smoother = self._new_smoother()
        self._smoother.update(keep, init, self.params.leaves)

    def _active_now(self, rec: ObservationRecord, T_wo: np.ndarray) -> int | None:
        return self._mpe.get(rec.mode_key)

    def active(self, rec: ObservationRecord, T_wc: np.ndarray | None = None, T_wo: np.ndarray | None = None) -> int | None:
        """Its mode in the latest MPE, whatever the estimates given."""
        return self._mpe.get(rec.mode_key)

    def finish(self) -> None:
        # Landmarks seen in fewer than init_views frames join now (their modes decided
        # together), then Gauss-Newton steps (rebuilds) at the final estimate.
        late = []
        for obj, pending in self._pending.items():
            T_wo = self._landmark_start(pending, None)
            for f, ik, h in pending:
                rec = self._observe(f, ik, h, T_wo if obj not in self.landmark_keys else None)
                if rec is not None:
                    late.append(rec)
        self._pending = {}
        if late:
            self._solve()
            self._commit()
            for rec in late:
                rec.active_online = rec.active_now = self._mpe.get(rec.mode_key)
            self.records = sorted(self.records + late, key=lambda r: r.camera)
        for _ in range(self.params.final_iterations):
            self._relinearize()

    def estimate(self) -> gtsam.Values:
        return self._values
