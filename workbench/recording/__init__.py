"""The Rerun recording (.rrd): its blueprint (`blueprint`), the messages the run sends (`messages`),
the run's side (`recorder`), the writer process that logs them (`writer`) and the failure marks (`marks`).

The run hands each frame's `FrameResult` to `Recorder.log_frame`, which turns it into plain arrays
and sends them to a writer process; all Rerun work (archetypes, encoding, JPEG/PNG) happens
there, off the run's critical path. Transforms and scalars are buffered in the writer and sent
as columns (`send_columns`, one call per entity for many frames); what does not change between
frames (a static object's pose, a hypothesis's colour) is logged when it changes only.

Timelines: `frame` (sequence) and `time` (the dataset's timestamps, where it has them).
Entity paths and the entity tree: `workbench.core.entities`.
"""

from __future__ import annotations

from workbench.recording.blueprint import ACTIVE, APP_ID, BEFORE_ICP, ERROR_SERIES, INACTIVE, ErrorSeries, blueprint, recording_eye
from workbench.recording.marks import FAILURE_COLORS, log_failure_marks, mark_recording
from workbench.recording.messages import (
    CloseMessage,
    FailureMarks,
    FinalMessage,
    FrameMessage,
    ModelLayout,
    RecordingLayout,
    StepMessage,
    TextMessage,
    layout_models,
)
from workbench.recording.recorder import Recorder
from workbench.recording.writer import SERVE_PORT, Optimizing, _open_stream, check_serve_address, optimize_recording

__all__ = [
    "ACTIVE",
    "APP_ID",
    "BEFORE_ICP",
    "ERROR_SERIES",
    "FAILURE_COLORS",
    "INACTIVE",
    "CloseMessage",
    "ErrorSeries",
    "FailureMarks",
    "FinalMessage",
    "FrameMessage",
    "ModelLayout",
    "RecordingLayout",
    "Recorder",
    "SERVE_PORT",
    "StepMessage",
    "TextMessage",
    "_open_stream",
    "blueprint",
    "check_serve_address",
    "layout_models",
    "log_failure_marks",
    "mark_recording",
    "optimize_recording",
    "Optimizing",
    "recording_eye",
]
