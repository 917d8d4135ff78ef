"""What the iSAM2 and the hybrid back end share: a Pose3 per camera frame (X) and per object
landmark (L), the camera's prior / odometry factor, the per-frame book-keeping behind `step()`,
switch re-checks and the final report. Each subclass adds a frame to its own solver
(`_update_frame`), says which component an observation uses (`active`) and gives its estimate."""

from __future__ import annotations

import time
from collections.abc import Iterator

import gtsam
import numpy as np

from workbench.backend.archive import ObservationArchive
from workbench.backend.base import FinalChoice, ObservationRecord, Strategy
from workbench.backend.params import NoiseParams
from workbench.core.geometry import inv, rotation_angle_deg
from workbench.core.records import BackendStep, Frame, FrameErrors, PoseHypotheses, SwitchEvent

X = gtsam.symbol_shorthand.X  # cameras
L = gtsam.symbol_shorthand.L  # object landmarks


def merge_switches(events: list[SwitchEvent]) -> list[SwitchEvent]:
    """Several final iterations' switches as one per observation: from its first old component to
    its last new one (none where it came back), in the order the observations first switched."""
    first: dict[tuple[int, str], SwitchEvent] = {}
    last: dict[tuple[int, str], SwitchEvent] = {}
    for e in events:
        first.setdefault((e.observed_at, e.object), e)
        last[(e.observed_at, e.object)] = e
    out = []
    for key, e in first.items():
        new = last[key].new
        if new != e.old:
            out.append(SwitchEvent(e.frame, e.object, e.observed_at, e.old, new, e.final))
    return out


class SlamBase:
    """The `Backend` book-keeping over a subclass's solver."""

    def __init__(self, strategy: Strategy, odometry_sigmas: np.ndarray, noise: NoiseParams, switch_window: int, online_history: bool = True):
        self.strategy = strategy
        self.noise = noise
        self.switch_window = switch_window
        self.online_history = online_history  # False: keep the latest online estimate only (bounded memory)
        self.odometry_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(odometry_sigmas, dtype=np.float64))
        self.prior_noise = gtsam.noiseModel.Isotropic.Sigma(6, noise.prior_sigma)
        self.frame_indices: list[int] = []  # dataset frame index of camera key X(i)
        self.timestamps: list[float] = []
        self.online_cameras: list[np.ndarray] = []  # per-frame (online) estimates
        self.online_landmarks: list[dict[str, np.ndarray]] = []
        self.landmark_keys: dict[str, int] = {}
        self.records: list[ObservationRecord] = []  # the live observations (one per object factor added)
        self.archive = ObservationArchive()  # retired observations (fixed-lag), see _retire
        self.switch_events: list[SwitchEvent] = []  # since the last step()
        self._by_object: dict[str, list[ObservationRecord]] = {}
        self._last_odometry: np.ndarray | None = None
        self._last_camera: np.ndarray | None = None
        self.seconds: list[float] = []
        self.faults: list[str] = []  # numerical problems met and recovered from (for the summary)
        self._last_view: dict[str, np.ndarray] = {}  # object -> odometry pose of its last observation (view_change_deg)
        self.repeated_views = 0  # observations left out as a view already seen (view_change_deg)

    @property
    def name(self) -> str:
        return self.strategy.name

    # --- what a subclass provides

    def _update_frame(self, frame: Frame, hypotheses: list[PoseHypotheses], first_pose: np.ndarray | None) -> None:
        raise NotImplementedError

    def active(self, rec: ObservationRecord, T_wc: np.ndarray, T_wo: np.ndarray) -> int | None:
        """The component an observation uses at these estimates."""
        raise NotImplementedError

    def _active_now(self, rec: ObservationRecord, T_wo: np.ndarray) -> int | None:
        """The component it uses at the current estimate (switch re-checks)."""
        raise NotImplementedError

    def estimate(self) -> gtsam.Values:
        raise NotImplementedError

    def finish(self) -> list[SwitchEvent]:
        """The final estimate; the switches its final re-check made (`final_recheck`)."""
        raise NotImplementedError

    def _retire(self) -> None:
        """After each step: move observations nothing will re-check out of the live records."""

    # --- shared

    def step(self, frame: Frame, hypotheses: list[PoseHypotheses], first_pose: np.ndarray | None = None) -> BackendStep:
        """Add one frame (its camera, odometry and object observations), update, and say what
        came of it (errors are the caller's: they need the ground truth)."""
        self.switch_events = []
        self._update_frame(frame, self._new_views(frame, hypotheses), first_pose)
        recs = self.records_of_frame(frame.index)
        self._retire()
        return BackendStep(
            camera=self.online_cameras[-1],
            landmarks=self.online_landmarks[-1],
            active={r.object: r.active_online for r in recs},
            null_index={r.object: r.mixture.null_index for r in recs},
            has_branches=self.strategy.switches,
            switches=self.switch_events,
            errors=FrameErrors(),
            seconds=self.seconds[-1],
        )

    def _new_views(self, frame: Frame, hypotheses: list[PoseHypotheses]) -> list[PoseHypotheses]:
        """The observations whose view differs enough from the object's last one (NoiseParams.view_change_deg)."""
        limit = self.noise.view_change_deg
        T = frame.odometry_pose
        if limit <= 0 or T is None:
            return hypotheses
        out = []
        for h in hypotheses:
            last = self._last_view.get(h.object)
            if last is not None:
                distance = max(float(np.linalg.norm(h.poses[:, :3, 3].mean(axis=0))), 1e-3)
                moved = np.degrees(np.linalg.norm(T[:3, 3] - last[:3, 3]) / distance)  # the angle the move subtends at the object
                if rotation_angle_deg(last[:3, :3], T[:3, :3]) < limit and moved < limit:
                    self.repeated_views += 1
                    continue
            self._last_view[h.object] = T
            out.append(h)
        return out

    def _camera_factor(self, frame: Frame, first_pose: np.ndarray | None) -> tuple[gtsam.NonlinearFactor, np.ndarray]:
        """This frame's camera factor (a prior on the first, else odometry) and its predicted pose."""
        i = len(self.frame_indices)
        if i == 0:
            T_wc = np.eye(4) if first_pose is None else np.asarray(first_pose)
            return gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T_wc), self.prior_noise), T_wc
        rel = self._odometry_between(frame)
        noise = self.odometry_noise
        if frame.odometry_covariance is not None:  # measured per frame (RGB-D odometry)
            noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(frame.odometry_covariance, dtype=np.float64))
        return gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(rel), noise), self._last_camera @ rel

    def _odometry_between(self, frame: Frame) -> np.ndarray:
        if frame.odometry_pose is None or self._last_odometry is None:
            # No odometry: a weak "camera stays put" factor would be wrong for a moving camera;
            # callers must give odometry (process checks this up front).
            raise ValueError(f"{frame.source}: no odometry pose for this frame")
        return np.linalg.inv(self._last_odometry) @ frame.odometry_pose

    def _frame_done(self, frame: Frame, camera: np.ndarray, landmarks: dict[str, np.ndarray], t0: float) -> None:
        """Book-keeping after a frame's update: its online estimates and time."""
        self._last_camera = camera
        self._last_odometry = frame.odometry_pose
        self.frame_indices.append(frame.index)
        self.timestamps.append(frame.stamp)
        if self.online_history:
            self.online_cameras.append(camera)
            self.online_landmarks.append(landmarks)
        else:
            self.online_cameras[-1:] = [camera]
            self.online_landmarks[-1:] = [landmarks]
        self.seconds.append(time.perf_counter() - t0)

    def recheck(self, recs: list[ObservationRecord], lms: dict[str, np.ndarray], frame_index: int, final: bool = False) -> list[SwitchEvent]:
        """The one re-check, every frame's and the final one: each observation's component at the
        estimate (`lms`: the objects' poses; the cameras the subclass's own); a changed one is a
        switch, returned. A back end that installs components queues each finding (`_rechecked`:
        the newest finding for an observation is the one installed)."""
        if not recs:
            return []
        events = []
        for rec, now in zip(recs, self._active_many(recs, np.stack([lms[r.object] for r in recs]))):
            if now != rec.active_now:
                events.append(SwitchEvent(frame_index, rec.object, rec.frame, rec.active_now, now, final))
                rec.active_now = now
            self._rechecked(rec, now)
        return events

    def _recheck(self, frame_index: int, objects: set[str], lms: dict[str, np.ndarray]) -> None:
        """After a frame: the recent observations of the objects seen now (switch_window of each) re-checked."""
        recs = [r for obj in objects for r in self._by_object.get(obj, [])[-self.switch_window :]]
        self.switch_events += self.recheck(recs, lms, frame_index)

    def final_recheck(self, recs: list[ObservationRecord] | None = None) -> list[SwitchEvent]:
        """At the final estimate: every live observation (or `recs`) re-checked; its switches, marked final."""
        if not self.strategy.switches or not self.frame_indices:
            return []
        recs = self.records if recs is None else recs
        return self.recheck(recs, self.landmarks(), self.frame_indices[-1], final=True)

    def _active_many(self, recs: list[ObservationRecord], T_wo: np.ndarray) -> list[int | None]:
        """`_active_now` of several observations, (R, 4, 4) their objects' poses (a subclass may batch it)."""
        return [self._active_now(r, T) for r, T in zip(recs, T_wo)]

    def _rechecked(self, rec: ObservationRecord, now: int | None) -> None:
        """A re-check found `now` ahead for `rec` (a subclass that installs components acts on it)."""

    def records_of_frame(self, frame_index: int) -> list[ObservationRecord]:
        """This frame's observations (records are in frame order: walk back from the end)."""
        out = []
        for r in reversed(self.records):
            if r.frame != frame_index:
                break
            out.append(r)
        return out[::-1]

    def observations(self) -> Iterator[ObservationRecord]:
        """Every observation, archived ones (rebuilt one at a time) first, then the live records."""
        for frame, camera, obj, mix, chosen, online in self.archive:
            yield ObservationRecord(frame, camera, obj, mix, chosen, online, online)
        yield from self.records

    def final_choices(self) -> Iterator[FinalChoice]:
        """Every observation's components at the final estimate, in the order of observations()."""
        cams, lms = self.cameras(), self.landmarks()
        for rec in self.observations():
            T_wc, T_wo = cams[rec.camera], lms[rec.object]
            maha = rec.mixture.mahalanobis(gtsam.Pose3(inv(T_wc) @ T_wo))
            yield FinalChoice(
                rec.frame,
                rec.object,
                rec.mixture.n_hypotheses,
                rec.mixture.null_index,
                rec.active_online,
                self.active(rec, T_wc, T_wo),
                tuple(maha.tolist()),
            )

    def final_active(self) -> list[int | None]:
        """Active component of every observation at the final estimate (same order as observations())."""
        cams, lms = self.cameras(), self.landmarks()
        return [self.active(r, cams[r.camera], lms[r.object]) for r in self.observations()]

    def cameras(self) -> np.ndarray:
        est = self.estimate()
        return np.stack([est.atPose3(X(i)).matrix() for i in range(len(self.frame_indices))])

    def landmarks(self) -> dict[str, np.ndarray]:
        est = self.estimate()
        return {n: est.atPose3(k).matrix() for n, k in self.landmark_keys.items()}
