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
- late commitment (`window`, `reopen_gate`): after each frame the Bayes net is replaced by its
  Gaussian part for the MPE (`choose`; without it the decision trees keep every pruned key and an
  update's cost grows with the run: 0.2 s/frame at frame 50, 1.4 s at 250), but that choice is
  provisional while the observation is younger than `window` frames: every rebuild (below) adds
  the open observations' hybrid factors again, one per update, and the MPE decides them anew with
  every view since. A mode is final once it leaves the window at a rebuild, unless the estimate
  puts its observation beyond the Mahalanobis gate (`reopen_gate`, squared): then it is re-opened
  for another window (consensus-informed re-initialisation, Lu et al.; the discrete part's
  counterpart of fixed-lag smoothing). `window` 0 is the old behaviour: a frame's modes decided
  with that frame's evidence and never revisited.
- relinearisation: HybridSmoother linearises each factor once, and its own `relinearize()`
  eliminates the whole graph without pruning; instead, every `relinearize_every` frames the
  smoother is rebuilt at the current estimate: every camera factor and every final mode's
  component as Gaussians, then the open modes' hybrid factors.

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
from workbench.backend.maxmix import MaxMixture, component_distances, component_factor, select_many
from workbench.backend.params import HybridParams, NoiseParams
from workbench.core.geometry import inv, medoid_index
from workbench.core.records import Frame, PoseHypotheses, SwitchEvent

log = logging.getLogger("workbench.backend")

M = gtsam.symbol_shorthand.M  # discrete modes, one per observation
MAX_REOPEN = 20  # committed modes a rebuild re-opens at most (each one more hybrid update)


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
        self._camera_factors: list[gtsam.NonlinearFactor] = []  # every prior and odometry factor, for the rebuilds
        self._reopened: dict[int, int] = {}  # mode key -> the camera index it was re-opened at (open for `window` frames)
        self.reopened = 0  # modes re-opened by the gate over the run

    def _new_smoother(self) -> gtsam.HybridSmoother:
        return gtsam.HybridSmoother(self.params.fix_threshold)

    def _update(self, graph: gtsam.HybridNonlinearFactorGraph, values: gtsam.Values) -> None:
        self._smoother.update(graph, values, self.params.leaves)

    def _solve(self) -> None:
        hv = self._smoother.optimize()
        self._values = self._smoother.linearizationPoint().retract(hv.continuous())
        self._mpe = dict(self._committed)
        self._mpe.update({int(k): int(v) for k, v in self._smoother.fixedValues().items()})  # fixed by the marginal threshold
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
        """Rebuild at the current estimate: the camera factors and the final modes' components as
        Gaussians, then each open mode's hybrid factor (the window's, and those the gate re-opens),
        one per update, pruned as any update is; the MPE then revisits the open modes together."""
        n = len(self.frame_indices) + 1 if self._values.exists(X(len(self.frame_indices))) else len(self.frame_indices)
        open_recs, final_recs = self._open_now(n - 1)
        graph = gtsam.HybridNonlinearFactorGraph()
        for f in self._camera_factors:
            graph.add(f)
        for r in final_recs:
            graph.add(component_factor(X(r.camera), self.landmark_keys[r.object], r.mixture, self._mpe[r.mode_key]))
        # Old cameras first, the landmarks and the newest camera last: the next updates touch only
        # those, so they re-eliminate the end of the Bayes net, not the chain behind it.
        order = gtsam.Ordering()
        for k in range(n - 1):
            order.push_back(X(k))
        fixed = {r.object for r in final_recs}  # a landmark whose every mode is open joins with its first open factor
        for name, key in self.landmark_keys.items():
            if name in fixed:
                order.push_back(key)
        order.push_back(X(n - 1))
        estimate = self._values
        base = gtsam.Values()
        for k in [X(c) for c in range(n)] + [self.landmark_keys[o] for o in fixed]:
            base.insert(k, estimate.atPose3(k))
        self._smoother = self._new_smoother()
        self._smoother.update(graph, base, self.params.leaves, order)
        self._committed = {r.mode_key: self._mpe[r.mode_key] for r in final_recs}
        for r in open_recs:  # each linearised at the estimate the rebuild started from
            g = gtsam.HybridNonlinearFactorGraph()
            key = self.landmark_keys[r.object]
            g.add(hybrid_factor(X(r.camera), key, r.mode_key, r.mixture))
            values = gtsam.Values()
            values.insert(X(r.camera), estimate.atPose3(X(r.camera)))
            values.insert(key, estimate.atPose3(key))
            self._update(g, values)
        self._solve()
        self._frames_since_relin = 0

    def _open_now(self, now: int) -> tuple[list[ObservationRecord], list[ObservationRecord]]:
        """The observations whose mode a rebuild at camera `now` leaves open (younger than `window`
        frames, or re-opened within it), in camera order, and the rest (final)."""
        w = self.params.window
        self._gate(now)
        open_recs, final_recs = [], []
        for r in self.records:
            if r.mode_key not in self._mpe:
                continue
            # open: younger than the window, or re-opened at this rebuild or within the window since
            is_open = r.camera > now - w or self._reopened_recently(r, now)
            (open_recs if is_open else final_recs).append(r)
        return open_recs, final_recs

    def _reopened_recently(self, r: ObservationRecord, now: int) -> bool:
        """Whether the gate re-opened `r`'s mode at this rebuild or within the window before camera `now`."""
        at = self._reopened.get(r.mode_key)
        return at is not None and at > now - max(self.params.window, 1)

    def _gate(self, now: int) -> None:
        """Re-open the final modes that the current estimate puts beyond the gate (the objects seen
        since the last rebuild only: their estimates are what moved)."""
        gate, w = self.params.reopen_gate, self.params.window
        if gate <= 0:
            return
        seen = {r.object for r in self.records[-200:] if r.camera > now - max(1, self.params.relinearize_every)}
        recs = [
            r for r in self.records if r.object in seen and r.mode_key in self._mpe and r.camera <= now - w and not self._reopened_recently(r, now)
        ]
        if not recs:
            return
        cams = {c: self._values.atPose3(X(c)).matrix() for c in {r.camera for r in recs}}
        lms = {o: self._values.atPose3(self.landmark_keys[o]).matrix() for o in seen}
        rel = inv(np.stack([cams[r.camera] for r in recs])) @ np.stack([lms[r.object] for r in recs])
        mixtures, modes = [r.mixture for r in recs], [self._mpe[r.mode_key] for r in recs]
        d2 = component_distances(mixtures, rel, modes)
        ahead = select_many(mixtures, rel)
        # re-opened: beyond the gate, with another mode ahead at the estimate (an observation all of
        # whose modes are far is an outlier, not a wrong choice); the farthest first, a bounded few
        cand = [k for k in np.argsort(-d2) if d2[k] > gate and ahead[k] != modes[k]][:MAX_REOPEN]
        for k in cand:
            self._reopened[recs[k].mode_key] = now
        self.reopened += len(cand)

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
        self._camera_factors.append(factor)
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
        late = any(r.frame != frame.index for r in new_records)
        self.records.extend(new_records)
        if late:  # held-back views of an earlier frame: keep the records in frame order
            self.records.sort(key=lambda r: r.camera)
        self._frames_since_relin += 1
        if self._frames_since_relin >= self.params.relinearize_every:
            self._relinearize()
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

    def finish(self) -> list[SwitchEvent]:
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
        return self.final_recheck()

    def estimate(self) -> gtsam.Values:
        return self._values
