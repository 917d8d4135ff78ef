"""Failure marks in a recording: per kind a count per frame (failures/<kind>, a time series the
default layout shows under the active branch) and one text-log entry per failure (log/failures, in the
Log view), both on the `frame` timeline. A run logs them at its end (the writer process gets a
`FailureMarks`); `python -m workbench.failures RUN --mark` rewrites a recording made before
that with them (`mark_recording`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from workbench.core import entities as E
from workbench.recording.messages import FailureMarks

FAILURE_COLORS = {  # none of them the active branch's green or the inactive grey: the browser test counts those
    "broken": (225, 30, 30),
    "missed": (150, 60, 210),
    "far": (250, 140, 0),
    "null": (30, 30, 30),
    "off_map": (30, 110, 235),
    "recovered": (0, 170, 170),
    "wandering": (150, 95, 45),
    "equivalent": (200, 200, 120),
    "switched": (225, 0, 180),
}
MARKS_CONTENT = [f"/{E.FAILURES}/**", f"/{E.FAILURE_LOG}/**"]  # what a run's marks occupy (dropped when marking again)


def log_failure_marks(rec, marks: FailureMarks) -> None:
    """The marks into an open RecordingStream `rec` (columns: no time state of `rec` changes)."""
    import rerun as rr

    frames = np.asarray(marks.frames, dtype=np.int64)
    for k, kind in enumerate(marks.kinds):
        rec.log(E.failures(kind), rr.SeriesLines(colors=[FAILURE_COLORS.get(kind, (0, 0, 0))], names=[kind], widths=[2.0]), static=True)
        rec.send_columns(
            E.failures(kind),
            indexes=[rr.TimeColumn("frame", sequence=frames)],
            columns=rr.Scalars.columns(scalars=marks.counts[:, k].astype(np.float64)),
        )
    by_entity: dict[str, list[tuple[int, str, str]]] = {}  # one entity per kind and object: a frame has one entry of each
    for frame, kind, obj, level, text in marks.entries:
        by_entity.setdefault(E.failure_log(kind, obj), []).append((frame, level, text))
    for entity, rows in by_entity.items():
        at, levels, texts = zip(*rows)
        rec.send_columns(
            entity, indexes=[rr.TimeColumn("frame", sequence=np.asarray(at, dtype=np.int64))], columns=rr.TextLog.columns(text=texts, level=levels)
        )


def mark_recording(path: Path, marks: FailureMarks, blueprint) -> None:
    """Rewrite the recording at `path` with `marks` (any earlier marks replaced) and `blueprint`
    (a layout that shows them): the same application and recording id, every other chunk as it
    was. Written beside it and moved over it only once complete: a failure leaves it untouched."""
    import rerun as rr
    from rerun.chunk import RrdReader

    path = Path(path)
    reader = RrdReader(path)
    entry = reader.recordings()[0]
    tmp = path.with_name(f".{path.name}.marking")
    rec = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id, send_properties=False)
    try:
        rec.save(str(tmp))
        rec.send_chunks(reader.stream().drop(content=MARKS_CONTENT))
        rec.send_blueprint(blueprint)
        log_failure_marks(rec, marks)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
