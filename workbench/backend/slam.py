"""Incremental object SLAM on iSAM2 (or gtsam's fixed-lag smoother): `Isam2Slam`.

Each frame adds its camera (initialised by odometry), an odometry between-factor, and one factor
per object observation chosen by a `Strategy` (`workbench.backend.strategies`); then one solver
update, so per-frame (online) estimates exist beside the final smoothed one. The solver says what
it can do (`can_rebuild`, `marginalises`); the back end asks it rather than its type.

Max-mixture in swap mode (`MaxMixtureParams.factor`; "auto" uses it on the fixed-lag smoother): each observation's factor is its
active component as a C++ between-factor (`maxmix.component_factor`). After each update the
observations of the objects just seen (their last `switch_window` views) are re-checked at the
estimate; one whose best component changed has its factor replaced in the next update
(removeFactorIndices). At the end every observation is re-checked before each final iteration. The
Python factor that re-selects at every linearisation (`custom`) is linearised again for every
observation of a landmark whenever the landmark is relinearised; this costs a re-check of a
bounded window instead.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Protocol

import gtsam
import numpy as np

from workbench.backend.base import ObservationRecord, Strategy
from workbench.backend.common import L, SlamBase, X, merge_switches
from workbench.backend.maxmix import component_factor, select_many
from workbench.backend.params import Isam2Params, NoiseParams
from workbench.core.geometry import inv
from workbench.core.records import Frame, PoseHypotheses, SwitchEvent

log = logging.getLogger("workbench.backend")

__all__ = ["FixedLagSolver", "Isam2Slam", "Isam2Solver", "L", "Solver", "X", "make_solver"]


def isam2_params(p: Isam2Params, qr: bool = False) -> gtsam.ISAM2Params:
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(p.relinearize_threshold)
    ip.relinearizeSkip = p.relinearize_skip
    if qr:
        ip.setFactorization("QR")
    return ip


class Solver(Protocol):
    """The smoother under `Isam2Slam`; its two flags say what it can do."""

    can_rebuild: bool  # rebuild() from every factor so far works (nothing was marginalised)
    marginalises: bool  # old cameras leave the system (their last estimate stays readable by pose())

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamp: float, landmarks: list[int], remove: list[int]) -> list[int]:
        """Add `graph` (removing the factors at `remove`); the new factors' indices, in graph order."""
        ...

    def pose(self, key: int) -> np.ndarray: ...

    def iterate(self) -> None: ...

    def estimate(self) -> gtsam.Values: ...

    def rebuild(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> list[int]: ...

    def is_marginalised(self, key: int) -> bool: ...


class Isam2Solver:
    """Full smoothing: every camera and landmark stays in the system (the paper's back end)."""

    can_rebuild = True
    marginalises = False

    def __init__(self, params: Isam2Params):
        self.params = params
        self.isam = gtsam.ISAM2(isam2_params(params))

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamp: float, landmarks: list[int], remove: list[int]) -> list[int]:
        return list(self.isam.update(graph, values, remove).getNewFactorsIndices())

    def pose(self, key: int) -> np.ndarray:
        return self.isam.calculateEstimatePose3(key).matrix()

    def iterate(self) -> None:
        self.isam.update()

    def estimate(self) -> gtsam.Values:
        return self.isam.calculateEstimate()

    def rebuild(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> list[int]:
        self.isam = gtsam.ISAM2(isam2_params(self.params))
        return list(self.isam.update(graph, values).getNewFactorsIndices())  # raises if even this fails: then the input itself is broken

    def is_marginalised(self, key: int) -> bool:
        return False


class FixedLagSolver:
    """gtsam.IncrementalFixedLagSmoother over the last `lag` seconds: cameras older than that are
    marginalised (their last estimate is kept for the trajectory); every landmark is re-stamped at
    each update so it stays in the window and later observations can still use it (objects are
    few: the window holds lag x rate cameras plus the landmarks, whatever the sequence's length)."""

    can_rebuild = False  # marginal factors cannot be rebuilt from
    marginalises = True

    def __init__(self, params: Isam2Params):
        self.params = params
        # Cholesky met "Indeterminant linear system" on long chains inside the fixed-lag
        # smoother (marginal factors); QR does not (STACK-NOTES, gtsam 4.3.0)
        self.smoother = gtsam.IncrementalFixedLagSmoother(params.lag, isam2_params(params, qr=True))
        self.gone: dict[int, np.ndarray] = {}  # marginalised key -> its estimate when it left the window
        self._stamps: deque[tuple[float, int]] = deque()  # (stamp, key) of the keys that will leave, oldest first

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamp: float, landmarks: list[int], remove: list[int]) -> list[int]:
        # keys this update will marginalise: keep their estimate first (it is gone afterwards)
        while self._stamps and self._stamps[0][0] < stamp - self.params.lag:
            _, k = self._stamps.popleft()
            self.gone[k] = self.smoother.calculateEstimatePose3(k).matrix()
        fresh = [k for k in values.keys() if k not in landmarks]
        stamps = {k: stamp for k in values.keys()} | {k: stamp for k in landmarks}
        self.smoother.update(graph, values, stamps, remove)
        self._stamps.extend((stamp, k) for k in fresh)
        return list(self.smoother.getISAM2Result().getNewFactorsIndices())

    def pose(self, key: int) -> np.ndarray:
        g = self.gone.get(key)
        return g if g is not None else self.smoother.calculateEstimatePose3(key).matrix()

    def iterate(self) -> None:
        self.smoother.update()

    def estimate(self) -> gtsam.Values:
        v = self.smoother.calculateEstimate()
        for k, T in self.gone.items():
            v.insert(k, gtsam.Pose3(T))
        return v

    def rebuild(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> list[int]:
        raise RuntimeError("the fixed-lag smoother cannot be rebuilt from marginalised factors")

    def is_marginalised(self, key: int) -> bool:
        return key in self.gone


def make_solver(params: Isam2Params) -> Solver:
    """The smoother `params` name; "auto" (a run chooses by its length, Isam2Params.for_length) is full iSAM2 here."""
    if params.smoother == "fixed-lag":
        return FixedLagSolver(params)
    if params.smoother not in ("isam2", "auto"):
        raise ValueError(f"unknown smoother {params.smoother!r}; known: auto, isam2, fixed-lag")
    return Isam2Solver(params)


def _constrains_landmark(factor, key_camera: int, T_wc: np.ndarray, key_object: int, T_wo: np.ndarray) -> bool:
    """Does the factor alone fix the landmark in all 6 directions (full-rank Jacobian block)?"""
    v = gtsam.Values()
    v.insert(key_camera, gtsam.Pose3(T_wc))
    v.insert(key_object, gtsam.Pose3(T_wo))
    try:
        A, _ = factor.linearize(v).jacobian()
    except RuntimeError:
        return False
    keys = list(factor.keys())
    j = keys.index(key_object)
    block = A[:, 6 * j : 6 * j + 6]
    return bool(np.all(np.isfinite(block))) and np.linalg.matrix_rank(block, tol=1e-9) == 6


class Isam2Slam(SlamBase):
    """A strategy's factors on an iSAM2 or fixed-lag solver (`Isam2Params.smoother`)."""

    def __init__(self, strategy: Strategy, odometry_sigmas: np.ndarray, noise: NoiseParams | None = None, params: Isam2Params | None = None):
        self.params = p = params or Isam2Params()
        self.solver: Solver = make_solver(p)
        # a marginalising solver keeps the latest online estimate only (bounded memory)
        super().__init__(strategy, odometry_sigmas, noise or NoiseParams(), p.switch_window, online_history=not self.solver.marginalises)
        self._leaving: list[ObservationRecord] = []  # out of the switch window, camera still in the lag
        self._estimate: gtsam.Values | None = None
        self._all: dict[int, gtsam.NonlinearFactor] = {}  # every factor in the solver by its index, to rebuild after a fault
        self._swaps: dict[
            int, tuple[ObservationRecord, int]
        ] = {}  # id(observation) -> (it, component) to install with the next update: the newest finding
        self._placed: list[tuple[ObservationRecord, int]] = []  # swap factors in the graph being built and their positions there
        self._undo: list[tuple[ObservationRecord, int | None, int | None]] = []  # swaps in that graph: undone if it fails
        self._installs = False  # the strategy leaves the factor to the back end (Observation.factor None: max-mixture's swap)

    def _update_frame(self, frame: Frame, hypotheses: list[PoseHypotheses], first_pose: np.ndarray | None) -> None:
        t0 = time.perf_counter()
        i = len(self.frame_indices)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        xi = X(i)
        factor, T_wc = self._camera_factor(frame, first_pose)
        graph.add(factor)
        values.insert(xi, gtsam.Pose3(T_wc))
        if i % self.params.keyframe_every:
            hypotheses = []  # not a keyframe: odometry only
        new_records, new_landmarks = self._add_observations(frame, i, T_wc, hypotheses, graph, values)
        remove = self._install_swaps(graph)
        stamp = frame.stamp
        try:
            indices = self.solver.update(graph, values, stamp, list(self.landmark_keys.values()), remove)
        except RuntimeError as exc:  # e.g. gtsam's IndeterminantLinearSystemException
            self._recover(frame, graph, values, new_landmarks, exc, stamp)
            new_records = []
        else:
            self._note_factors(graph, indices, remove)
        self.records.extend(new_records)
        n_obs = len(new_records)
        cam = self.solver.pose(xi)
        self._frame_done(frame, cam, {n: self.solver.pose(k) for n, k in self.landmark_keys.items()}, t0)
        self._estimate = None
        lms = self.online_landmarks[-1]
        new = self.records[len(self.records) - n_obs :]
        if self.strategy.switches:
            t1 = time.perf_counter()
            self._recheck(frame.index, {r.object for r in new}, lms)
            if self._installs:  # the re-check decides the next swaps: part of the method's time
                self.seconds[-1] += time.perf_counter() - t1
        for rec in new:
            rec.active_online = rec.active_now = self.active(rec, cam, lms[rec.object])
            self._by_object.setdefault(rec.object, []).append(rec)

    def _add_observations(
        self, frame: Frame, i: int, T_wc: np.ndarray, hypotheses: list[PoseHypotheses], graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
    ) -> tuple[list[ObservationRecord], list[str]]:
        """Each observation's factor into `graph` (a new landmark's start into `values`): its
        records (a swap's factor_index is set once the update numbers its factor) and the landmarks it starts."""
        xi = X(i)
        new_landmarks: list[str] = []
        new_records: list[ObservationRecord] = []
        for hyps in hypotheses:
            key = self.landmark_keys.get(hyps.object)
            is_new = key is None
            if is_new:
                init = self.strategy.initial_relative_pose(hyps, frame)
                if init is None:
                    continue
                key = L(len(self.landmark_keys))
            obs = self.strategy.observation(xi, key, hyps, frame)
            if obs is None:
                continue
            T_wo = T_wc @ init if is_new else self.online_landmarks[-1][hyps.object]
            factor, component = obs.factor, None
            if factor is None:  # swap: the component ahead at the predicted camera and the landmark's estimate
                self._installs = True
                component = obs.mixture.select(gtsam.Pose3(inv(T_wc) @ T_wo))
                factor = component_factor(xi, key, obs.mixture, component)
            if is_new:
                if not _constrains_landmark(factor, xi, T_wc, key, T_wo):
                    # A first view that fixes the landmark in fewer than 6 directions would make
                    # the system indeterminate: wait for a better first observation.
                    self.faults.append(f"frame {frame.index}: {hyps.object}: first observation does not constrain the landmark; delayed")
                    log.warning("%s: %s", self.name, self.faults[-1])
                    continue
                self.landmark_keys[hyps.object] = key
                values.insert(key, gtsam.Pose3(T_wo))
                new_landmarks.append(hyps.object)
            rec = ObservationRecord(frame.index, i, hyps.object, obs.mixture, obs.chosen, component=component)
            if component is not None:
                self._placed.append((rec, int(graph.size())))
            new_records.append(rec)
            graph.add(factor)
        return new_records, new_landmarks

    def _rechecked(self, rec: ObservationRecord, now: int | None) -> None:
        """A re-check's finding for a swapped observation: queued, replacing an earlier finding not yet
        installed (a re-check that finds the installed component again cancels it)."""
        if rec.component is None or now is None or self.solver.is_marginalised(X(rec.camera)):
            return
        if now == rec.component:
            self._swaps.pop(id(rec), None)
        else:
            self._swaps[id(rec)] = (rec, now)

    def _install_swaps(self, graph: gtsam.NonlinearFactorGraph) -> list[int]:
        """The queued swaps' new factors into `graph`; the indices of the factors they replace."""
        remove = []
        for rec, j in self._swaps.values():
            if rec.factor_index is None or self.solver.is_marginalised(X(rec.camera)):  # its camera has left
                continue
            remove.append(rec.factor_index)
            self._undo.append((rec, rec.component, rec.factor_index))
            rec.component, rec.factor_index = j, None
            self._placed.append((rec, int(graph.size())))
            graph.add(component_factor(X(rec.camera), self.landmark_keys[rec.object], rec.mixture, j))
        self._swaps = {}
        return remove

    def _note_factors(self, graph: gtsam.NonlinearFactorGraph, indices: list[int], remove: list[int]) -> None:
        """After an update: the solver's index of each factor just placed, and the factors kept for a rebuild."""
        for rec, pos in self._placed:
            rec.factor_index = indices[pos]
        self._placed, self._undo = [], []
        if self.solver.can_rebuild:  # else keep nothing: it could not be used (bounded memory)
            for k in remove:
                del self._all[k]
            for pos, k in enumerate(indices):
                self._all[k] = graph.at(pos)

    def _active_now(self, rec: ObservationRecord, T_wo: np.ndarray) -> int | None:
        return self.active(rec, self.solver.pose(X(rec.camera)), T_wo)

    def _active_many(self, recs: list[ObservationRecord], T_wo: np.ndarray) -> list[int | None]:
        """Batched: one select_many over every observation re-checked."""
        if not self.strategy.switches:
            return [r.chosen for r in recs]
        poses = {c: self.solver.pose(X(c)) for c in {r.camera for r in recs}}  # the objects seen now share most of their recent cameras
        return select_many([r.mixture for r in recs], inv(np.stack([poses[r.camera] for r in recs])) @ T_wo).tolist()

    def _retire(self) -> None:
        """Marginalising solvers: move the observations nothing will re-check any more (camera
        marginalised, older than the object's switch window) from the live records to the archive."""
        if not self.solver.marginalises:
            return
        for obj, recs in self._by_object.items():
            if len(recs) > self.switch_window:
                self._leaving.extend(recs[: -self.switch_window])
                del recs[: -self.switch_window]
        done = [r for r in self._leaving if self.solver.is_marginalised(X(r.camera))]
        if not done:
            return
        for r in done:
            self.archive.add(r.frame, r.camera, r.object, r.mixture, r.chosen, r.active_online)
        ids = {id(r) for r in done}
        self._leaving = [r for r in self._leaving if id(r) not in ids]
        self.records = [r for r in self.records if id(r) not in ids]

    def active(self, rec: ObservationRecord, T_wc: np.ndarray, T_wo: np.ndarray) -> int | None:
        """The component in use for an observation at these estimates."""
        if not self.strategy.switches:
            return rec.chosen
        return rec.mixture.select(gtsam.Pose3(inv(T_wc) @ T_wo))

    def _recover(self, frame, graph, values, new_landmarks, exc, stamp) -> None:
        """The update threw: rebuild iSAM2 from every earlier factor plus this frame's camera and
        odometry only (its object observations and queued swaps are dropped; new landmarks wait for a
        later view, a swap is found again by the next re-check)."""
        msg = f"frame {frame.index}: iSAM2 update failed ({type(exc).__name__}: {str(exc).strip().splitlines()[0][:120]}); rebuilt without this frame's object observations"
        self.faults.append(msg)
        log.warning("%s: %s", self.name, msg)
        for rec, component, index in self._undo:  # a swap that did not happen: the old factor stands
            rec.component, rec.factor_index = component, index
        self._placed, self._undo = [], []
        for name in new_landmarks:
            del self.landmark_keys[name]
        i = len(self.frame_indices)
        keep = gtsam.NonlinearFactorGraph()
        keep.add(graph.at(0))  # this frame's prior or odometry factor; object factors follow it
        if not self.solver.can_rebuild:  # no history to rebuild from: add the camera alone
            only = gtsam.Values()
            only.insert(X(i), values.atPose3(X(i)))
            self.solver.update(keep, only, stamp, list(self.landmark_keys.values()), [])
            return
        init = gtsam.Values()
        for k, T in enumerate(self.online_cameras):
            init.insert(X(k), gtsam.Pose3(T))
        init.insert(X(i), values.atPose3(X(i)))
        last = self.online_landmarks[-1] if self.online_landmarks else {}
        for name, key in self.landmark_keys.items():
            init.insert(key, gtsam.Pose3(last[name]))
        full = gtsam.NonlinearFactorGraph()
        for f in [*self._all.values(), keep.at(0)]:
            full.add(f)
        indices = self.solver.rebuild(full, init)
        renumber = dict(zip(self._all, indices))
        self._all = {k: full.at(pos) for pos, k in enumerate(indices)}
        for rec in self.records:
            if rec.factor_index is not None:
                rec.factor_index = renumber[rec.factor_index]

    def finish(self) -> list[SwitchEvent]:
        """The final estimate: `final_iterations` more iterations (with swaps: each after a re-check
        of every live observation at the estimate, its swaps installed); then the final re-check,
        whose switches are returned (and marked final)."""
        events: list[SwitchEvent] = []
        for _ in range(self.params.final_iterations):
            if self._installs:
                events += self._final_swaps()
            else:
                self.solver.iterate()
        self._estimate = self.solver.estimate()
        events += self.final_recheck([r for r in self.records if not self.solver.is_marginalised(X(r.camera))])
        self._swaps = {}  # found at the final estimate: nothing comes after it to install them
        return merge_switches(events)

    def _final_swaps(self) -> list[SwitchEvent]:
        """One final iteration with swaps: every live swapped observation re-checked at the estimate,
        its swap installed; the switches."""
        self._estimate = None
        events = self.final_recheck([r for r in self.records if r.component is not None and not self.solver.is_marginalised(X(r.camera))])
        graph = gtsam.NonlinearFactorGraph()
        remove = self._install_swaps(graph)
        if not remove:
            self.solver.iterate()
            return events
        stamp = self.timestamps[-1] if self.timestamps else 0.0
        self._note_factors(graph, self.solver.update(graph, gtsam.Values(), stamp, list(self.landmark_keys.values()), remove), remove)
        self._estimate = None
        return events

    def estimate(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self.solver.estimate()
        return self._estimate
