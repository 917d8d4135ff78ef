"""The run folder: every file a run writes, named in this one place.

OUT/NAME/
  run.lock                 locked (flock) by the run writing the folder and its recording writer: one run
                           per folder (workbench.core.runlock); it names the last holder and stays after the run
  recording.rrd            the Rerun recording (python -m workbench.process --save PATH puts it elsewhere)
  summary.json             metrics per back end, the run's settings and counts
  hypotheses.parquet       one row per front-end hypothesis (workbench.analysis.tables)
  choices.parquet          one row per back end x hypothesis (and null component) of each observation
  frames.parquet           one row per back end x frame: errors and time
  switches.parquet         one row per switch a back end made (a frame's re-check or the final one)
  detections.parquet       a detector's boxes, every one (kept or not): where the run's boxes came from one
  annotations.parquet      every (frame, object) with ground truth and a detection
  bop_results.csv          every hypothesis in the BOP results format (scores = weights)
  evaluation.json          written by python -m workbench.evaluate
  objects.parquet          the models' diameters, metrics and points (what the by-class report needs)
  failures.parquet         written by python -m workbench.failures: every failure row, its kind
  ambiguity.parquet        written by python -m workbench.failures --by-class: one row per class
  trajectories/<name>.tum  ground truth and each back end's final trajectory
  plots/*.png              the run's figures (plots/ambiguity.png: written by failures --by-class)
  parts/                   per-frame table parts while the run goes on (superseded by the tables)
  parts/archive-<backend>/ a fixed-lag back end's retired observations until the final tables

Readers of finished runs (evaluate, failures) open them with `finished_run`, `table_columns` and
`read_table` (summary.json: `workbench.core.summary.read_summary`): a missing, unfinished or damaged folder is a RunFolderError
whose one line says what to do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from workbench.core.errors import RunFolderError

WRITTEN_BY = "python -m workbench.process"

# hypotheses.parquet's uncertainty columns (workbench.core.uncertainty says the frames; null where the
# front end gives none): each hypothesis's six sigmas (rotation rad about its object axes,
# translation m along the camera axes), its whole 6x6 covariance (gtsam's Pose3 local coordinates,
# row-major, 36 values), the network's own weight before the depth check, and the depth check's
# fractions of visible model points that agree / are hidden / violate free space.
SIGMA_COLUMNS = ("sigma_rx", "sigma_ry", "sigma_rz", "sigma_tx", "sigma_ty", "sigma_tz")
COVARIANCE_COLUMN = "covariance"
NETWORK_WEIGHT_COLUMN = "network_weight"
DEPTH_COLUMNS = ("depth_agree", "depth_hidden", "depth_violate")
# the appearance check's score of each hypothesis: the correlation of its visible print with the
# image (workbench.verify.appearance; null where the model has no print or the frame no colour)
APPEARANCE_COLUMN = "appearance_score"
# which look-alike twin the appearance check put in the hypothesis's place (0: none, the pose as the
# front end gave it; k: workbench.verify.appearance.twin_transforms' k-th), and by how much the best
# twin's score beat the runner-up's (below the run's twin margin: ambiguous, the pose kept)
TWIN_COLUMN = "appearance_twin"
# annotations.parquet: the dataset's own box of each annotated object; detections.parquet: a detector's
BOX_COLUMNS = ("box_x1", "box_y1", "box_x2", "box_y2")
DETECTION_BOX_COLUMNS = ("x1", "y1", "x2", "y2")
TWIN_MARGIN_COLUMN = "appearance_margin"


@dataclass(frozen=True)
class RunFolder:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    lock = property(lambda self: self.root / "run.lock")
    recording = property(lambda self: self.root / "recording.rrd")
    summary = property(lambda self: self.root / "summary.json")
    hypotheses = property(lambda self: self.root / "hypotheses.parquet")
    choices = property(lambda self: self.root / "choices.parquet")
    frames = property(lambda self: self.root / "frames.parquet")
    switches = property(lambda self: self.root / "switches.parquet")
    detections = property(lambda self: self.root / "detections.parquet")
    annotations = property(lambda self: self.root / "annotations.parquet")
    bop_results = property(lambda self: self.root / "bop_results.csv")
    evaluation = property(lambda self: self.root / "evaluation.json")
    failures = property(lambda self: self.root / "failures.parquet")
    objects = property(lambda self: self.root / "objects.parquet")
    ambiguity = property(lambda self: self.root / "ambiguity.parquet")
    trajectories = property(lambda self: self.root / "trajectories")
    plots = property(lambda self: self.root / "plots")
    parts = property(lambda self: self.root / "parts")

    def trajectory(self, name: str) -> Path:
        return self.trajectories / f"{name}.tum"

    def archive(self, backend: str) -> Path:
        return self.parts / f"archive-{backend}"

    def part(self, table: str, frame: int, tmp: bool = False) -> Path:
        return self.parts / f"{'.' if tmp else ''}{table}-{frame:06d}.parquet"


def finished_run(folder: Path, tool: str, tables: Iterable[str]) -> RunFolder:
    """The run folder, where it is a folder and holds `tables` (RunFolder attributes: written when
    a run ends); RunFolderError otherwise, saying what to give `tool` instead."""
    run = RunFolder(folder)
    if not run.root.is_dir():
        raise RunFolderError(f"{folder}: no such folder; give {tool} a run folder written by {WRITTEN_BY}")
    for name in tables:
        f = getattr(run, name)
        if not f.is_file():
            raise RunFolderError(
                f"{folder}: not a finished run folder ({f.name} is missing); give {tool} a folder written by {WRITTEN_BY} "
                "that ran to its end, with tables"
            )
    return run


def table_columns(path: Path, need: Iterable[str] = ()) -> list[str]:
    """The columns of one of a run's parquet tables; RunFolderError where it cannot be read or
    lacks a column of `need` (a damaged or foreign file: the run must write it again)."""
    import polars as pl

    try:
        columns = list(pl.read_parquet_schema(path))
    except (OSError, pl.exceptions.PolarsError) as exc:
        raise RunFolderError(f"{path}: not a readable parquet table ({one_line(exc)}); run {WRITTEN_BY} again to write it") from None
    missing = [c for c in need if c not in columns]
    if missing:
        raise RunFolderError(f"{path}: no column {', '.join(missing)}, so it is no table {WRITTEN_BY} wrote; run it again to write the table")
    return columns


def read_table(path: Path, need: Iterable[str] = ()):
    """One of a run's parquet tables (a polars DataFrame), checked as `table_columns` does."""
    import polars as pl

    table_columns(path, need)
    try:
        return pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as exc:
        raise RunFolderError(f"{path}: not a readable parquet table ({one_line(exc)}); run {WRITTEN_BY} again to write it") from None


def one_line(exc: BaseException) -> str:
    """An exception's first line (polars' messages go on with the query plan)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
