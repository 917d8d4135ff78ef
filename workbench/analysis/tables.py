"""Per-hypothesis and per-frame tables (polars -> parquet) for notebooks; file names in `workbench.core.layout`.

annotations.parquet: every (frame, object) with ground truth and a detection, whether the front end
  gave it hypotheses (a miss counts as a failure in evaluation), whether it is scored with ADD-S,
  its true pose gt_qw..gt_tz (camera frame) and the frame's camera fx, fy, cx, cy, width, height:
  what `evaluate` needs of the ground truth, so a run is scored from its folder.
hypotheses.parquet: one row per frame x object x hypothesis, the front end's: frame (the run's
  position), image_id (the dataset's own id), object, hypothesis, qw, qx, qy, qz, tx, ty, tz (camera
  frame, after ICP where --icp), weight, add_m, adds_m, add_s_m (ADD-S for the objects whose metric
  it is, else ADD), rotation_error_deg (against ground truth; null where unknown), icp_fitness,
  icp_rmse_m (null without --icp).
choices.parquet: what each back end made of each observation: one row per back end x frame x object
  x component: hypothesis (NULL_COMPONENT = -1 for the null component of --null-hypothesis),
  active_online (the component in use right after the frame's update), active_final (at the final
  estimate), mahalanobis (to the final estimate). A back end that picks no component (averaging)
  has null active_* columns; one without object factors (odometry) has no rows. `backend_view`
  joins it to the hypotheses.
objects.parquet: one row per object model: object, diameter_m, adds (scored with ADD-S), points (up
  to OBJECT_POINTS model points, x y z flattened, object frame): what the by-class report
  (workbench.analysis.ambiguity) needs of the models, so a run's modes are counted from its folder.
frames.parquet: one row per frame and back end: its camera errors camera_rotation_deg and
  camera_translation_m, its mean landmark error landmark_m (null without ground truth), the
  observations it used and the time it took.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from workbench.backend.base import Backend
from workbench.core.geometry import matrix_to_quat, rotation_angle_deg
from workbench.core.layout import (
    APPEARANCE_COLUMN,
    BOX_COLUMNS,
    COVARIANCE_COLUMN,
    DEPTH_COLUMNS,
    DETECTION_BOX_COLUMNS,
    NETWORK_WEIGHT_COLUMN,
    SIGMA_COLUMNS,
    TWIN_COLUMN,
    TWIN_MARGIN_COLUMN,
    RunFolder,
)
from workbench.core.metrics import hypothesis_errors, nearest_tree
from workbench.core.records import POSE_COLUMNS, CameraIntrinsics, FrameErrors, FrameResult, ObjectModel
from workbench.core.uncertainty import camera_translation_sigmas

NULL_COMPONENT = -1  # the `hypothesis` of the null component's row in choices.parquet
KEY = ["frame", "object", "hypothesis"]

HYPOTHESIS_SCHEMA = {
    "frame": pl.Int64,
    "image_id": pl.Int64,
    "object": pl.String,
    "hypothesis": pl.Int64,
    **{c: pl.Float64 for c in POSE_COLUMNS},
    "weight": pl.Float64,
    "add_m": pl.Float64,
    "adds_m": pl.Float64,
    "add_s_m": pl.Float64,
    "rotation_error_deg": pl.Float64,
    "icp_fitness": pl.Float64,
    "icp_rmse_m": pl.Float64,
    **{c: pl.Float64 for c in SIGMA_COLUMNS},
    COVARIANCE_COLUMN: pl.List(pl.Float64),
    NETWORK_WEIGHT_COLUMN: pl.Float64,
    **{c: pl.Float64 for c in DEPTH_COLUMNS},
    APPEARANCE_COLUMN: pl.Float64,
    TWIN_COLUMN: pl.Int64,
    TWIN_MARGIN_COLUMN: pl.Float64,
}
CHOICE_SCHEMA = {
    "backend": pl.String,
    "frame": pl.Int64,
    "object": pl.String,
    "hypothesis": pl.Int64,
    "active_online": pl.Boolean,
    "active_final": pl.Boolean,
    "mahalanobis": pl.Float64,
}
FRAME_SCHEMA = {
    "frame": pl.Int64,
    "image_id": pl.Int64,
    "backend": pl.String,
    "timestamp": pl.Float64,
    # the back end's errors at the frame (FrameErrors' fields, the recording's error series' keys)
    "camera_rotation_deg": pl.Float64,
    "camera_translation_m": pl.Float64,
    "landmark_m": pl.Float64,
    "observations": pl.Int64,
    "seconds": pl.Float64,
}
SWITCH_SCHEMA = {  # every switch a back end made (workbench.core.records.SwitchEvent): at a frame's re-check, or at the end
    "backend": pl.String,
    "frame": pl.Int64,  # the frame whose re-check switched it (the last frame for the final re-check)
    "object": pl.String,
    "observed_at": pl.Int64,  # the observation's own frame
    "old": pl.Int64,
    "new": pl.Int64,
    "final": pl.Boolean,  # made by the re-check at the final estimate
}
OBJECT_SCHEMA = {"object": pl.String, "diameter_m": pl.Float64, "adds": pl.Boolean, "points": pl.List(pl.Float64)}
OBJECT_COLUMNS = tuple(OBJECT_SCHEMA)
OBJECT_POINTS = 500
GT_POSE_COLUMNS = tuple(f"gt_{c}" for c in POSE_COLUMNS)
CAMERA_COLUMNS = ("fx", "fy", "cx", "cy", "width", "height")
ANNOTATION_SCHEMA = {
    "frame": pl.Int64,
    "object": pl.String,
    "has_hypotheses": pl.Boolean,
    "adds": pl.Boolean,
}  # adds: scored with ADD-S (its model's symmetry)
ANNOTATION_SCHEMA |= {c: pl.Float64 for c in GT_POSE_COLUMNS} | {c: (pl.Int64 if c in ("width", "height") else pl.Float64) for c in CAMERA_COLUMNS}
ANNOTATION_SCHEMA |= {c: pl.Float64 for c in BOX_COLUMNS}  # the dataset's own box of the object (what detections are scored against)
DETECTION_SCHEMA = {
    "frame": pl.Int64,
    "image_id": pl.Int64,
    "object": pl.String,
    **{c: pl.Float64 for c in DETECTION_BOX_COLUMNS},
    "score": pl.Float64,
    "kept": pl.Boolean,
}


def pose_row(T) -> tuple[float, ...]:
    """A pose as the tables hold it: qw, qx, qy, qz, tx, ty, tz (POSE_COLUMNS)."""
    return (*map(float, matrix_to_quat(T[:3, :3])), *map(float, T[:3, 3]))


class PoseQuality:
    """ADD / ADD-S / rotation error of hypotheses against ground truth, one KD-tree per model."""

    def __init__(self, models: dict[str, ObjectModel]):
        self.models = models
        self._trees: dict = {}  # name -> metrics.nearest_tree of its points

    def __call__(self, name: str, poses: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ADD, ADD-S (m) and rotation error (deg) of every hypothesis of one object, each (H,)."""
        pts = self.models[name].points
        if name not in self._trees:
            self._trees[name] = nearest_tree(pts)
        add, adds = hypothesis_errors(poses, T_gt, pts, self._trees[name])
        return add, adds, np.array([rotation_angle_deg(T[:3, :3], T_gt[:3, :3]) for T in poses])


def _components(n: int, null: int | None) -> list[tuple[int, int]]:
    """(table `hypothesis`, component index) of an observation's N hypotheses and its null component."""
    return [(j, j) for j in range(n)] + ([(NULL_COMPONENT, null)] if null is not None else [])


def _online_choices(res: FrameResult) -> list[dict]:
    """Each back end's component per hypothesis (and null component) of this frame's observations."""
    rows = []
    for name, step in res.steps.items():
        for h in res.hypotheses:
            if h.object not in step.active:
                continue  # no factor for this object (odometry, a delayed first view)
            act = step.active[h.object]
            for j, idx in _components(h.n, step.null_index.get(h.object)):
                rows.append(
                    {
                        "backend": name,
                        "frame": res.frame.index,
                        "object": h.object,
                        "hypothesis": j,
                        "active_online": None if act is None else act == idx,
                    }
                )
    return rows


class Rows:
    """Table rows added one at a time, held as polars chunks of `chunk` rows (a dict per row takes
    ~0.6 KB: held as dicts, a 10k-frame run's frames table alone would take tens of MB)."""

    def __init__(self, schema: dict, chunk: int = 2000):
        self.schema, self.chunk = schema, chunk
        self._chunks: list[pl.DataFrame] = []
        self._rows: list[dict] = []

    def append(self, row: dict) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.chunk:
            self._chunks.append(pl.DataFrame(self._rows, schema=self.schema))
            self._rows = []

    def frame(self) -> pl.DataFrame:
        return pl.concat([*self._chunks, pl.DataFrame(self._rows, schema=self.schema)])


@dataclass
class RunTables:
    """The run's tables, filled frame by frame from FrameResults. The hypothesis rows are not kept
    in memory (a long run has millions): each frame's part on disk is the only copy until the end."""

    models: dict[str, ObjectModel]
    intrinsics: CameraIntrinsics  # the dataset's, where a frame carries none of its own
    annotations: Rows = field(default_factory=lambda: Rows(ANNOTATION_SCHEMA))  # (frame, object) with ground truth: misses count
    frames: Rows = field(default_factory=lambda: Rows(FRAME_SCHEMA))
    switches: Rows = field(default_factory=lambda: Rows(SWITCH_SCHEMA))
    detections: Rows | None = None  # a detector's, every one (kept or not); None: the run had no detector

    def __post_init__(self) -> None:
        self.quality = PoseQuality(self.models)

    def add(self, res: FrameResult) -> tuple[list[dict], list[dict]]:
        """One frame's rows; returns its hypothesis and choice rows (for the per-frame part)."""
        self._add_annotations(res)
        new = [row for h in res.hypotheses for row in self._hypothesis_rows(res, h)]
        choices = _online_choices(res)  # for the per-frame part; the full table is built from the back ends at the end
        for name, step in res.steps.items():
            e: FrameErrors = step.errors
            self.frames.append(
                {
                    "frame": res.frame.index,
                    "image_id": res.frame.image_id,
                    "backend": name,
                    "timestamp": res.frame.stamp,
                    **dataclasses.asdict(e),
                    "observations": len(step.active),
                    "seconds": step.seconds,
                }
            )
            self.add_switches(name, step.switches)
        return new, choices

    def add_switches(self, backend: str, events) -> None:
        """A back end's switch events (a frame's, or its final re-check's) as rows of switches.parquet."""
        for e in events:
            self.switches.append({"backend": backend, **dataclasses.asdict(e)})

    def _add_annotations(self, res: FrameResult) -> None:
        frame = res.frame
        seen = {h.object for h in res.hypotheses}
        K = frame.intrinsics or self.intrinsics
        camera = dict(zip(CAMERA_COLUMNS, (float(K.fx), float(K.fy), float(K.cx), float(K.cy), int(K.width), int(K.height))))
        for d in frame.annotated if frame.annotated is not None else frame.detections:  # a detector's boxes: the dataset's are the truth
            T = frame.gt_object_poses.get(d.object)
            if T is not None:
                m = self.models.get(d.object)
                self.annotations.append(
                    {
                        "frame": frame.index,
                        "object": d.object,
                        "has_hypotheses": d.object in seen,
                        "adds": None if m is None else m.symmetry.adds,
                        **dict(zip(GT_POSE_COLUMNS, pose_row(T))),
                        **camera,
                        **dict(zip(BOX_COLUMNS, map(float, d.box))),
                    }
                )

    def _hypothesis_rows(self, res: FrameResult, h) -> list[dict]:
        frame = res.frame
        gt = frame.gt_object_poses.get(h.object)
        w = h.weights_or_equal()
        icp = (res.icp or {}).get(h.object)
        scored = gt is not None and h.object in self.models
        if scored:
            add, adds, rot = self.quality(h.object, h.poses, gt)
            add_s = adds if self.models[h.object].symmetry.adds else add
        quats = matrix_to_quat(np.asarray(h.poses)[:, :3, :3])  # all at once: scipy's per-call cost is most of a row's
        return [
            {
                "frame": frame.index,
                "image_id": frame.image_id,
                "object": h.object,
                "hypothesis": j,
                **dict(zip(POSE_COLUMNS, (*map(float, quats[j]), *map(float, T[:3, 3])))),
                "weight": float(w[j]),
                **(
                    {"add_m": float(add[j]), "adds_m": float(adds[j]), "add_s_m": float(add_s[j]), "rotation_error_deg": float(rot[j])}
                    if scored
                    else {"add_m": None, "adds_m": None, "add_s_m": None, "rotation_error_deg": None}
                ),
                "icp_fitness": icp[j].fitness if icp else None,
                "icp_rmse_m": icp[j].inlier_rmse if icp else None,
                **uncertainty_row(h, j),
            }
            for j, T in enumerate(h.poses)
        ]


def uncertainty_row(h, j: int) -> dict:
    """Hypothesis j's uncertainty columns (null where the front end gave none)."""
    row: dict = {NETWORK_WEIGHT_COLUMN: None if h.network_weights is None else float(h.network_weights[j])}
    row |= dict(zip(DEPTH_COLUMNS, [None] * 3 if h.depth_scores is None else map(float, h.depth_scores[j])))
    row[APPEARANCE_COLUMN] = _finite(h.appearance_scores, j)
    row[TWIN_COLUMN] = None if h.twins is None else int(h.twins[j])
    row[TWIN_MARGIN_COLUMN] = _finite(h.twin_margins, j)
    if h.covariances is None:
        return row | dict.fromkeys(SIGMA_COLUMNS) | {COVARIANCE_COLUMN: None}
    c = h.covariances[j]
    sig = [*np.sqrt(np.diag(c)[:3]), *camera_translation_sigmas(h.poses[j], c)]
    return row | dict(zip(SIGMA_COLUMNS, map(float, sig))) | {COVARIANCE_COLUMN: c.ravel().tolist()}


def _finite(values: np.ndarray | None, j: int) -> float | None:
    """values[j] as a table cell: null where there are none or it is NaN."""
    v = None if values is None else float(values[j])
    return v if v is not None and np.isfinite(v) else None


def final_choices(slam: Backend, chunk: int = 20_000) -> pl.DataFrame:
    """Every observation's components with active_online (as recorded: a view the hybrid back end
    held back gets it when it is added), active_final and mahalanobis (to the final estimate).
    Built in column chunks: a long run has millions of rows (a dict each would take ~0.6 KB)."""
    frames: list[pl.DataFrame] = []
    cols: dict[str, list] = {k: [] for k in CHOICE_SCHEMA if k != "backend"}

    def flush() -> None:
        if cols["frame"]:
            frames.append(pl.DataFrame(cols, schema={k: CHOICE_SCHEMA[k] for k in cols}))
            for v in cols.values():
                v.clear()

    for c in slam.final_choices():
        for j, idx in _components(c.n_hypotheses, c.null_index):
            cols["frame"].append(c.frame)
            cols["object"].append(c.object)
            cols["hypothesis"].append(j)
            cols["active_online"].append(None if c.active_online is None else c.active_online == idx)
            cols["active_final"].append(None if c.active_final is None else c.active_final == idx)
            cols["mahalanobis"].append(c.mahalanobis[idx])
        if len(cols["frame"]) >= chunk:
            flush()
    flush()
    out = pl.concat(frames) if frames else pl.DataFrame(schema={k: CHOICE_SCHEMA[k] for k in cols})
    return out.select(pl.lit(slam.name, dtype=pl.String).alias("backend"), pl.all())


def write_part(folder: Path, frame_index: int, rows: list[dict], choices: list[dict]) -> Path:
    """This frame's rows, written as soon as the frame is done (a killed run keeps them):
    hypotheses and each back end's active_online; active_final and mahalanobis need the final
    estimate and come with the full tables at the end."""
    run = RunFolder(folder)
    run.parts.mkdir(exist_ok=True)
    for table, df in (
        ("choices", pl.DataFrame(choices, schema={k: CHOICE_SCHEMA[k] for k in ("backend", "frame", "object", "hypothesis", "active_online")})),
        ("hypotheses", pl.DataFrame(rows, schema=HYPOTHESIS_SCHEMA).sort(KEY)),
    ):
        tmp = run.part(table, frame_index, tmp=True)
        df.write_parquet(tmp)
        tmp.replace(run.part(table, frame_index))  # whole files only; hypotheses last: its presence marks a complete frame
    return run.part("hypotheses", frame_index)


def read_parts(folder: Path, table: str = "hypotheses") -> pl.DataFrame | None:
    """The per-frame parts (`hypotheses` or `choices`) of a run that did not finish (None if there are none)."""
    files = sorted(RunFolder(folder).parts.glob(f"{table}-*.parquet"))
    return pl.concat([pl.read_parquet(f) for f in files], how="diagonal") if files else None


def _merge(parts: list[Path], dest: Path, batch: int = 500) -> None:
    """Concatenate parquet files in order, streamed. In batches: one scan over 10k files took
    ~130 MB more than polars' own ~40 MB (a 10k-frame run's peak); 500 at a time take no more."""
    if len(parts) <= batch:
        pl.scan_parquet(parts).sink_parquet(dest)
        return
    segments = []
    try:
        for i in range(0, len(parts), batch):
            segments.append(dest.with_name(f".{dest.stem}-{i // batch:05d}.parquet"))
            pl.scan_parquet(parts[i : i + batch]).sink_parquet(segments[-1])
        pl.scan_parquet(segments).sink_parquet(dest)
    finally:
        for f in segments:
            f.unlink(missing_ok=True)


def object_table(models: dict[str, ObjectModel]) -> pl.DataFrame:
    """objects.parquet: each model's diameter, metric and a subsample of its points."""
    rows = []
    for name, m in sorted(models.items()):
        pts = np.asarray(m.points, dtype=np.float64)[:: max(1, len(m.points) // OBJECT_POINTS)]
        rows.append({"object": name, "diameter_m": float(m.diameter), "adds": bool(m.symmetry.adds), "points": pts.ravel().tolist()})
    return pl.DataFrame(rows, schema=OBJECT_SCHEMA)


def write_tables(folder: Path, tables: RunTables, backends: dict[str, Backend]) -> None:
    run = RunFolder(folder)
    tables.annotations.frame().write_parquet(run.annotations)
    object_table(tables.models).write_parquet(run.objects)
    parts = sorted(run.parts.glob("hypotheses-*.parquet"))  # frame order; each part sorted by object, hypothesis
    if parts:  # streamed: a long run's table never sits in memory whole
        _merge(parts, run.hypotheses)
    else:
        pl.DataFrame(schema=HYPOTHESIS_SCHEMA).write_parquet(run.hypotheses)
    choices = [final_choices(s) for s in backends.values()]
    (pl.concat(choices) if choices else pl.DataFrame(schema=CHOICE_SCHEMA)).sort(["backend", *KEY]).write_parquet(run.choices)
    tables.frames.frame().write_parquet(run.frames)
    tables.switches.frame().write_parquet(run.switches)
    if tables.detections is not None:
        tables.detections.frame().write_parquet(run.detections)
    for s in backends.values():
        s.archive.remove_files()
    for f in run.parts.glob("*.parquet"):  # the full tables supersede the parts
        f.unlink()
    if run.parts.is_dir():
        run.parts.rmdir()


def backend_view(folder: Path, backend: str) -> pl.DataFrame:
    """One back end's view of a run: every hypothesis row with that back end's active_online,
    active_final and mahalanobis (null where it did not use the observation). The null
    component's rows are left out; `null_choices` has them."""
    run = RunFolder(folder)
    ch = pl.scan_parquet(run.choices).filter((pl.col("backend") == backend) & (pl.col("hypothesis") != NULL_COMPONENT)).drop("backend")
    return pl.scan_parquet(run.hypotheses).join(ch, on=KEY, how="left").sort(KEY).collect()


def null_choices(folder: Path, backend: str | None = None) -> pl.DataFrame:
    """Observations where a back end's null component ("every hypothesis is wrong") was active."""
    q = pl.scan_parquet(RunFolder(folder).choices).filter(pl.col("hypothesis") == NULL_COMPONENT)
    if backend is not None:
        q = q.filter(pl.col("backend") == backend)
    return q.filter(pl.col("active_online") | pl.col("active_final")).collect()


class TableWorker:
    """Each frame's table rows (ADD / ADD-S of every hypothesis: the costly part) computed and its
    part written in a thread beside the frame loop, in frame order: the loop hands a FrameResult
    over and goes on to the next frame. numpy's products and pykdtree's search release the GIL,
    so the frame loop and the tables overlap. At most `depth` frames wait (a slow disk slows the
    loop rather than filling memory); `close()` waits for the last one. An error in the thread
    (a full disk) is raised to the loop at its next `submit` or at `close`, with the frame it
    happened at. `one_thread`: the nearest-neighbour search on one OpenMP thread (beside a front
    end with threads of its own)."""

    def __init__(self, folder: Path, tables: RunTables, depth: int = 4, one_thread: bool = False):
        import queue
        import threading

        self.folder, self.tables, self.one_thread = folder, tables, one_thread
        self.seconds = 0.0  # the thread's own time: beside the loop, not on its path
        self.error: tuple[int, BaseException] | None = None
        self._done: list[Path] = []
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._work, name="workbench-tables", daemon=True)
        self._thread.start()

    def submit(self, res: FrameResult) -> None:
        self.check()
        self._queue.put(res)

    def check(self) -> None:
        """Raise the thread's error, if it had one (the frame it happened at in `self.error`)."""
        if self.error is not None:
            raise self.error[1]

    def written(self) -> list[Path]:
        """The hypothesis parts written since the last call."""
        with self._lock:
            out, self._done = self._done, []
        return out

    def close(self) -> None:
        """Every submitted frame's part written (the thread's error raised, if any)."""
        self._queue.put(None)
        self._thread.join()
        self.check()

    def _work(self) -> None:
        import time

        from threadpoolctl import threadpool_limits

        if self.one_thread:
            # pykdtree's OpenMP team, one thread here, beside a front end with a team of its own
            # (the network): two teams on two cores make each wait out the other's time slices
            # (an OpenMP limit set in a thread holds for that thread's parallel regions only).
            # Beside a single-threaded loop the tables are the long pole, and keep their team.
            threadpool_limits(limits=1, user_api="openmp")
        while (res := self._queue.get()) is not None:
            if self.error is not None:
                continue  # after an error: drain, write nothing more
            t0 = time.perf_counter()
            try:
                part = write_part(self.folder, res.frame.index, *self.tables.add(res))
            except BaseException as exc:  # raised to the frame loop
                self.error = (res.frame.index, exc)
                continue
            self.seconds += time.perf_counter() - t0
            with self._lock:
                self._done.append(part)
