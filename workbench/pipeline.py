"""One run: dataset -> front end -> back ends (side by side) -> metrics, run folder, recording.

The run folder's files are named in `workbench.layout`. `process` (the CLI), the tests and the
benchmarks all call `run()`; a frame's results travel as one `FrameResult` that the tables and the
recorder read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from workbench import entities as E
from workbench import rrd, runlock
from workbench.backend import BACKENDS, TRAJECTORY_COLORS, Backend, BackendParams, color_of
from workbench.backend.archive import ObservationArchive
from workbench.backend.maxmix import NullHypothesis
from workbench.backend.params import HybridParams, MaxMixtureParams
from workbench.backend.strategies import make_backend
from workbench.datasets import open_dataset
from workbench.datasets.base import Dataset
from workbench.datasets.bop.results import (
    BopResultsStream,
    bop_obj_ids,
    bop_result_rows,
)
from workbench.datasets.tum import write_tum
from workbench.errors import OutputError
from workbench.frontends import FRONTENDS, Frontend
from workbench.frontends.mhpe.options import MhpeOptions
from workbench.layout import SUMMARY_KEYS, RunFolder
from workbench.metrics import (
    frame_errors,
    landmark_summary,
    running_average,
    trajectory_metrics,
)
from workbench.options import SpecError
from workbench.outputs import OutputGuard, check_output_folder, is_disk_full
from workbench.records import (
    IN_FRONT_M,
    Frame,
    FrameErrors,
    FrameResult,
    PoseHypotheses,
    SkippedFrame,
)
from workbench.refine import IcpParams, refine_hypotheses
from workbench.spec import (
    DatasetSpec,
    RunSpec,
    backend_options,
    backends_of,
    choose_frontend,
    frontend_options,
    options_record,
    validate,
)
from workbench.tables import RunTables, write_part, write_tables

log = logging.getLogger("workbench")


@dataclass
class RunResult:
    folder: Path | None  # None: a run without outputs (OutputSpec.none())
    summary: dict
    backends: dict[str, Backend]
    frames: list[int]
    skipped: list[SkippedFrame]
    interrupted: bool = False
    stopped: str | None = None  # why the run stopped early for its outputs (disk full), if it did
    recording_incomplete: str | None = None  # why recording.rrd is incomplete (its writer died), if it is
    recording: Path | None = None  # where the recording went (None: not recorded)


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


def make_frontend(dataset: Dataset, spec: RunSpec) -> Frontend:
    """The spec's front end, built with its own options (or the spec's own front end object)."""
    if not isinstance(spec.frontend, str):
        return spec.frontend
    fe = FRONTENDS.get(spec.frontend)
    if fe.needs_truth and not dataset.has_object_truth and dataset.models:  # a sequence without objects needs no hypotheses
        raise SpecError(
            f"--frontend {spec.frontend}: it builds hypotheses from the ground-truth object poses, and {dataset.name} has none: "
            "run a network (--weights CKPT, trained with python -m workbench.train MODELS) or give hypotheses (--hypotheses FILE)"
        )
    return fe.make(dataset, frontend_options(spec), spec.seed)


class Stages:
    """Seconds spent per stage (summary.json `stage_seconds`): where a run's time goes."""

    NAMES = ("dataset", "frontend", "icp", "backends", "recording", "tables")

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(self.NAMES, 0.0)

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0

    def items(self, dataset: Dataset):
        """The dataset's frames, the time spent reading or rendering each counted as "dataset"."""
        it = iter(dataset)
        while True:
            with self("dataset"):
                item = next(it, None)
            if item is None:
                return
            yield item


@dataclass
class RunState:
    """What a run carries from frame to frame."""

    dataset: Dataset
    spec: RunSpec
    folder: Path
    frontend: Frontend
    backends: dict[str, Backend]
    recorder: rrd.Recorder | None
    recording_path: Path | None
    tables: RunTables
    bop: BopResultsStream  # bop_results.csv, frame by frame
    bop_ids: dict[str, int]
    dropped: dict[str, int] = field(default_factory=lambda: {"behind_camera": 0, "outside_image": 0, "too_far": 0})
    first_pose: np.ndarray | None = None
    first_odometry: np.ndarray | None = None
    frames_done: list[int] = field(default_factory=list)
    stamps: list[float] = field(default_factory=list)
    gt_poses: list[np.ndarray | None] = field(default_factory=list)
    object_truth_frames: int = 0  # frames with at least one ground-truth object pose
    anchored: bool = True  # the estimates start at the first frame's true camera pose (else at the identity: the truth's frame unknown)
    left_out: dict[str, str] = field(default_factory=dict)  # back end -> why it did not run
    errors: dict[str, list[FrameErrors]] = field(default_factory=dict)  # back end -> per frame
    skipped: list[SkippedFrame] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    interrupted: bool = False
    stopped: str | None = None
    wall: float = 0.0
    stages: Stages = field(default_factory=Stages)

    def note(self, text: str, console: str) -> None:
        """A warning for the console (as `console` says it) and the recording's log."""
        tqdm.write(console)
        if self.recorder is not None:
            self.recorder.log_text(text, "WARN")


def runnable_backends(dataset: Dataset, spec: RunSpec) -> tuple[tuple[str, ...], dict[str, str]]:
    """The spec's back ends that can run on the dataset: one that chooses by the ground truth (the
    oracle) is left out of the default ones, with a note, where the dataset has no object truth, and
    refused where it was asked for. (names, {left out: why})."""
    names = backends_of(spec)
    blind = [] if dataset.has_object_truth else [n for n in names if BACKENDS.get(n).needs_truth]
    if blind and spec.backends:
        raise SpecError(f"--backend {blind[0]}: it chooses hypotheses by the ground-truth object poses, and {dataset.name} has none; run the others")
    why = f"left out: it chooses by the ground-truth object poses, which {dataset.name} has none of"
    return tuple(n for n in names if n not in blind), {n: why for n in blind}


def odometry_sigmas(dataset: Dataset, spec: RunSpec) -> np.ndarray:
    """The odometry's per-frame sigmas the back ends assume: --odometry-sigmas, else the dataset's own."""
    given = spec.noise.odometry_sigmas
    return np.array([given[0]] * 3 + [given[1]] * 3) if given is not None else dataset.odometry_noise.sigmas()


def make_backends(dataset: Dataset, spec: RunSpec, folder: Path, names: tuple[str, ...]) -> dict[str, Backend]:
    """Each of the back ends `names` with its own parameters; none where the dataset has no odometry."""
    if not dataset.has_odometry:
        if names:
            log.warning(
                "no odometry for %s: the back ends need --odometry FILE (or RGB-D frames for RGB-D odometry); recording the frames only", dataset.name
            )
        return {}
    out = {}
    sigmas = odometry_sigmas(dataset, spec)
    for name in names:
        own = backend_options(spec, name)
        hybrid = own if isinstance(own, HybridParams) else HybridParams()
        null = NullHypothesis() if isinstance(own, (MaxMixtureParams, HybridParams)) and own.null_hypothesis else None
        out[name] = make_backend(name, dataset.models, sigmas, BackendParams(noise=spec.noise, isam2=spec.isam2, hybrid=hybrid), spec.seed, null, own)
        out[name].archive = ObservationArchive(
            RunFolder(folder).archive(name), keep=spec.output.tables
        )  # fixed-lag: retired observations wait on disk
    return out


def _recorder(dataset: Dataset, spec: RunSpec, folder: Path, backends: dict, lock: runlock.FolderLock) -> tuple[rrd.Recorder | None, Path | None]:
    out = spec.output
    if not out.record:
        return None, None
    path = Path(out.recording_path) if out.recording_path else RunFolder(folder).recording
    names = tuple(backends)
    layout = rrd.Layout(
        backends=names,
        focus="max-mixture" if "max-mixture" in backends else next(iter(backends), None),
        colors={n: color_of(n) for n in (*names, *TRAJECTORY_COLORS)},
        show_frontend=spec.icp is not None,
        objects=[T[:3, 3].tolist() for T in dataset.gt_landmarks.values()] or None,
        models=rrd.layout_models(dataset.models),
        intrinsics=dataset.intrinsics,
        trajectory_every=out.trajectory_every,
        absent=absent_series(dataset),
    )
    recorder = rrd.Recorder(
        path, layout, out.connect_url, out.serve_bind if out.serve else None, in_process=out.record_in_process, hold=lock.inherit()
    )
    lock.note(writer=recorder.writer_pid)  # a new run refused while it finishes says whom it waits for
    return recorder, path


def absent_series(dataset: Dataset) -> dict[str, str]:
    """The recording's error plots that the dataset has no ground truth for, and why."""
    out = {}
    if not dataset.has_camera_truth:
        out |= dict.fromkeys(("camera_translation_m", "camera_rotation_deg"), f"{dataset.name} has no ground-truth camera poses")
    if not dataset.gt_landmarks:
        out["landmark_m"] = f"{dataset.name} has no ground-truth object poses in the world"
    return out


def _start(dataset: Dataset, spec: RunSpec, say: Callable[[str], None], folder: Path, lock: runlock.FolderLock) -> RunState:
    stale = RunFolder(folder).parts
    if stale.is_dir():  # an earlier run into this folder that did not finish (the lock says it is gone): its parts would join this run's tables
        n = sum(f.is_file() for f in stale.rglob("*"))
        shutil.rmtree(stale)
        log.warning("%s: removed %d table parts left by an earlier run that did not finish", stale, n)
    names, left_out = runnable_backends(dataset, spec)
    for n, why in left_out.items():
        say(f"back end {n}: {why}")
    frontend = make_frontend(dataset, spec)
    backends = make_backends(dataset, spec, folder, names)
    say(
        f"{dataset.name}: {len(dataset)} frames, front end: {frontend}{' + ICP' if spec.icp is not None else ''}, "
        f"back ends: {', '.join(names)} -> {folder}"
    )
    recorder, rec_path = _recorder(dataset, spec, folder, backends, lock)
    if recorder is not None:
        recorder.log_text(f"{dataset.name}: front end {frontend}, back ends {', '.join(backends) or 'none'}")
    bop = BopResultsStream(RunFolder(folder).bop_results)
    return RunState(
        dataset,
        spec,
        folder,
        frontend,
        backends,
        recorder,
        rec_path,
        RunTables(dataset.models, dataset.intrinsics),
        bop,
        bop_obj_ids(dataset),
        errors={b: [] for b in backends},
        left_out=left_out,
    )


def process_frame(state: RunState, frame: Frame) -> FrameResult:
    """One frame through the front end, ICP and every back end; errors computed once, here."""
    ds, spec = state.dataset, state.spec
    if state.first_pose is None:
        state.first_pose = frame.gt_camera_pose if frame.gt_camera_pose is not None else np.eye(4)
        state.anchored = frame.gt_camera_pose is not None
    K = frame.intrinsics or ds.intrinsics
    with state.stages("frontend"):
        raw = screen_hypotheses(state.frontend(frame), K, ds.models, state.dropped)
    hyps, icp = raw, None
    if spec.icp is not None:
        with state.stages("icp"):
            hyps, icp = _refine(ds, frame, raw, spec.icp)
    steps = {}
    with state.stages("backends"):
        for name, slam in state.backends.items():
            step = slam.step(frame, hyps, state.first_pose)
            # unanchored (the first frame without a true pose), the estimates share no frame with the truth: no per-frame errors
            step.errors = frame_errors(step.camera, step.landmarks, frame.gt_camera_pose, ds.gt_landmarks) if state.anchored else FrameErrors()
            state.errors[name].append(step.errors)
            steps[name] = step
    odo = None
    if frame.odometry_pose is not None:
        if state.first_odometry is None:
            state.first_odometry = np.linalg.inv(frame.odometry_pose)
        odo = state.first_pose @ state.first_odometry @ frame.odometry_pose
    state.frames_done.append(frame.index)
    state.stamps.append(frame.stamp)
    state.gt_poses.append(frame.gt_camera_pose)
    state.object_truth_frames += bool(frame.gt_object_poses)
    return FrameResult(frame, raw, hyps, icp, steps, odo)


def run(spec: RunSpec, announce: Callable[[str], None] | None = None, command: str | None = None) -> RunResult:
    """One run of `spec` (workbench.spec): the default front end chosen, the spec validated before
    any work, the dataset opened, every frame through the front end and back ends, the outputs
    written. `announce(line)` hears what runs (the CLI prints it; default: the log). Holds the run
    folder's lock (workbench.runlock) from before anything is read or removed until the last
    output is written: runlock.FolderInUse (an OutputError) if another run holds it."""
    say = announce or log.info
    spec, note = choose_frontend(spec)
    validate(spec)
    with contextlib.ExitStack() as held:
        if spec.output.out is None:  # no outputs: the run's files live in a folder removed at the end
            scratch = Path(held.enter_context(tempfile.TemporaryDirectory(prefix="workbench-run-")))
            spec = dataclasses.replace(spec, output=dataclasses.replace(spec.output, out=scratch, name="run", record=False, plots=False))
            return dataclasses.replace(_run_spec(spec, say, note, command, held), folder=None)
        return _run_spec(spec, say, note, command, held)


def _run_spec(spec: RunSpec, say: Callable[[str], None], note: str | None, command: str | None, held: contextlib.ExitStack) -> RunResult:
    check_output_folder(spec.output.out, "")  # the parent: before the dataset is opened
    lock = None
    if spec.output.name:  # the folder is known: locked before the dataset is even opened
        lock = _lock(held, spec.output.out / spec.output.name, command)
    dataset = open_run_dataset(spec, say)
    name = spec.output.name or default_name(dataset, spec)
    if lock is None:  # named after the dataset: locked once that is open, before any frame is read
        lock = _lock(held, spec.output.out / name, command)
    if note:
        say(note)
    return _run(dataset, spec, say, spec.output.out / name, lock)


def _lock(held: contextlib.ExitStack, folder: Path, command: str | None) -> runlock.FolderLock:
    folder = check_output_folder(folder.parent, folder.name)
    return held.enter_context(runlock.hold_run(folder, command, advice="wait for it to finish, or choose another --name"))


def open_run_dataset(spec: RunSpec, say: Callable[[str], None]) -> Dataset:
    """The spec's dataset, with RGB-D odometry where it has none of its own (and images to estimate it from)."""
    if not isinstance(spec.dataset, DatasetSpec):
        return spec.dataset
    d = spec.dataset
    ds = open_dataset(d.source, dataclasses.replace(d.options, seed=spec.seed), format=d.format, format_options=d.format_options)
    if not ds.has_odometry and d.rgbd_odometry and d.options.images:
        from workbench.odometry import with_rgbd_odometry

        ds = with_rgbd_odometry(ds)
        say(f"odometry: none given for {ds.name}: frame-to-frame RGB-D odometry (open3d) from its frames; --odometry FILE to give one")
    if d.options.frames is not None and len(ds) < d.options.frames:
        say(f"note: --frames {d.options.frames}, but {ds.name} has {len(ds)} frames: running all {len(ds)}")
    return ds


def default_name(dataset: Dataset, spec: RunSpec) -> str:
    builtin = isinstance(spec.dataset, DatasetSpec) and spec.dataset.is_builtin
    return dataset.name.replace("/", "-") + (f"-seed{spec.seed}" if builtin else "")


def _run(dataset: Dataset, spec: RunSpec, say: Callable[[str], None], folder: Path, lock: runlock.FolderLock) -> RunResult:
    config = spec.output
    state = _start(dataset, spec, say, folder, lock)
    guard = OutputGuard(state.folder, state.recording_path)
    t_start = time.perf_counter()
    bar = tqdm(total=len(dataset), desc=dataset.name, unit="frame", disable=not config.progress, dynamic_ncols=True)
    with _Interrupt() as intr:
        for item in state.stages.items(dataset):
            bar.update(1)
            if isinstance(item, SkippedFrame):
                state.skipped.append(item)
                state.note(f"skipped {item}", f"skipped {item}")
                continue
            for w in item.warnings:
                state.warnings.append(f"{item.source}: {w}")
                state.note(f"{item.source}: {w}", f"warning: {item.source}: {w}")
            res = process_frame(state, item)
            part = None
            try:
                if state.recorder is not None:
                    with state.stages("recording"):
                        state.recorder.log_frame(res)  # on its way to the file before the next frame starts: a killed run keeps it
                with state.stages("tables"):
                    if config.tables:  # ADD-S of every hypothesis: costly
                        part = write_part(state.folder, item.index, *state.tables.add(res))
                    state.bop.add(
                        bop_result_rows(dataset.scene_id, item.image_id, [h for h in res.hypotheses if h.object in state.bop_ids], state.bop_ids)
                    )
            except OSError as exc:
                if not is_disk_full(exc):
                    raise OutputError(f"writing the outputs of frame {item.index} under {state.folder} failed ({exc.strerror or exc})") from None
                state.stopped = f"writing frame {item.index} failed: {exc.strerror or exc}"
            state.stopped = state.stopped or guard.frame_done(part)
            if state.stopped:
                tqdm.write(f"stopping after frame {item.index}: {state.stopped}")
                break
            if intr.stop:
                state.interrupted = True
                break
    bar.close()
    state.wall = time.perf_counter() - t_start
    return _finish(state)


def _finish(state: RunState) -> RunResult:
    """Final estimates, summary, tables, trajectories, plots; close the recording."""
    state.bop.close()
    rec = state.recorder
    try:  # a back end's finish() or the summary that raises ends the run as a front end's error does: recording closed, the error raised
        for slam in state.backends.values():
            slam.finish()
        summary = _summary(state)
        _write_outputs(state, summary)
        if state.spec.output.tables:
            write_tables(state.folder, state.tables, state.backends)
    except OSError as exc:
        if rec is not None:
            rec.close()
        raise OutputError(
            f"writing the final outputs under {state.folder} failed ({exc.strerror or exc}); the recording and the per-frame "
            f"table parts of the {len(state.frames_done)} finished frames are kept"
        ) from None
    except BaseException:  # anything else: the writer process still closes the recording, so the run can exit
        if rec is not None:
            rec.close()
        raise
    incomplete = None
    if rec is not None:
        rec.log_final({n: s.cameras()[:, :3, 3] for n, s in state.backends.items()}, {n: s.landmarks() for n, s in state.backends.items()})
        incomplete = rec.close()
        if incomplete:  # the tables and summary are complete; the recording is not, and the summary says so
            summary["recording_incomplete"] = incomplete
            RunFolder(state.folder).summary.write_text(json.dumps(summary, indent=2))
        elif state.stopped is None and rrd.optimize_recording(state.recording_path) is None:
            log.warning("could not optimise %s (kept as written, larger)", state.recording_path)
    return RunResult(
        state.folder, summary, state.backends, state.frames_done, state.skipped, state.interrupted, state.stopped, incomplete, state.recording_path
    )


FAR_DIAMETERS = 1000.0  # a hypothesis this many object diameters away is not an estimate of a visible object


def screen_hypotheses(hyps: list[PoseHypotheses], K, models, dropped: dict[str, int]) -> list[PoseHypotheses]:
    """Drop hypotheses no camera could have seen: centre behind the camera, projecting more than
    an image width/height outside the image, or absurdly far; count them in `dropped` (summary.json)."""
    out = []
    for h in hyps:
        t = h.poses[:, :3, 3]
        z = t[:, 2]
        behind = ~(z > IN_FRONT_M)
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
            out.append(h.subset(keep))
    return out


def _refine(dataset: Dataset, frame: Frame, hyps: list[PoseHypotheses], params: IcpParams):
    out, res = [], {}
    for h in hyps:
        model = dataset.models.get(h.object)
        if model is None or frame.depth is None:
            out.append(h)
            continue
        label = dataset.classes.index(h.object) + 1 if h.object in dataset.classes else None
        refined, results = refine_hypotheses(frame, h, model, frame.intrinsics or dataset.intrinsics, label, params)
        out.append(refined)
        res[h.object] = results
    return out, res


CAMERA_METRICS = ("ape_translation_rmse_m", "ape_rotation_mean_deg", "rpe_translation_rmse_m")
LANDMARK_METRICS = ("landmark_translation_mean_m", "landmark_chordal_mean", "landmark_chordal_sym_mean")
HYPOTHESIS_ERRORS = "hypothesis errors"  # summary.json ground_truth.absent key of the tables' truth columns


ALIGNED = (
    "the first frame has no ground-truth camera pose, so the estimates (which start from it) share no frame with the truth: "
    "APE and RPE are scored after an SE(3) alignment (Umeyama, evo) on the frames that have one; the per-frame errors "
    "(frames.parquet, the recording) and the landmark errors are absent"
)
UNANCHORED = "the first frame has no ground-truth camera pose: the map shares no frame with the truth"


def camera_truth(state: RunState) -> tuple[np.ndarray, str | None]:
    """Which done frames have a ground-truth camera pose, and why the camera metrics are absent (None: they are not)."""
    have = np.array([T is not None for T in state.gt_poses], dtype=bool)
    name = state.dataset.name
    if not have.any():
        return (
            have,
            f"{name} has no ground-truth camera poses"
            if not state.dataset.has_camera_truth
            else f"no frame of {name} had a ground-truth camera pose",
        )
    if have.sum() < 2 + (not have[0]):  # an alignment needs three
        return have, "too few frames have a ground-truth camera pose"
    return have, None


def truth_summary(state: RunState, have: np.ndarray, why_camera: str | None) -> dict:
    """summary.json `ground_truth` (`have`, `why_camera`: camera_truth's): how many frames had it, and each absent metric with the reason."""
    ds = state.dataset
    absent = dict.fromkeys(CAMERA_METRICS, why_camera) if why_camera else {}
    aligned = bool(have.any() and not have[0] and why_camera is None)
    if ds.gt_landmarks and not state.anchored:
        absent |= dict.fromkeys(LANDMARK_METRICS, UNANCHORED)
    if not ds.gt_landmarks:
        why = (
            f"{ds.name} has no ground-truth object poses"
            if not ds.has_object_truth or not state.object_truth_frames
            else f"{ds.name} has no ground-truth camera poses to put its true object poses in the world"
        )
        absent |= dict.fromkeys(LANDMARK_METRICS, why)
    if not state.object_truth_frames:
        absent[HYPOTHESIS_ERRORS] = (
            f"{ds.name} has no ground-truth object poses (hypotheses.parquet's add_m, adds_m, add_s_m, rotation_error_deg "
            "are null; annotations.parquet is empty)"
        )
    return {
        "camera_frames": int(have.sum()),
        "object_frames": state.object_truth_frames,
        "aligned": ALIGNED if aligned else None,
        "absent": absent | {f"back end {n}": why for n, why in state.left_out.items()},
    }


def _summary(state: RunState) -> dict:
    ds, spec, backends = state.dataset, state.spec, state.backends
    fe_options = frontend_options(spec)
    have, why_camera = camera_truth(state)
    fe = state.frontend
    out: dict = {
        "dataset": ds.name,
        "frames": len(state.frames_done),
        "seed": spec.seed,
        "object_scale": float(ds.object_scale),
        "frontend": fe.name,
        "icp": spec.icp is not None,
        "smoother": {
            "kind": spec.isam2.smoother,
            "lag_seconds": spec.isam2.lag if spec.isam2.smoother == "fixed-lag" else None,
            "keyframe_every": spec.isam2.keyframe_every,
        },
        "weights": str(fe_options.weights) if isinstance(fe_options, MhpeOptions) and fe_options.weights is not None else None,
        "frontend_model": (described := fe.describe()),
        # what a front end read from a file and dropped (its describe()'s "counts"): the one thing the summary reads of a front end beyond the protocol
        "hypotheses_file": described.get("counts") if isinstance(described, dict) else None,
        "odometry_source": ds.odometry_source,
        "odometry": ds.odometry_summary(),
        "interrupted": state.interrupted,
        "stopped": state.stopped,
        "wall_seconds": state.wall,  # the frame loop's; stage_seconds splits it (other: the loop's own bookkeeping, the progress bar)
        "stage_seconds": state.stages.seconds | {"other": max(0.0, state.wall - sum(state.stages.seconds.values()))},
        "skipped_frames": {"count": len(state.skipped), "reasons": [str(s) for s in state.skipped]},
        "warnings": state.warnings,
        "hypotheses_dropped": state.dropped,
        "numerical_faults": {n: s.faults for n, s in backends.items() if s.faults},
        "options": options_record(spec),
        "ground_truth": truth_summary(state, have, why_camera),
        "backends": {},
    }
    for name, slam in backends.items():
        m: dict = {k: None for k in SUMMARY_KEYS}
        try:
            if why_camera is None:  # on the frames with the truth
                gt = np.stack([T for T in state.gt_poses if T is not None])
                m.update(trajectory_metrics(np.array(state.stamps)[have], slam.cameras()[have], gt, align=not have[0]))
            if state.anchored:
                m.update(landmark_summary(slam.landmarks(), ds.gt_landmarks, ds.models))
        except Exception as exc:  # a metric must not cost the run its other outputs
            log.error("%s: metrics failed (%s: %s); the trajectories are still written", name, type(exc).__name__, exc)
            m["error"] = f"{type(exc).__name__}: {exc}"
        m["seconds_per_frame"] = float(np.mean(slam.seconds)) if slam.seconds else None
        out["backends"][name] = m
    return out


def _write_outputs(state: RunState, summary: dict) -> None:
    run, backends, config = RunFolder(state.folder), state.backends, state.spec.output
    run.summary.write_text(json.dumps(summary, indent=2))
    if not state.stamps:
        return
    st = np.array(state.stamps)
    have, why_camera = camera_truth(state)
    if have.any():
        write_tum(run.trajectory(E.GROUND_TRUTH), st[have], np.stack([T for T in state.gt_poses if T is not None]))
    for name, slam in backends.items():
        write_tum(run.trajectory(name), st, slam.cameras())
    if not (config.plots and backends and len(st) >= 2):
        return
    try:
        _plots(state, why_camera)
    except Exception as exc:  # a figure must not cost the run its tables and recording
        log.error("the plots under %s failed (%s: %s); the tables, trajectories and recording are still written", run.plots, type(exc).__name__, exc)


def _plots(state: RunState, why_camera: str | None) -> None:
    run, backends = RunFolder(state.folder), state.backends
    from workbench import plots  # matplotlib only for runs that plot

    run.plots.mkdir(exist_ok=True)
    frames = np.array(state.frames_done)
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    run_err = {
        n: (running_average([nan(e.camera_rotation_deg) for e in es]), running_average([nan(e.camera_translation_m) for e in es]))
        for n, es in state.errors.items()
    }
    lm_err = {n: np.array([nan(e.landmark_m) for e in es]) for n, es in state.errors.items()}
    truth = (
        why_camera is None and state.anchored
    )  # the plots of what there is truth for (summary.json ground_truth says why the others are not drawn)
    if truth:
        plots.running_errors(run.plots / "camera_error_running_mean.png", frames, run_err)
    if state.dataset.gt_landmarks and state.anchored:
        plots.landmark_errors(run.plots / "landmark_error.png", frames, lm_err)
    gt = {E.GROUND_TRUTH: np.stack([T[:3, 3] for T in state.gt_poses if T is not None])} if truth else {}
    trajs = gt | {n: s.cameras()[:, :3, 3] for n, s in backends.items()}
    plots.top_view(run.plots / "top_view.png", trajs, state.dataset.gt_landmarks, {n: s.landmarks() for n, s in backends.items() if n != "odometry"})
