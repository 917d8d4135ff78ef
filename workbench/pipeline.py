"""One run: dataset -> front end -> back ends (side by side) -> metrics, run folder, recording.

The run folder OUT/NAME/ holds recording.rrd, summary.json, trajectories/*.tum and plots/*.png.
`process` (the CLI), the tests and the benchmarks all call `run()`.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from workbench import plots
from workbench.backend.maxmix import NullHypothesis
from workbench.backend.slam import ObjectSlam, SlamParams
from workbench.backend.strategies import BACKENDS, make_backend
from workbench.datasets.base import Dataset
from workbench.datasets.tum import write_tum
from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig
from workbench.metrics import landmark_errors, landmark_summary, per_frame_camera_errors, running_average, trajectory_metrics
from workbench.records import Frame, SkippedFrame

log = logging.getLogger("workbench")

SUMMARY_KEYS = (
    "ape_translation_rmse_m",
    "ape_rotation_mean_deg",
    "rpe_translation_rmse_m",
    "landmark_translation_mean_m",
    "landmark_chordal_mean",
    "seconds_per_frame",
)


@dataclass
class RunConfig:
    out: Path = Path("recordings")
    name: str = "run"
    backends: tuple[str, ...] = BACKENDS
    seed: int = 0
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    slam: SlamParams = field(default_factory=SlamParams)
    null_hypothesis: NullHypothesis | None = None
    record: bool = True
    extra_sinks: tuple = ()
    plots: bool = True
    progress: bool = True


@dataclass
class RunResult:
    folder: Path
    summary: dict
    backends: dict[str, ObjectSlam]
    frames: list[int]
    skipped: list[SkippedFrame]
    interrupted: bool = False


class _Interrupt:
    """SIGINT sets a flag: the current frame finishes, then everything is written."""

    def __init__(self) -> None:
        self.stop = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not in the main thread
            self._old = None
        return self

    def _handle(self, *_):
        if self.stop:  # second Ctrl-C: give up at once
            raise KeyboardInterrupt
        self.stop = True
        tqdm.write("interrupted: finishing this frame and writing the results (Ctrl-C again to abort)")

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def run(dataset: Dataset, config: RunConfig) -> RunResult:
    folder = Path(config.out) / config.name
    folder.mkdir(parents=True, exist_ok=True)
    frontend = SimulatedFrontend(dataset.models, config.simulator)
    backends_wanted = list(config.backends) if dataset.has_odometry else []
    if config.backends and not dataset.has_odometry:
        log.warning("no odometry for %s: the back ends need --odometry FILE; recording the frames only", dataset.name)
    backends = {
        b: make_backend(b, dataset.models, dataset.odometry_noise.sigmas(), config.slam, config.seed, config.null_hypothesis)
        for b in backends_wanted
    }
    rec = None
    if config.record:
        from workbench import record

        rec = record.open_recording(folder / "recording.rrd", list(backends), config.extra_sinks)
        record.log_models(rec, dataset.models)
    first_pose = None
    gt_poses: list[np.ndarray | None] = []
    frames_done: list[int] = []
    stamps: list[float] = []
    skipped: list[SkippedFrame] = []
    interrupted = False
    t_start = time.perf_counter()
    bar = tqdm(total=len(dataset), desc=dataset.name, unit="frame", disable=not config.progress, dynamic_ncols=True)
    with _Interrupt() as intr:
        for item in dataset:
            bar.update(1)
            if isinstance(item, SkippedFrame):
                skipped.append(item)
                tqdm.write(f"skipped {item}")
                if rec is not None:
                    record.log_text(rec, f"skipped {item}", "WARN")
                continue
            frame: Frame = item
            for w in frame.warnings:
                tqdm.write(f"warning: {frame.source}: {w}")
            if first_pose is None:
                first_pose = frame.gt_camera_pose if frame.gt_camera_pose is not None else np.eye(4)
            hyps = frontend(frame)
            cams = {name: slam.step(frame, hyps, first_pose).camera for name, slam in backends.items()}
            frames_done.append(frame.index)
            stamps.append(frame.timestamp if frame.timestamp is not None else float(frame.index))
            gt_poses.append(frame.gt_camera_pose)
            if rec is not None:
                _log_frame(rec, dataset, frame, cams, gt_poses, backends)
            if intr.stop:
                interrupted = True
                break
    bar.close()
    wall = time.perf_counter() - t_start
    for slam in backends.values():
        slam.finish()
    summary = _summary(dataset, config, backends, frames_done, stamps, gt_poses, skipped, wall, interrupted)
    _write_outputs(folder, dataset, config, backends, stamps, gt_poses, first_pose, summary)
    if rec is not None:
        _log_final(rec, dataset, backends)
        rec.flush()
        rec.disconnect()
    return RunResult(folder, summary, backends, frames_done, skipped, interrupted)


def _log_frame(rec, dataset: Dataset, frame: Frame, cams: dict[str, np.ndarray], gt_poses: list, backends) -> None:
    from workbench import record

    record.set_frame_time(rec, frame)
    record.log_camera(rec, dataset.intrinsics, frame.gt_camera_pose)
    if frame.rgb is not None:
        record.log_image(rec, frame.rgb)
    if frame.depth is not None:
        record.log_depth(rec, frame.depth)
    record.log_detections(rec, frame, dataset.models)
    record.log_ground_truth_objects(rec, frame)
    known = [T for T in gt_poses if T is not None]
    if frame.gt_camera_pose is not None:
        record.log_path(rec, "world/ground_truth/trajectory", np.array([T[:3, 3] for T in known]), record.BACKEND_COLORS["ground_truth"])
    for name, T in cams.items():
        record.log_estimate_camera(rec, name, T)
        slam = backends[name]
        record.log_path(rec, f"world/{name}/trajectory", np.array([C[:3, 3] for C in slam.online_cameras]), record.BACKEND_COLORS.get(name, (0, 0, 0)))
        if frame.gt_camera_pose is not None:
            rot, trans = per_frame_camera_errors(T[None], frame.gt_camera_pose[None])
            record.log_errors(rec, name, float(rot[0]), float(trans[0]))


def _log_final(rec, dataset: Dataset, backends: dict[str, ObjectSlam]) -> None:
    from workbench import record

    for name, slam in backends.items():
        record.log_path(rec, f"world/{name}/final_trajectory", slam.cameras()[:, :3, 3], record.BACKEND_COLORS.get(name, (0, 0, 0)))
        record.log_landmarks(rec, name, slam.landmarks(), dataset.models)


def _summary(dataset, config, backends, frames_done, stamps, gt_poses, skipped, wall, interrupted) -> dict:
    have_gt = len(gt_poses) > 0 and all(T is not None for T in gt_poses)
    out: dict = {
        "dataset": dataset.name,
        "frames": len(frames_done),
        "seed": config.seed,
        "frontend": "simulated",
        "interrupted": interrupted,
        "wall_seconds": wall,
        "skipped_frames": {"count": len(skipped), "reasons": [str(s) for s in skipped]},
        "backends": {},
    }
    for name, slam in backends.items():
        m: dict = {k: None for k in SUMMARY_KEYS}
        try:
            if have_gt and len(frames_done) >= 2:
                m.update(trajectory_metrics(np.array(stamps), slam.cameras(), np.stack(gt_poses)))
            m.update(landmark_summary(slam.landmarks(), dataset.gt_landmarks))
        except Exception as exc:  # a metric must not cost the run its other outputs
            log.error("%s: metrics failed (%s: %s); the trajectories are still written", name, type(exc).__name__, exc)
            m["error"] = f"{type(exc).__name__}: {exc}"
        m["seconds_per_frame"] = float(np.mean(slam.seconds)) if slam.seconds else None
        out["backends"][name] = m
    return out


def _write_outputs(folder: Path, dataset, config, backends, stamps, gt_poses, first_pose, summary) -> None:
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    if not stamps:
        return
    st = np.array(stamps)
    traj = folder / "trajectories"
    have_gt = all(T is not None for T in gt_poses)
    if have_gt:
        write_tum(traj / "ground_truth.tum", st, np.stack(gt_poses))
    for name, slam in backends.items():
        write_tum(traj / f"{name}.tum", st, slam.cameras())
    if not (config.plots and have_gt and backends and len(stamps) >= 2):
        return
    pdir = folder / "plots"
    pdir.mkdir(exist_ok=True)
    gt = np.stack(gt_poses)
    frames = np.array(backends[next(iter(backends))].frame_indices)
    run_err, lm_err = {}, {}
    for name, slam in backends.items():
        rot, trans = per_frame_camera_errors(np.stack(slam.online_cameras), gt)
        run_err[name] = (running_average(rot), running_average(trans))
        lm_err[name] = np.array([
            np.mean([e[0] for e in landmark_errors(lms, dataset.gt_landmarks).values()]) if lms else np.nan
            for lms in slam.online_landmarks
        ])
    plots.running_errors(pdir / "camera_error_running_mean.png", frames, run_err)
    plots.landmark_errors(pdir / "landmark_error.png", frames, lm_err)
    trajs = {"ground_truth": gt[:, :3, 3]} | {n: s.cameras()[:, :3, 3] for n, s in backends.items()}
    plots.top_view(pdir / "top_view.png", trajs, dataset.gt_landmarks, {n: s.landmarks() for n, s in backends.items() if n != "odometry"})
