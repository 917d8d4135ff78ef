"""A finished run's RunSummary (workbench.core.summary, summary.json): what ran, its counts and
settings, the ground truth it had (and why a metric is absent), each back end's metrics."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.core.metrics import landmark_summary, trajectory_metrics
from workbench.core.summary import (
    CAMERA_METRICS,
    HYPOTHESIS_ERRORS,
    LANDMARK_METRICS,
    BackendMetrics,
    GroundTruth,
    RunSummary,
    SkippedFrames,
    Smoother,
)
from workbench.run.runstate import RunState
from workbench.run.spec import options_record

log = logging.getLogger("workbench")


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


def truth_summary(state: RunState, have: np.ndarray, why_camera: str | None) -> GroundTruth:
    """The summary's `ground_truth` (`have`, `why_camera`: camera_truth's): how many frames had it, and each absent metric with the reason."""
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
    absent |= {f"back end {n}": why for n, why in state.left_out.items()}
    return GroundTruth(int(have.sum()), state.object_truth_frames, ALIGNED if aligned else None, absent)


def model_appearance(models: dict) -> dict:
    """How many of the run's models carry their print, and why a texture that one names was not used."""
    kinds = [m.appearance.kind if m.appearance is not None else None for m in models.values()]
    return {
        "textured": kinds.count("texture"),
        "vertex_colours": kinds.count("vertex colours"),
        "untextured": kinds.count(None),
        "texture_problems": {n: m.appearance_problem for n, m in models.items() if m.appearance_problem},
    }


def run_summary(state: RunState) -> RunSummary:
    """The summary of a finished (or stopped) run."""
    ds, spec = state.dataset, state.spec
    weights = getattr(spec.frontend_options, "weights", None)  # a network's checkpoint (MHPE's --weights)
    have, why_camera = camera_truth(state)
    fe = state.frontend
    described = fe.describe()
    return RunSummary(
        dataset=ds.name,
        frames=len(state.frames_done),
        seed=spec.seed,
        object_scale=float(ds.object_scale),
        frontend=fe.name,
        icp=spec.icp is not None,
        smoother=Smoother(
            state.isam2.smoother, state.isam2.lag if state.isam2.smoother == "fixed-lag" else None, state.isam2.keyframe_every, state.smoother_why
        ),
        weights=str(weights) if isinstance(weights, Path) else None,
        frontend_model=described,
        # what a front end read from a file and dropped (its describe()'s "counts"): the one thing the summary reads of a front end beyond the protocol
        hypotheses_file=described.get("counts") if isinstance(described, dict) else None,
        odometry_source=ds.odometry_source,
        odometry=ds.odometry_summary(),
        interrupted=state.interrupted,
        stopped=state.stopped,
        loop_started=state.loop_started,
        loop_ended=state.loop_ended,
        wall_seconds=state.wall,  # the frame loop's; stage_seconds splits it (other: the loop's own bookkeeping, the progress bar)
        stage_seconds=state.stages.seconds
        | {"other": max(0.0, state.wall - sum(state.stages.seconds.values()))}
        | ({"tables_thread": state.table_worker.seconds} if state.table_worker is not None else {}),  # beside the loop, not in wall_seconds' split
        skipped_frames=SkippedFrames(len(state.skipped), [str(s) for s in state.skipped]),
        warnings=state.warnings,
        hypotheses_dropped=state.dropped,
        numerical_faults={n: s.faults for n, s in state.backends.items() if s.faults},
        models=model_appearance(ds.models) | ({"appearance_check": state.appearance.describe()} if state.appearance is not None else {}),
        detector=state.detector.describe() if state.detector is not None else None,
        options=options_record(spec),
        ground_truth=truth_summary(state, have, why_camera),
        backends=_backend_metrics(state, have, why_camera),
    )


def _backend_metrics(state: RunState, have: np.ndarray, why_camera: str | None) -> dict[str, BackendMetrics]:
    """Each back end's metrics on the frames with the truth (None where there is none)."""
    ds = state.dataset
    camera = why_camera is None
    if camera:  # the true cameras and their stamps, stacked once for every back end
        gt, stamps = np.stack([T for T in state.gt_poses if T is not None]), np.array(state.stamps)[have]
    out = {}
    for name, slam in state.backends.items():
        m = BackendMetrics()
        try:
            if camera:
                m.update(trajectory_metrics(stamps, slam.cameras()[have], gt, align=not have[0]))
            if state.anchored:
                m.update(landmark_summary(slam.landmarks(), ds.gt_landmarks, ds.models))
        except Exception as exc:  # a metric must not cost the run its other outputs
            log.error("%s: metrics failed (%s: %s); the trajectories are still written", name, type(exc).__name__, exc)
            m.error = f"{type(exc).__name__}: {exc}"
        m.seconds_per_frame = float(np.mean(slam.seconds)) if slam.seconds else None
        out[name] = m
    return out
