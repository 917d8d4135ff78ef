"""What one run carries from frame to frame (`RunState`) and where its time goes (`Stages`):
shared by the run (workbench.run.pipeline) and its summary (workbench.run.summarize)."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from workbench import recording
from workbench.analysis.tables import RunTables, TableWorker
from workbench.backend import Backend
from workbench.backend.params import Isam2Params
from workbench.core.records import FrameErrors, SkippedFrame, SwitchEvent
from workbench.datasets.base import Dataset
from workbench.datasets.bop.results import BopResultsStream
from workbench.frontends import Frontend
from workbench.frontends.detector.stage import DetectorStage
from workbench.run.spec import ResolvedSpec
from workbench.verify.stage import AppearanceStage


class Stages:
    """Seconds spent per stage (summary.json `stage_seconds`): where a run's time goes."""

    NAMES = ("dataset", "detector", "frontend", "verify", "icp", "backends", "recording", "tables")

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
    spec: ResolvedSpec
    folder: Path
    frontend: Frontend
    backends: dict[str, Backend]
    recorder: recording.Recorder | None
    recording_path: Path | None
    tables: RunTables
    table_worker: TableWorker | None  # the tables' thread (None: a run without tables)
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
    isam2: Isam2Params = field(default_factory=Isam2Params)  # the spec's, its smoother chosen for the dataset's length
    smoother_why: str | None = None  # why that smoother, where "auto" chose it
    errors: dict[str, list[FrameErrors]] = field(default_factory=dict)  # back end -> per frame
    skipped: list[SkippedFrame] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    final_switches: dict[str, list[SwitchEvent]] = field(default_factory=dict)
    appearance: AppearanceStage | None = None  # the appearance check (None: no model has a print)
    detector: DetectorStage | None = None  # boxes from the image (None: the dataset's own)
    interrupted: bool = False
    stopped: str | None = None
    wall: float = 0.0
    loop_started: float | None = None  # Unix seconds (RunSummary's)
    loop_ended: float | None = None
    stages: Stages = field(default_factory=Stages)

    def note(self, text: str, console: str) -> None:
        """A warning for the console (as `console` says it) and the recording's log."""
        tqdm.write(console)
        if self.recorder is not None:
            self.recorder.log_text(text, "WARN")
