"""One run: dataset -> front end -> back ends (side by side) -> metrics, run folder, recording.

The run folder's files are named in `workbench.core.layout`. `process` (the CLI), the tests and the
benchmarks all call `run()`; a frame's results travel as one `FrameResult` that the tables and the
recorder read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from workbench import recording
from workbench.analysis.tables import DETECTION_SCHEMA, Rows, RunTables, TableWorker, write_tables
from workbench.backend import BACKENDS, TRAJECTORY_COLORS, Backend, BackendParams, color_of
from workbench.backend.archive import ObservationArchive
from workbench.backend.builtins import MAX_MIXTURE, ODOMETRY
from workbench.backend.params import Isam2Params
from workbench.backend.strategies import make_backend
from workbench.core import entities as E
from workbench.core import runlock
from workbench.core.errors import OutputError
from workbench.core.layout import RunFolder
from workbench.core.metrics import (
    frame_errors,
    running_average,
)
from workbench.core.options import SpecError
from workbench.core.records import (
    Frame,
    FrameErrors,
    FrameResult,
    SkippedFrame,
)
from workbench.core.summary import RunSummary, write_summary
from workbench.datasets import open_dataset
from workbench.datasets.base import Dataset, OdometryNoise
from workbench.datasets.bop.results import (
    BopResultsStream,
    bop_obj_ids,
    bop_result_rows,
)
from workbench.datasets.tum import write_tum
from workbench.frontends import FRONTENDS, Frontend
from workbench.frontends.detector.stage import detector_for
from workbench.run.outputs import OutputGuard, check_output_folder, is_disk_full
from workbench.run.refine import refine_frame
from workbench.run.runstate import RunState
from workbench.run.screening import screen_hypotheses
from workbench.run.spec import DatasetSpec, ResolvedSpec, RunSpec, resolve, validate
from workbench.run.summarize import camera_truth, model_appearance, run_summary
from workbench.verify.stage import AppearanceStage

log = logging.getLogger("workbench")


@dataclass
class RunResult:
    folder: Path | None  # None: a run without outputs (OutputSpec.none())
    summary: RunSummary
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


def make_frontend(dataset: Dataset, spec: ResolvedSpec) -> Frontend:
    """The spec's front end, built with its own options (or the spec's own front end object)."""
    if not isinstance(spec.frontend, str):
        return spec.frontend
    fe = FRONTENDS.get(spec.frontend)
    if fe.needs_truth and not dataset.has_object_truth and dataset.models:  # a sequence without objects needs no hypotheses
        raise SpecError(
            f"--frontend {spec.frontend}: it builds hypotheses from the ground-truth object poses, and {dataset.name} has none: "
            "run a network (--weights CKPT, trained with python -m workbench.train MODELS) or give hypotheses (--hypotheses FILE)"
        )
    return fe.make(dataset, spec.frontend_options, spec.seed)


def runnable_backends(dataset: Dataset, spec: ResolvedSpec) -> tuple[tuple[str, ...], dict[str, str]]:
    """The spec's back ends that can run on the dataset: one that chooses by the ground truth (the
    oracle) is left out of the default ones, with a note, where the dataset has no object truth, and
    refused where it was asked for. (names, {left out: why})."""
    names = spec.backends
    blind = [] if dataset.has_object_truth else [n for n in names if BACKENDS.get(n).needs_truth]
    if blind and spec.backends_asked:
        raise SpecError(f"--backend {blind[0]}: it chooses hypotheses by the ground-truth object poses, and {dataset.name} has none; run the others")
    why = f"left out: it chooses by the ground-truth object poses, which {dataset.name} has none of"
    return tuple(n for n in names if n not in blind), {n: why for n in blind}


def odometry_sigmas(dataset: Dataset, spec: ResolvedSpec) -> np.ndarray:
    """The odometry's per-frame sigmas the back ends assume: --odometry-sigmas, else the dataset's own."""
    given = spec.noise.odometry_sigmas
    return (OdometryNoise(*given) if given is not None else dataset.odometry_noise).sigmas()


def make_backends(dataset: Dataset, spec: ResolvedSpec, folder: Path, names: tuple[str, ...], isam2: Isam2Params) -> dict[str, Backend]:
    """Each of the back ends `names` with its own parameters (`isam2`: the spec's, its smoother chosen
    for the dataset's length); none where the dataset has no odometry."""
    if not dataset.has_odometry:
        if names:
            log.warning(
                "no odometry for %s: the back ends need --odometry FILE (or RGB-D frames for RGB-D odometry); recording the frames only", dataset.name
            )
        return {}
    out = {}
    sigmas = odometry_sigmas(dataset, spec)
    for name in names:
        archive = ObservationArchive(RunFolder(folder).archive(name), keep=spec.output.tables)  # fixed-lag: retired observations wait on disk
        params = BackendParams(noise=spec.noise, isam2=isam2)
        out[name] = make_backend(name, dataset.models, sigmas, params, spec.seed, options=spec.backend_options[name], archive=archive)
    return out


def _recorder(
    dataset: Dataset, spec: ResolvedSpec, folder: Path, backends: dict, lock: runlock.FolderLock
) -> tuple[recording.Recorder | None, Path | None]:
    out = spec.output
    if not out.record:
        return None, None
    path = Path(out.recording_path) if out.recording_path else RunFolder(folder).recording
    names = tuple(backends)
    layout = recording.RecordingLayout(
        backends=names,
        focus=MAX_MIXTURE if MAX_MIXTURE in backends else next(iter(backends), None),
        colors={n: color_of(n) for n in (*names, *TRAJECTORY_COLORS)},
        show_frontend=spec.icp is not None,
        objects=[T[:3, 3].tolist() for T in dataset.gt_landmarks.values()] or None,
        models=recording.layout_models(dataset.models),
        intrinsics=dataset.intrinsics,
        trajectory_every=out.trajectory_every,
        absent=absent_series(dataset),
        absolute_time=dataset.absolute_stamps,
        failures=out.tables,  # the failures are judged from the tables at the end
    )
    recorder = recording.Recorder(
        path, layout, out.connect_url, out.serve_bind if out.serve else None, in_process=out.record_in_process, hold=lock.inherit()
    )
    lock.note(writer=recorder.writer_pid)  # a new run refused while it finishes says whom it waits for
    return recorder, path


def absent_series(dataset: Dataset) -> dict[str, str]:
    """The recording's error plots that the dataset has no ground truth for, and why."""
    out: dict[str, str] = {}
    if not dataset.has_camera_truth:
        out |= dict.fromkeys(("camera_translation_m", "camera_rotation_deg"), f"{dataset.name} has no ground-truth camera poses")
    if not dataset.gt_landmarks:
        out["landmark_m"] = f"{dataset.name} has no ground-truth object poses in the world"
    return out


def _start(dataset: Dataset, spec: ResolvedSpec, say: Callable[[str], None], folder: Path, lock: runlock.FolderLock) -> RunState:
    stale = RunFolder(folder).parts
    if stale.is_dir():  # an earlier run into this folder that did not finish (the lock says it is gone): its parts would join this run's tables
        n = sum(f.is_file() for f in stale.rglob("*"))
        shutil.rmtree(stale)
        log.warning("%s: removed %d table parts left by an earlier run that did not finish", stale, n)
    names, left_out = runnable_backends(dataset, spec)
    for n, why in left_out.items():
        say(f"back end {n}: {why}")
    isam2, smoother_why = spec.isam2.for_length(len(dataset))
    if isam2.smoother == "fixed-lag" and smoother_why:
        say(f"smoother: fixed-lag over the last {isam2.lag:g} s ({smoother_why}; --smoother isam2 for full smoothing, the paper's, slower per frame)")
    frontend = make_frontend(dataset, spec)
    backends = make_backends(dataset, spec, folder, names, isam2)
    say(
        f"{dataset.name}: {len(dataset)} frames, front end: {frontend}{' + ICP' if spec.icp is not None else ''}, "
        f"back ends: {', '.join(names)} -> {folder}"
    )
    recorder, rec_path = _recorder(dataset, spec, folder, backends, lock)
    if recorder is not None:
        recorder.log_text(f"{dataset.name}: front end {frontend}, back ends {', '.join(backends) or 'none'}")
    detector, detector_why = detector_for(spec.detection, dataset.models, dataset.has_boxes)
    if detector is not None:
        say(f"boxes: the detector {detector.path} (score >= {detector.threshold:g}; {detector_why})")
    warnings = appearance_warnings(dataset.models)
    for w in warnings:
        say(f"warning: {w}")
    bop = BopResultsStream(RunFolder(folder).bop_results)
    tables = RunTables(dataset.models, dataset.intrinsics)
    if detector is not None:  # every detection, kept or not, into detections.parquet
        tables.detections = Rows(DETECTION_SCHEMA)
        detector.sink = tables.detections.append
    return RunState(
        dataset,
        spec,
        folder,
        frontend,
        backends,
        recorder,
        rec_path,
        tables,
        TableWorker(folder, tables, one_thread=isinstance(spec.frontend, str) and FRONTENDS.get(spec.frontend).threaded)
        if spec.output.tables
        else None,
        bop,
        bop_obj_ids(dataset),
        errors={b: [] for b in backends},
        left_out=left_out,
        isam2=isam2,
        smoother_why=smoother_why,
        warnings=warnings,
        detector=detector,
        appearance=AppearanceStage.for_models(dataset.models, (frontend.describe() or {}).get("weight_calibration"), spec.verify),
    )


def appearance_warnings(models: dict) -> list[str]:
    """One warning for the models whose texture could not be used (they render untextured; summary.json counts them)."""
    problems = model_appearance(models)["texture_problems"]
    if not problems:
        return []
    first = next(iter(problems.values()))
    return [
        f"{len(problems)} model(s) without their texture ({', '.join(list(problems)[:6])}{' ...' if len(problems) > 6 else ''}), rendered untextured: {first}"
    ]


def process_frame(state: RunState, frame: Frame) -> FrameResult:
    """One frame through the front end, ICP and every back end; errors computed once, here."""
    ds, spec = state.dataset, state.spec
    if state.first_pose is None:
        state.first_pose = frame.gt_camera_pose if frame.gt_camera_pose is not None else np.eye(4)
        state.anchored = frame.gt_camera_pose is not None
    K = frame.intrinsics or ds.intrinsics
    if state.detector is not None:
        with state.stages("detector"):
            frame.annotated, frame.detections = frame.detections, state.detector(frame)
    with state.stages("frontend"):
        raw = screen_hypotheses(state.frontend(frame), K, ds.models, state.dropped)
    hyps, icp = raw, None
    if spec.icp is not None:
        with state.stages("icp"):
            hyps, icp = refine_frame(ds, frame, raw, spec.icp)
    if state.appearance is not None:  # after ICP: the print told apart at the refined poses (top-weight ADD 46.0 -> 50.2 on the real frames)
        with state.stages("verify"):
            state.appearance(frame, hyps, K)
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


def run(spec: RunSpec | ResolvedSpec, announce: Callable[[str], None] | None = None, command: str | None = None) -> RunResult:
    """One run of `spec` (workbench.run.spec): the default front end chosen, the spec validated before
    any work, the dataset opened, every frame through the front end and back ends, the outputs
    written. `announce(line)` hears what runs (the CLI prints it; default: the log). Holds the run
    folder's lock (workbench.core.runlock) from before anything is read or removed until the last
    output is written: runlock.FolderInUse (an OutputError) if another run holds it."""
    say = announce or log.info
    spec = resolve(spec)
    validate(spec)
    with contextlib.ExitStack() as held:
        if spec.output.out is None:  # no outputs: the run's files live in a folder removed at the end
            scratch = Path(held.enter_context(tempfile.TemporaryDirectory(prefix="workbench-run-")))
            spec = dataclasses.replace(spec, output=dataclasses.replace(spec.output, out=scratch, name="run", record=False, plots=False))
            return dataclasses.replace(_run_spec(spec, say, command, held), folder=None)
        return _run_spec(spec, say, command, held)


def _run_spec(spec: ResolvedSpec, say: Callable[[str], None], command: str | None, held: contextlib.ExitStack) -> RunResult:
    out = spec.output.out
    assert out is not None  # `run` gives a run without one a scratch folder
    check_output_folder(out, "")  # the parent: before the dataset is opened
    lock = None
    if spec.output.name:  # the folder is known: locked before the dataset is even opened
        lock = _lock(held, out / spec.output.name, command)
    dataset = open_run_dataset(spec, say)
    name = spec.output.name or default_name(dataset, spec)
    if lock is None:  # named after the dataset: locked once that is open, before any frame is read
        lock = _lock(held, out / name, command)
    if spec.note:
        say(spec.note)
    return _run(dataset, spec, say, out / name, lock)


def _lock(held: contextlib.ExitStack, folder: Path, command: str | None) -> runlock.FolderLock:
    folder = check_output_folder(folder.parent, folder.name)
    return held.enter_context(runlock.hold_run(folder, command, advice="wait for it to finish, or choose another --name"))


def open_run_dataset(spec: ResolvedSpec, say: Callable[[str], None]) -> Dataset:
    """The spec's dataset, with RGB-D odometry where it has none of its own (and images to estimate it from)."""
    if not isinstance(spec.dataset, DatasetSpec):
        return spec.dataset
    if spec.dataset_error is not None:  # resolve recognised no format: the reason, now that the output folder is checked
        raise spec.dataset_error
    d = spec.dataset
    ds = open_dataset(d.source, dataclasses.replace(d.options, seed=spec.seed), format=d.format, format_options=d.format_options)
    if not ds.has_odometry and d.rgbd_odometry and d.options.images:
        from workbench.datasets.odometry import with_rgbd_odometry

        ds = with_rgbd_odometry(ds)
        say(f"odometry: none given for {ds.name}: frame-to-frame RGB-D odometry (open3d) from its frames; --odometry FILE to give one")
    if d.options.frames is not None and len(ds) < d.options.frames:
        say(f"note: --frames {d.options.frames}, but {ds.name} has {len(ds)} frames: running all {len(ds)}")
    return ds


def default_name(dataset: Dataset, spec: ResolvedSpec) -> str:
    builtin = isinstance(spec.dataset, DatasetSpec) and spec.dataset.is_builtin
    return dataset.name.replace("/", "-") + (f"-seed{spec.seed}" if builtin else "")


def _run(dataset: Dataset, spec: ResolvedSpec, say: Callable[[str], None], folder: Path, lock: runlock.FolderLock) -> RunResult:
    config = spec.output
    state = _start(dataset, spec, say, folder, lock)
    guard = OutputGuard(state.folder, state.recording_path)
    t_start = time.perf_counter()
    state.loop_started = time.time()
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
            try:
                if state.recorder is not None:
                    with state.stages("recording"):
                        state.recorder.log_frame(res)  # on its way to the file before the next frame starts: a killed run keeps it
                with state.stages("tables"):
                    if state.table_worker is not None:  # ADD-S of every hypothesis: costly, so in the tables' thread
                        state.table_worker.submit(res)
                    state.bop.add(
                        bop_result_rows(dataset.scene_id, item.image_id, [h for h in res.hypotheses if h.object in state.bop_ids], state.bop_ids)
                    )
            except OSError as exc:
                _stop_for(state, exc, item.index)
            state.stopped = state.stopped or guard.frame_done(state.table_worker.written() if state.table_worker is not None else [])
            if state.stopped:
                tqdm.write(f"stopping after frame {item.index}: {state.stopped}")
                break
            if intr.stop:
                state.interrupted = True
                break
    bar.close()
    state.wall = time.perf_counter() - t_start
    state.loop_ended = time.time()
    return _finish(state)


def _finish(state: RunState) -> RunResult:
    """Final estimates, summary, tables, trajectories, plots; close the recording."""
    state.bop.close()
    rec = state.recorder
    try:  # a back end's finish() or the summary that raises ends the run as a front end's error does: recording closed, the error raised
        for name, slam in state.backends.items():
            state.final_switches[name] = list(slam.finish() or [])
        if state.table_worker is not None:
            with state.stages("tables"):  # the frames still in the tables' thread
                _close_tables(state, state.table_worker)
        for name, events in state.final_switches.items():  # after the frames' switches: the tables' thread is done
            state.tables.add_switches(name, events)
        summary = run_summary(state)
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
    incomplete, optimizing, unoptimized = None, None, False
    if rec is not None:
        rec.log_final(
            {n: s.cameras()[:, :3, 3] for n, s in state.backends.items()}, {n: s.landmarks() for n, s in state.backends.items()}, state.final_switches
        )
        if state.spec.output.tables and rec.layout.focus in state.backends:
            _mark_failures(state, rec, rec.layout.focus)
        incomplete = rec.close()
        if incomplete:  # the tables and summary are complete; the recording is not, and the summary says so
            summary.recording_incomplete = incomplete
            write_summary(RunFolder(state.folder).summary, summary)
        elif state.stopped is None and state.recording_path is not None:
            optimizing = recording.Optimizing.start(state.recording_path)
            unoptimized = optimizing is None  # no `rerun` to run
    try:
        _write_plots(state)  # while `rrd optimize` runs: the plots do not read the recording
    except BaseException:
        if optimizing is not None:
            optimizing.cancel()
        raise
    if unoptimized or optimizing is not None and optimizing.wait() is None:
        log.warning("could not optimise %s (kept as written, larger)", state.recording_path)
    return RunResult(
        state.folder, summary, state.backends, state.frames_done, state.skipped, state.interrupted, state.stopped, incomplete, state.recording_path
    )


def _close_tables(state: RunState, worker: TableWorker) -> None:
    """Wait for the tables' thread; a full disk there stops the run as it would have in the loop."""
    try:
        worker.close()
    except OSError as exc:
        _stop_for(state, exc, None)  # the frames before it are in the tables


def _stop_for(state: RunState, exc: OSError, frame: int | None) -> None:
    """A frame's outputs could not be written (at `frame`, or where the tables' thread says): a
    full disk stops the run, which then writes what it can; anything else is an OutputError."""
    worker = state.table_worker
    at = worker.error[0] if worker is not None and worker.error is not None else frame
    if not is_disk_full(exc):
        raise OutputError(f"writing the outputs of frame {at} under {state.folder} failed ({exc.strerror or exc})") from None
    state.stopped = state.stopped or f"writing frame {at} failed: {exc.strerror or exc}"


def _mark_failures(state: RunState, rec: recording.Recorder, focus: str) -> None:
    """The focus back end's failures (workbench.analysis.failures, from the tables just written) on the recording's `frame` timeline."""
    from workbench.analysis import failures

    try:
        f = failures.read_failures(state.folder, focus)
        rec.log_failures(failures.failure_marks(f, state.frames_done))
    except Exception as exc:  # the marks must not cost the run its recording
        log.error(
            "the failure marks of %s could not be made (%s: %s); failures %s --mark adds them", state.folder, type(exc).__name__, exc, state.folder
        )


def _write_outputs(state: RunState, summary: RunSummary) -> None:
    run, backends = RunFolder(state.folder), state.backends
    write_summary(run.summary, summary)
    if not state.stamps:
        return
    st = np.array(state.stamps)
    have, _ = camera_truth(state)
    if have.any():
        write_tum(run.trajectory(E.GROUND_TRUTH), st[have], np.stack([T for T in state.gt_poses if T is not None]))
    for name, slam in backends.items():
        write_tum(run.trajectory(name), st, slam.cameras())


def _write_plots(state: RunState) -> None:
    if not (state.spec.output.plots and state.backends and len(state.stamps) >= 2):
        return
    try:
        _plots(state, camera_truth(state)[1])
    except Exception as exc:  # a figure must not cost the run its tables and recording
        plots = RunFolder(state.folder).plots
        log.error("the plots under %s failed (%s: %s); the tables, trajectories and recording are still written", plots, type(exc).__name__, exc)


def _plots(state: RunState, why_camera: str | None) -> None:
    run, backends = RunFolder(state.folder), state.backends
    from workbench.analysis import plots  # matplotlib only for runs that plot

    run.plots.mkdir(exist_ok=True)
    frames = np.array(state.frames_done)
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    run_err = {
        n: (
            running_average(np.array([nan(e.camera_rotation_deg) for e in es], dtype=float)),
            running_average(np.array([nan(e.camera_translation_m) for e in es], dtype=float)),
        )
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
    plots.top_view(run.plots / "top_view.png", trajs, state.dataset.gt_landmarks, {n: s.landmarks() for n, s in backends.items() if n != ODOMETRY})
