"""The comparison recording, compare.rrd: several runs over the same frames in one Rerun recording.

Each run's entities sit under its own root, run/<label>/… (`workbench.core.entities.run_root`), on the
shared `frame` (and `time`) timeline: one viewer shows every run at the same frame. A run's chunks are
copied from its recording.rrd as they are (every component, timeline and static datum; only the
entity path changes) through Rerun's native chunk pipeline, never decoded in Python; the copied
recording's own blueprint and recording properties are left out. A run without a recording shows its
error series (frames.parquet) and its front end's hypotheses (hypotheses.parquet) from its tables.

The blueprint (`comparison_blueprint`) puts the runs' image views side by side, their 3D views below,
then one plot per error quantity overlaying the runs' focus back end (max-mixture where present), one
colour per run, on the `frame` timeline at the frame where the runs differ most (`differ_most_frame`).
Why one recording: Rerun 0.41 cannot sync the timelines of two recordings.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.backend.builtins import MAX_MIXTURE
from workbench.core import entities as E
from workbench.core.errors import InputError, OutputError, RunFolderError
from workbench.core.layout import WRITTEN_BY, RunFolder, one_line, read_table
from workbench.core.records import POSE_COLUMNS
from workbench.recording import ERROR_SERIES, recording_eye

APP_ID = "workbench-compare"  # not the runs' "workbench": the viewer keeps one default blueprint per application
FILE_NAME = "compare.rrd"
FOCUS = MAX_MIXTURE
# apart from the back ends' colours, the ground truth's and the hypotheses' green / grey (workbench.recording)
RUN_COLORS = ((255, 215, 0), (255, 40, 220), (150, 200, 255), (190, 255, 0))
OPEN_BY = "camera_translation_m"  # the quantity whose spread across runs picks the opening frame
PROPERTIES = "/__properties/**"  # the source recording's own properties (start time): not the comparison's
TOOL = "python -m workbench.compare --recording"


@dataclass(frozen=True)
class RunSource:
    """One run of the comparison: where its entities come from."""

    label: str
    folder: Path
    recording: Path | None  # None: from its tables
    backends: tuple[str, ...]

    @property
    def focus(self) -> str | None:
        return focus_of(self.backends)


def focus_of(backends: Sequence[str]) -> str | None:
    """The back end a run shows in 3D and in the overlaid plots: max-mixture where present, else its first."""
    return FOCUS if FOCUS in backends else (backends[0] if backends else None)


def run_colors(labels: Sequence[str], colors: Mapping[str, tuple[int, int, int]] | None = None) -> dict[str, tuple[int, int, int]]:
    """Each run's colour: `colors` where given, else the palette in order."""
    given = dict(colors or {})
    return {label: tuple(given.get(label, RUN_COLORS[i % len(RUN_COLORS)])) for i, label in enumerate(labels)}


def write_comparison_recording(
    runs: list[tuple[str, Path]], out: Path, open_frame: int | None = None, colors: dict[str, tuple[int, int, int]] | None = None
) -> Path:
    """Write the comparison recording of `runs` ((label, run folder), in display order) to `out`
    (a path ending .rrd, else a folder: OUT/compare.rrd); returns its path. open_frame: where the
    viewer opens (default: `differ_most_frame`). colors: label -> RGB (default: RUN_COLORS in
    order). The file appears whole or not at all; RunFolderError / InputError name the run or label
    at fault, OutputError the path that cannot be written."""
    import rerun as rr

    sources = [open_run(label, folder) for label, folder in _checked(runs)]
    labels = [s.label for s in sources]
    colors = run_colors(labels, colors)
    if open_frame is None:
        open_frame = differ_most_frame(sources)
    readers = {s.label: _reader(s.recording) for s in sources if s.recording is not None}  # opened once: ~8 ms each
    eyes = {label: recording_eye(reader) for label, reader in readers.items()}
    blueprint = comparison_blueprint(labels, {s.label: s.backends for s in sources}, open_frame, colors, eyes)
    path = _output_path(Path(out))
    tmp = path.with_name(f".{path.stem}.writing.rrd")
    rec = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
    try:
        rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(f"compare: {', '.join(labels)}")
        for s in sources:
            if s.recording is not None:
                _copy_recording(rec, s, readers[s.label])
            else:
                _log_tables(rec, s, colors[s.label])
        rec.flush()
        rec.disconnect()
        tmp.replace(path)  # atomic: a reader sees a whole recording or none
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    return path


def _output_path(out: Path) -> Path:
    path = out if out.suffix == ".rrd" else out / FILE_NAME
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path.parent}: cannot write the comparison recording there ({one_line(exc)}); write it somewhere else") from None
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give the comparison recording a file name ending .rrd, or a folder to put {FILE_NAME} in")
    return path


def _checked(runs: list[tuple[str, Path]]) -> list[tuple[str, Path]]:
    """The runs, their labels usable as one entity path part each and distinct."""
    runs = [(str(label), Path(folder)) for label, folder in runs]
    if not runs:
        raise InputError(f"{TOOL}: no runs to compare; give at least one run folder")
    seen: set[str] = set()
    for label, folder in runs:
        why = E.bad_run_label(label)
        if why:
            raise InputError(f"run label {label!r} (of {folder}): {why}")
        if label in seen:
            raise InputError(f"run label {label!r} is given twice (the second for {folder}): give each run its own label")
        seen.add(label)
    return runs


def open_run(label: str, folder: Path) -> RunSource:
    """Where a run's entities come from: its recording.rrd, else its tables (frames.parquet)."""
    run = RunFolder(folder)
    if not run.root.is_dir():
        raise RunFolderError(f"{folder}: no such folder; give {TOOL} run folders written by {WRITTEN_BY}")
    if run.recording.is_file():
        if run.frames.is_file():
            return RunSource(label, run.root, run.recording, _table_backends(run))
        return RunSource(label, run.root, run.recording, _recording_backends(run.recording))
    if run.frames.is_file():
        return RunSource(label, run.root, None, _table_backends(run))
    raise RunFolderError(
        f"{folder}: neither recording.rrd nor frames.parquet in it, so there is nothing of run {label!r} to show; "
        f"give {TOOL} a folder written by {WRITTEN_BY} (with its recording or its tables)"
    )


def _table_backends(run: RunFolder) -> tuple[str, ...]:
    frames = read_table(run.frames, need=("frame", "backend"))
    return tuple(frames["backend"].unique(maintain_order=True).to_list())


def _recording_backends(path: Path) -> tuple[str, ...]:
    """The back ends with error series in a recording (read from its manifest, not its data)."""
    prefix = "/" + E.errors(OPEN_BY) + "/"
    with _reading(path):
        entities = _reader(path).store().schema().entity_paths()
    return tuple(sorted(e[len(prefix) :] for e in entities if e.startswith(prefix)))


@contextlib.contextmanager
def _reading(path: Path):
    """Reading the recording at path: Rerun's errors become a RunFolderError naming it."""
    try:
        yield
    except (OSError, ValueError, RuntimeError) as exc:
        raise RunFolderError(
            f"{path}: not a readable Rerun recording ({one_line(exc)}); run {WRITTEN_BY} again to write it "
            "(or remove it: the run then shows from its tables)"
        ) from None


def _reader(path: Path):
    from rerun.chunk import RrdReader

    with _reading(path):
        return RrdReader(path)


def _copy_recording(rec, src: RunSource, reader) -> None:
    """Every chunk of the run's recording (reader: its RrdReader), under its root: Rerun's native
    pipeline streams them from file to file; only the entity path changes (a Python call per chunk)."""
    prefix = "/" + E.run_root(src.label)

    def moved(chunk):
        p = chunk.entity_path
        return chunk.with_entity_path(prefix if p == "/" else prefix + p)

    with _reading(src.recording):
        rec.send_chunks(reader.stream().drop(content=PROPERTIES).map(moved))


def differ_most_frame(sources: Sequence[RunSource], key: str = OPEN_BY) -> int | None:
    """The first frame where the runs' focus back ends' `key` error (an ERROR_SERIES key) differs
    most between runs (max - min over the frames all runs have); None with fewer than two runs."""
    if len(sources) < 2:
        return None
    series = [error_series(s, key) for s in sources]
    frames = sorted(set.intersection(*(set(d) for d in series)))
    if not frames:
        return None
    values = np.array([[d[f] for f in frames] for d in series])
    return frames[int(np.argmax(values.max(axis=0) - values.min(axis=0)))]


def error_series(src: RunSource, key: str) -> dict[int, float]:
    """frame -> the focus back end's `key` error (finite values only), from the tables where the run has them."""
    if src.focus is None:
        return {}
    run = RunFolder(src.folder)
    if run.frames.is_file():
        import polars as pl

        t = read_table(run.frames, need=("frame", "backend", key)).filter(pl.col("backend") == src.focus)
        pairs = zip(t["frame"].to_list(), t[key].to_list())
    else:
        entity = "/" + E.errors(key, src.focus)
        with _reading(src.recording):
            chunks = _reader(src.recording).store().stream().filter(content=entity).to_chunks()
        pairs = []
        for chunk in chunks:
            b = chunk.to_record_batch()
            if "frame" in b.schema.names and "Scalars:scalars" in b.schema.names:
                pairs += [(f, v[0] if v else None) for f, v in zip(b.column("frame").to_pylist(), b.column("Scalars:scalars").to_pylist())]
    return {int(f): float(v) for f, v in pairs if f is not None and v is not None and np.isfinite(v)}


def comparison_blueprint(
    labels: Sequence[str],
    backends: Mapping[str, Sequence[str]] | Sequence[str],
    open_frame: int | None = None,
    colors: Mapping[str, tuple[int, int, int]] | None = None,
    eyes: Mapping | None = None,
):
    """The runs' image views side by side, their 3D views (each its focus back end; the others and
    the depth cloud hidden, one click shows them) side by side, one plot per error quantity
    overlaying the runs' focus back ends, one colour per run. backends: label -> that run's back
    ends, or one list for all. eyes: label -> rrb.EyeControls3D of its 3D view."""
    import rerun as rr
    import rerun.blueprint as rrb

    per_run = {label: tuple(backends[label] if isinstance(backends, Mapping) else backends) for label in labels}
    colors = run_colors(labels, colors)
    eyes = eyes or {}
    images, views = [], []
    for label in labels:
        focus = focus_of(per_run[label])
        hidden = {E.in_run(label, E.DEPTH): rrb.EntityBehavior(visible=False)}
        hidden |= {E.in_run(label, E.root(b)): rrb.EntityBehavior(visible=False) for b in per_run[label] if b != focus}
        images.append(rrb.Spatial2DView(name=f"{label}: image + hypotheses", origin=E.in_run(label, E.IMAGE)))
        views.append(
            rrb.Spatial3DView(
                name=f"{label}: 3D, {focus or 'no back end'}", origin=E.in_run(label, E.WORLD), overrides=hidden, eye_controls=eyes.get(label)
            )
        )
    plots = []
    for series in ERROR_SERIES:
        lines = {E.in_run(label, E.errors(series.key, focus_of(per_run[label]))): label for label in labels if focus_of(per_run[label])}
        overrides = {
            ent: rr.SeriesLines.from_fields(colors=[colors[label]], names=[f"{label}: {focus_of(per_run[label])}"], widths=[2.0])
            for ent, label in lines.items()
        }
        plots.append(rrb.TimeSeriesView(name=series.title, origin="/", contents=[f"+ /{ent}" for ent in lines], overrides=overrides))
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*images), rrb.Horizontal(*views), rrb.Horizontal(*plots), row_shares=[3, 4, 2]),
        _time_panel(open_frame),
        collapse_panels=True,
    )


def _time_panel(open_frame: int | None):
    """The `frame` timeline at open_frame. Rerun 0.41's blueprint cannot place the time cursor (a
    paused viewer opens at the first frame), so the viewer opens playing a one-frame loop selection
    at open_frame: playback jumps into it and stays there (press pause, then step or clear the
    selection). fps: fast enough to get there in about a second. None: paused at the start."""
    import rerun.blueprint as rrb
    from rerun.blueprint.components import AbsoluteTimeRange

    if open_frame is None:
        return rrb.TimePanel(timeline="frame", play_state="paused", state="collapsed")
    return rrb.TimePanel(
        timeline="frame",
        play_state="playing",
        loop_mode="selection",
        time_selection=AbsoluteTimeRange(min=int(open_frame), max=int(open_frame)),
        fps=max(30.0, float(open_frame)),
        state="collapsed",
    )


# -- a run without a recording: from its tables --------------------------------------------------------
def _log_tables(rec, src: RunSource, color: tuple[int, int, int]) -> None:
    """The run's error series per back end and its front end's hypotheses, as columns (one
    send_columns per entity); the hypotheses are placed by the ground-truth camera where the run
    wrote its trajectory."""
    import polars as pl
    import rerun as rr

    from workbench.backend import color_of

    run = RunFolder(src.folder)
    frames = read_table(run.frames, need=("frame", "backend", "timestamp", *(s.key for s in ERROR_SERIES)))
    rec.log(E.in_run(src.label, E.WORLD), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for b in src.backends:
        rows = frames.filter(pl.col("backend") == b).sort("frame")
        for series in ERROR_SERIES:
            col = series.key  # frames.parquet's column of that series
            r = rows.filter(pl.col(col).is_not_null() & pl.col(col).is_finite())
            if r.height == 0:
                continue
            ent = E.in_run(src.label, E.errors(series.key, b))
            rec.log(ent, rr.SeriesLines(colors=[color_of(b)], names=[b], widths=[1.5]), static=True)
            rec.send_columns(ent, indexes=_index(r), columns=rr.Scalars.columns(scalars=r[col].to_numpy().astype(np.float64)))
    per_frame = frames.group_by("frame", maintain_order=True).agg(pl.col("timestamp").first()).sort("frame")
    _log_camera(rec, src, run, per_frame)
    if run.hypotheses.is_file():
        _log_hypotheses(rec, src, read_table(run.hypotheses, need=("frame", "object", "hypothesis", *POSE_COLUMNS)), per_frame, color)


def _index(rows) -> list:
    """The `frame` timeline of these table rows, and `time` where every row has a timestamp."""
    import rerun as rr

    idx = [rr.TimeColumn("frame", sequence=rows["frame"].to_numpy())]
    if rows["timestamp"].null_count() == 0:
        idx.append(rr.TimeColumn("time", duration=rows["timestamp"].to_numpy().astype(np.float64)))
    return idx


def _log_camera(rec, src: RunSource, run: RunFolder, per_frame) -> None:
    """The ground-truth camera from trajectories/ground_truth.tum (one pose per frame, in frame order)."""
    import rerun as rr

    from workbench.datasets.base import DatasetError
    from workbench.datasets.tum import read_tum

    path = run.trajectory(E.GROUND_TRUTH)
    try:
        _, poses = read_tum(path) if path.is_file() else (None, None)
    except DatasetError:
        poses = None
    if poses is None or len(poses) != per_frame.height:
        why = "is missing" if not path.is_file() else "does not hold one pose per frame"
        rec.log(
            E.in_run(src.label, E.LOG),
            rr.TextLog(f"{path} {why}: the front end's hypotheses are drawn in the camera frame, at the world origin", level="WARN"),
            static=True,
        )
        return
    rec.send_columns(
        E.in_run(src.label, E.GT_CAMERA),
        indexes=_index(per_frame),
        columns=rr.Transform3D.columns(translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3]),
    )


def _log_hypotheses(rec, src: RunSource, hyps, per_frame, color: tuple[int, int, int]) -> None:
    """Each object's hypotheses as points at their positions (camera frame), one batch per frame;
    a frame without the object an empty batch (so that the last one does not linger)."""
    import polars as pl
    import rerun as rr

    for obj in sorted(hyps["object"].unique().to_list()):
        h = hyps.filter((pl.col("object") == obj) & pl.col("frame").is_in(per_frame["frame"].implode())).sort(["frame", "hypothesis"])
        counts = dict(h.group_by("frame").len().iter_rows())
        lengths = np.array([counts.get(f, 0) for f in per_frame["frame"].to_list()])
        positions = h.select("tx", "ty", "tz").to_numpy().astype(np.float32)
        ent = f"{E.in_run(src.label, E.FRONTEND_HYPOTHESES)}/{obj}"
        rec.log(ent, rr.Points3D.from_fields(colors=[color], radii=rr.Radius.ui_points(3.0), labels=[obj], show_labels=False), static=True)
        rec.send_columns(ent, indexes=_index(per_frame), columns=rr.Points3D.columns(positions=positions).partition(lengths))
