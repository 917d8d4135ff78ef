"""One run: dataset -> front end -> back ends (side by side) -> metrics, run folder, recording.

The run folder OUT/NAME/ holds recording.rrd, summary.json, hypotheses.parquet, frames.parquet,
trajectories/*.tum and plots/*.png.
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

from workbench import plots, record
from workbench.backend.maxmix import NullHypothesis
from workbench.backend.slam import ObjectSlam, SlamParams
from workbench.backend.strategies import DEFAULT_BACKENDS, make_backend
from workbench.datasets.base import Dataset, DatasetError
from workbench.datasets.tum import write_tum
from workbench.frontends.file import FileFrontend, HypothesisFileError
from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig
from workbench.errors import OutputError
from workbench.metrics import landmark_errors, landmark_summary, per_frame_camera_errors, running_average, trajectory_metrics
from workbench.outputs import OutputGuard, check_output_folder, is_disk_full
from workbench.records import Frame, PoseHypotheses, SkippedFrame
from workbench.refine import IcpParams, refine_hypotheses
from workbench.stats import HypothesisTable, write_part, write_tables

log = logging.getLogger("workbench")

SUMMARY_KEYS = (
    "ape_translation_rmse_m",
    "ape_rotation_mean_deg",
    "rpe_translation_rmse_m",
    "landmark_translation_mean_m",
    "landmark_chordal_mean",
    "landmark_chordal_sym_mean",
    "seconds_per_frame",
)


@dataclass
class RunConfig:
    out: Path = Path("recordings")
    name: str = "run"
    backends: tuple[str, ...] = DEFAULT_BACKENDS
    seed: int = 0
    frontend: str = "simulated"  # or "file" (hypotheses_file) or "mhpe" (weights)
    hypotheses_file: Path | None = None
    weights: Path | None = None  # MHPE checkpoint or weights file; given, the front end is MHPE
    equal_weights: bool = False  # MHPE: ignore the learned hypothesis weights
    expect_n: int | None = None  # refuse a checkpoint with another N
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    slam: SlamParams = field(default_factory=SlamParams)
    null_hypothesis: NullHypothesis | None = None
    icp: IcpParams | None = None  # refine hypotheses against depth before the back ends
    record: bool = True
    recording_path: Path | None = None  # default: OUT/NAME/recording.rrd (Rerun's --save)
    connect_url: str | None = None  # also stream to a viewer ("" = the default address)
    serve: bool = False  # also serve the recording over gRPC
    trajectory_every: int = 10  # log the whole optimised trajectory every this many frames
    tables: bool = True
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
    stopped: str | None = None  # why the run stopped early for its outputs (disk full), if it did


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


def make_frontend(dataset: Dataset, config: RunConfig):
    if config.frontend == "mhpe" or config.weights is not None:
        from workbench.frontends.mhpe.frontend import MHPEFrontend
        from workbench.frontends.mhpe.model import CheckpointError

        if config.weights is None:
            raise DatasetError("--frontend mhpe needs --weights CKPT (train one with python -m workbench.train)")
        try:
            fe = MHPEFrontend(config.weights, dataset.intrinsics, expect_n=config.expect_n, equal_weights=config.equal_weights)
        except CheckpointError as exc:
            raise DatasetError(str(exc)) from None
        missing = sorted(set(dataset.models) - set(fe.classes))
        if missing:
            log.warning("%s: the checkpoint knows no %s; those objects get no hypotheses", config.weights, ", ".join(missing))
        return fe
    if config.frontend == "file":
        if config.hypotheses_file is None:
            raise DatasetError("--frontend file needs --hypotheses FILE")
        try:
            return FileFrontend(config.hypotheses_file, set(dataset.models), len(dataset))
        except HypothesisFileError as exc:
            raise DatasetError(str(exc)) from None
    return SimulatedFrontend(dataset.models, config.simulator)


def run(dataset: Dataset, config: RunConfig, announce=None) -> RunResult:
    """announce(frontend): called once the front end is built (the CLI prints what runs)."""
    folder = check_output_folder(config.out, config.name)
    frontend = make_frontend(dataset, config)
    if announce is not None:
        announce(frontend)
    backends_wanted = list(config.backends) if dataset.has_odometry else []
    if config.backends and not dataset.has_odometry:
        log.warning("no odometry for %s: the back ends need --odometry FILE; recording the frames only", dataset.name)
    backends = {
        b: make_backend(b, dataset.models, dataset.odometry_noise.sigmas(), config.slam, config.seed, config.null_hypothesis)
        for b in backends_wanted
    }
    rec = None
    if config.record:
        image_backend = "max-mixture" if "max-mixture" in backends else next(iter(backends), None)
        rec_path = Path(config.recording_path) if config.recording_path else folder / "recording.rrd"
        rec = record.Recorder(rec_path, config.connect_url, config.serve, image_backend, backends=tuple(backends), show_frontend=config.icp is not None,
                              objects=[T[:3, 3].tolist() for T in dataset.gt_landmarks.values()] or None)
        record.log_models(rec, dataset.models)
        record.log_text(rec, f"{dataset.name}: front end {frontend}, back ends {', '.join(backends) or 'none'}")
    guard = OutputGuard(folder, rec_path if rec is not None else None)
    dropped = {"behind_camera": 0, "outside_image": 0, "too_far": 0}
    stopped = None
    table = HypothesisTable(dataset.models)
    first_pose = None
    gt_poses: list[np.ndarray | None] = []
    odo_poses: list[np.ndarray] = []  # the odometry, anchored at the first camera (for display)
    first_odometry = None
    frames_done: list[int] = []
    stamps: list[float] = []
    skipped: list[SkippedFrame] = []
    warnings: list[str] = []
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
                warnings.append(f"{frame.source}: {w}")
                tqdm.write(f"warning: {frame.source}: {w}")
                if rec is not None:
                    record.log_text(rec, f"{frame.source}: {w}", "WARN")
            if first_pose is None:
                first_pose = frame.gt_camera_pose if frame.gt_camera_pose is not None else np.eye(4)
            raw = screen_hypotheses(frontend(frame), dataset.intrinsics, dataset.models, dropped)
            hyps, icp = raw, None
            if config.icp is not None:
                hyps, icp = _refine(dataset, frame, raw, config.icp)
            rows = table.add(frame, hyps, icp) if config.tables else None  # ADD-S of every hypothesis: costly
            n_switch = {n: len(s.switch_events) for n, s in backends.items()}
            for slam in backends.values():
                slam.step(frame, hyps, first_pose)
            frames_done.append(frame.index)
            stamps.append(frame.timestamp if frame.timestamp is not None else float(frame.index))
            gt_poses.append(frame.gt_camera_pose)
            if frame.odometry_pose is not None:
                if first_odometry is None:
                    first_odometry = np.linalg.inv(frame.odometry_pose)
                odo_poses.append(first_pose @ first_odometry @ frame.odometry_pose)
            part = None
            try:
                if rec is not None:
                    _log_frame(rec, dataset, frame, raw, hyps, icp is not None, backends, n_switch, gt_poses, odo_poses, config)
                    rec.rec.flush()  # on disk before the next frame starts: a killed run keeps it
                if config.tables:
                    part = write_part(folder, frame.index, rows, backends)
            except OSError as exc:
                if not is_disk_full(exc):
                    raise OutputError(f"writing the outputs of frame {frame.index} under {folder} failed ({exc.strerror or exc})") from None
                stopped = f"writing frame {frame.index} failed: {exc.strerror or exc}"
            stopped = stopped or guard.frame_done(part)
            if stopped:
                tqdm.write(f"stopping after frame {frame.index}: {stopped}")
                break
            if intr.stop:
                interrupted = True
                break
    bar.close()
    wall = time.perf_counter() - t_start
    for slam in backends.values():
        slam.finish()
    summary = _summary(dataset, config, frontend, backends, frames_done, stamps, gt_poses, skipped, wall, interrupted, warnings)
    summary["stopped"] = stopped
    summary["hypotheses_dropped"] = dropped
    try:
        _write_outputs(folder, dataset, config, backends, stamps, gt_poses, summary)
        if config.tables:
            write_tables(folder, table, backends, gt_poses, dataset.gt_landmarks)
    except OSError as exc:
        if rec is not None:
            rec.close()
        raise OutputError(f"writing the final outputs under {folder} failed ({exc.strerror or exc}); the recording and the per-frame "
                          f"table parts of the {len(frames_done)} finished frames are kept") from None
    if rec is not None:
        _log_final(rec, dataset, backends)
        rec.close()
        if stopped is None and record.optimize_recording(rec_path) is None:
            log.warning("could not optimise %s (kept as written, larger)", rec_path)
    return RunResult(folder, summary, backends, frames_done, skipped, interrupted, stopped)


FAR_DIAMETERS = 1000.0  # a hypothesis this many object diameters away is not an estimate of a visible object


def screen_hypotheses(hyps: list[PoseHypotheses], K, models, dropped: dict[str, int]) -> list[PoseHypotheses]:
    """Drop hypotheses no camera could have seen: centre behind the camera, projecting more than
    an image width/height outside the image, or absurdly far; count them in `dropped` (summary.json)."""
    out = []
    for h in hyps:
        t = h.poses[:, :3, 3]
        z = t[:, 2]
        behind = ~(z > 0.05)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * t[:, 0] / z + K.cx
            v = K.fy * t[:, 1] / z + K.cy
        outside = ~behind & ((u < -K.width) | (u > 2 * K.width) | (v < -K.height) | (v > 2 * K.height))
        diam = models[h.object].diameter if h.object in models else 1.0
        far = ~behind & ~outside & (np.linalg.norm(t, axis=1) > FAR_DIAMETERS * max(diam, 1e-3))
        keep = ~(behind | outside | far)
        dropped["behind_camera"] += int(behind.sum())
        dropped["outside_image"] += int(outside.sum())
        dropped["too_far"] += int(far.sum())
        if keep.all():
            out.append(h)
        elif keep.any():
            out.append(PoseHypotheses(h.object, h.poses[keep], None if h.weights is None else h.weights[keep]))
    return out


def _refine(dataset: Dataset, frame: Frame, hyps: list[PoseHypotheses], params: IcpParams):
    out, res = [], {}
    for h in hyps:
        model = dataset.models.get(h.object)
        if model is None or frame.depth is None:
            out.append(h)
            continue
        label = dataset.classes.index(h.object) + 1 if h.object in dataset.classes else None
        refined, results = refine_hypotheses(frame, h, model, dataset.intrinsics, label, params)
        out.append(refined)
        res[h.object] = results
    return out, res


def _status(slam: ObjectSlam, frame_index: int) -> dict[str, int | None]:
    """Active branch of each observation this frame, right after the update."""
    return {r.object: r.active_online for r in slam.records_of_frame(frame_index)}


def _log_frame(rec, dataset, frame, raw, hyps, refined, backends, n_switch, gt_poses, odo_poses, config) -> None:
    record.set_frame_time(rec, frame)
    record.log_camera(rec, dataset.intrinsics, frame.gt_camera_pose)
    if frame.rgb is not None:
        record.log_image(rec, frame.rgb)
    if frame.depth is not None:
        record.log_depth(rec, frame.depth, dataset.intrinsics)
    record.log_detections(rec, frame, dataset.models)
    record.log_ground_truth_objects(rec, frame)
    if frame.gt_camera_pose is not None:
        record.log_hypotheses(rec, "world/ground_truth/camera/hypotheses_frontend", raw, dataset.models, None, record.BEFORE_ICP if refined else None)
    every = len(gt_poses) % config.trajectory_every == 0
    if every and frame.gt_camera_pose is not None:
        record.log_path(rec, "world/ground_truth/trajectory", np.array([T[:3, 3] for T in gt_poses if T is not None]), record.BACKEND_COLORS["ground_truth"])
    if every and odo_poses:
        record.log_path(rec, "world/odometry_input/trajectory", np.array([T[:3, 3] for T in odo_poses]), record.BACKEND_COLORS["odometry_input"])
    for name, slam in backends.items():
        cam = slam.online_cameras[-1]
        record.log_estimate_camera(rec, name, cam)
        status = _status(slam, frame.index)
        record.log_active(rec, name, status, dataset.models)
        if slam.strategy.switches:  # per-branch status exists for max-mixture only
            record.log_hypotheses(rec, f"world/{name}/camera/hypotheses", hyps, dataset.models, status)
        if name == rec.image_backend:
            record.log_hypotheses_2d(rec, name, hyps, dataset.models, dataset.intrinsics, status)
        lms = slam.online_landmarks[-1]
        record.log_landmarks(rec, name, lms, dataset.models)
        if every:
            record.log_path(rec, f"world/{name}/trajectory", np.array([C[:3, 3] for C in slam.online_cameras]), record.BACKEND_COLORS.get(name, (0, 0, 0)))
        for f_now, r, old, new in slam.switch_events[n_switch[name] :]:
            record.log_text(rec, f"frame {f_now}: {name}: {r.object} (observed at frame {r.frame}) switched from branch {old} to {new}")
        rot = trans = None
        if frame.gt_camera_pose is not None:
            r_, t_ = per_frame_camera_errors(cam[None], frame.gt_camera_pose[None])
            rot, trans = float(r_[0]), float(t_[0])
        le = landmark_errors(lms, dataset.gt_landmarks)
        record.log_errors(rec, name, rot, trans, float(np.mean([e[0] for e in le.values()])) if le else None)


def _log_final(rec, dataset: Dataset, backends: dict[str, ObjectSlam]) -> None:
    for name, slam in backends.items():
        record.log_path(rec, f"world/{name}/trajectory", slam.cameras()[:, :3, 3], record.BACKEND_COLORS.get(name, (0, 0, 0)))
        record.log_landmarks(rec, name, slam.landmarks(), dataset.models, final=True)


def _summary(dataset, config, frontend, backends, frames_done, stamps, gt_poses, skipped, wall, interrupted, warnings) -> dict:
    have_gt = len(gt_poses) > 0 and all(T is not None for T in gt_poses)
    out: dict = {
        "dataset": dataset.name,
        "frames": len(frames_done),
        "seed": config.seed,
        "object_scale": float(getattr(dataset, "object_scale", 1.0)),
        "frontend": frontend.name,
        "icp": config.icp is not None,
        "weights": str(config.weights) if config.weights is not None else None,
        "frontend_model": frontend.describe() if hasattr(frontend, "describe") else None,
        "hypotheses_file": getattr(frontend, "counts", None),
        "interrupted": interrupted,
        "wall_seconds": wall,
        "skipped_frames": {"count": len(skipped), "reasons": [str(s) for s in skipped]},
        "warnings": warnings,
        "numerical_faults": {n: s.faults for n, s in backends.items() if s.faults},
        "backends": {},
    }
    for name, slam in backends.items():
        m: dict = {k: None for k in SUMMARY_KEYS}
        try:
            if have_gt and len(frames_done) >= 2:
                m.update(trajectory_metrics(np.array(stamps), slam.cameras(), np.stack(gt_poses)))
            m.update(landmark_summary(slam.landmarks(), dataset.gt_landmarks, dataset.models))
        except Exception as exc:  # a metric must not cost the run its other outputs
            log.error("%s: metrics failed (%s: %s); the trajectories are still written", name, type(exc).__name__, exc)
            m["error"] = f"{type(exc).__name__}: {exc}"
        m["seconds_per_frame"] = float(np.mean(slam.seconds)) if slam.seconds else None
        out["backends"][name] = m
    return out


def _write_outputs(folder: Path, dataset, config, backends, stamps, gt_poses, summary) -> None:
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
