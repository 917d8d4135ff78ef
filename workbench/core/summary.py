"""summary.json, typed: `RunSummary` (what ran, its counts and settings, the ground truth it had and
why a metric is absent) with one `BackendMetrics` per back end. The metric names are the fields of
`BackendMetrics`, defined here only; `write_summary` / `read_summary` are the one pair that writes and
reads the file (workbench.run.summarize makes a RunSummary from a finished run). Light: no numpy."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from workbench.core.errors import RunFolderError
from workbench.core.layout import WRITTEN_BY, one_line


def _metric(label: str, needs: str | None = None) -> Any:
    return field(default=None, metadata={"label": label, "needs": needs})


@dataclass
class BackendMetrics:
    """One back end's metrics (None: absent; RunSummary.ground_truth.absent says why)."""

    ape_translation_rmse_m: float | None = _metric("APE t (m)", "camera")
    ape_rotation_mean_deg: float | None = _metric("APE R (deg)", "camera")
    rpe_translation_rmse_m: float | None = _metric("RPE t (m)", "camera")
    landmark_translation_mean_m: float | None = _metric("lm t (m)", "landmarks")
    landmark_chordal_mean: float | None = _metric("lm chordal", "landmarks")
    landmark_chordal_sym_mean: float | None = _metric("lm sym", "landmarks")
    seconds_per_frame: float | None = _metric("s/frame")
    error: str | None = None  # why its metrics could not be computed (the run's other outputs are written)

    def values(self) -> dict[str, float | None]:
        """The metrics by name (METRICS order)."""
        return {k: getattr(self, k) for k in METRICS}

    def update(self, values: Mapping[str, float | None]) -> None:
        """Set metrics by name (a metric function's dict); a name that is not a metric is a KeyError."""
        for k, v in values.items():
            if k not in METRICS:
                raise KeyError(f"{k!r} is not a metric of BackendMetrics ({', '.join(METRICS)})")
            setattr(self, k, v)


_FIELDS = [f for f in dataclasses.fields(BackendMetrics) if "label" in f.metadata]
METRICS = tuple(f.name for f in _FIELDS)  # every printout's order
METRIC_LABELS = {f.name: f.metadata["label"] for f in _FIELDS}
CAMERA_METRICS = tuple(f.name for f in _FIELDS if f.metadata["needs"] == "camera")  # need the ground-truth camera
LANDMARK_METRICS = tuple(f.name for f in _FIELDS if f.metadata["needs"] == "landmarks")  # need the true objects in the world
# what differs between two runs of the same spec (the clock): RunSummary's fields and BackendMetrics'
TIMING_FIELDS = ("wall_seconds", "loop_started", "loop_ended", "stage_seconds", "seconds_per_frame")
HYPOTHESIS_ERRORS = "hypothesis errors"  # ground_truth.absent's key of the tables' truth columns


@dataclass
class GroundTruth:
    camera_frames: int = 0  # frames with a ground-truth camera pose
    object_frames: int = 0  # frames with ground-truth object poses
    aligned: str | None = None  # why the estimates were aligned to the truth before APE / RPE (None: they were not)
    absent: dict[str, str] = field(default_factory=dict)  # metric (or "hypothesis errors", "back end NAME") -> why it is absent


@dataclass
class Smoother:
    kind: str = "isam2"  # the smoother the iSAM2 back ends used
    lag_seconds: float | None = None
    keyframe_every: int = 1
    chosen: str | None = None  # why that one, where --smoother auto chose it (e.g. "auto: 3,100 frames > 1,000")


@dataclass
class SkippedFrames:
    count: int = 0
    reasons: list[str] = field(default_factory=list)


@dataclass
class RunSummary:
    dataset: str = ""
    frames: int = 0  # frames run
    seed: int = 0
    object_scale: float = 1.0
    frontend: str | None = None
    icp: bool = False
    smoother: Smoother = field(default_factory=Smoother)
    weights: str | None = None  # the network's checkpoint, where the front end has one
    frontend_model: dict | None = None  # the front end's describe()
    hypotheses_file: dict | None = None  # what a front end read from a file and dropped
    odometry_source: str | None = None
    odometry: dict | None = None
    interrupted: bool = False
    stopped: str | None = None
    wall_seconds: float | None = None  # the frame loop's
    loop_started: float | None = None  # when the frame loop began and ended, Unix seconds: a launcher's
    loop_ended: float | None = None  # start-up (to loop_started) and finish (from loop_ended to exit)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    skipped_frames: SkippedFrames = field(default_factory=SkippedFrames)
    warnings: list = field(default_factory=list)
    hypotheses_dropped: dict[str, int] = field(default_factory=dict)
    numerical_faults: dict = field(default_factory=dict)
    # appearance: {"textured", "vertex_colours", "untextured": counts, "texture_problems": {model: why}, "appearance_check": what it scored}
    models: dict = field(default_factory=dict)
    detector: dict | None = None  # where a detector gave the boxes: its file, threshold, classes, frames, boxes kept
    options: dict = field(default_factory=dict)  # what the run was asked to do (workbench.run.spec.options_record)
    ground_truth: GroundTruth = field(default_factory=GroundTruth)
    backends: dict[str, BackendMetrics] = field(default_factory=dict)
    recording_incomplete: str | None = None  # why the recording is incomplete (None: it is whole)

    @property
    def length(self) -> int:
        """The frames the dataset had up to where the run ended (a skipped frame keeps its index)."""
        return self.frames + self.skipped_frames.count


_NESTED = {"smoother": Smoother, "skipped_frames": SkippedFrames, "ground_truth": GroundTruth}


def summary_json(s: RunSummary) -> dict:
    """The summary as summary.json holds it (a JSON object; `recording_incomplete` only where set)."""
    out = dataclasses.asdict(s)
    if out["recording_incomplete"] is None:
        del out["recording_incomplete"]
    for m in out["backends"].values():
        if m["error"] is None:
            del m["error"]
    return out


def write_summary(path: Path, s: RunSummary) -> None:
    Path(path).write_text(json.dumps(summary_json(s), indent=2))


def summary_from_json(d: dict) -> RunSummary:
    """A RunSummary from summary.json's object (keys it does not know, from another version, are ignored)."""
    known = {f.name for f in dataclasses.fields(RunSummary)}
    kw = {k: v for k, v in d.items() if k in known}
    for key, cls in _NESTED.items():
        if isinstance(kw.get(key), dict):
            names = {f.name for f in dataclasses.fields(cls)}
            kw[key] = cls(**{k: v for k, v in kw[key].items() if k in names})
    ran = kw.get("backends") or {}
    if isinstance(ran, list):  # a back end list without metrics
        ran = dict.fromkeys(ran, {})
    names = {f.name for f in dataclasses.fields(BackendMetrics)}
    kw["backends"] = {n: BackendMetrics(**{k: v for k, v in (m or {}).items() if k in names}) for n, m in ran.items()}
    return RunSummary(**kw)


def read_summary(path: Path) -> RunSummary:
    """summary.json; RunFolderError where it cannot be read or is not a run summary."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise RunFolderError(f"{path}: not a readable run summary ({one_line(exc)}); run {WRITTEN_BY} again to write it") from None
    if not isinstance(d, dict):
        raise RunFolderError(f"{path}: not a run summary (a JSON {type(d).__name__}, not an object); run {WRITTEN_BY} again to write it")
    try:
        s = summary_from_json(d)
    except (TypeError, AttributeError, ValueError) as exc:
        raise RunFolderError(f"{path}: not a run summary ({type(exc).__name__}: {one_line(exc)}); run {WRITTEN_BY} again to write it") from None
    if isinstance(s.object_scale, bool) or not isinstance(s.object_scale, (int, float)) or not s.object_scale > 0:
        raise RunFolderError(f"{path}: object_scale {s.object_scale!r} is not a number > 0; run {WRITTEN_BY} again to write it")
    return s
