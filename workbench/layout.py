"""The run folder: every file a run writes, named in this one place.

OUT/NAME/
  run.lock                 locked (flock) by the run writing the folder and its recording writer: one run
                           per folder (workbench.runlock); it names the last holder and stays after the run
  recording.rrd            the Rerun recording (python -m workbench.process --save PATH puts it elsewhere)
  summary.json             metrics per back end, the run's settings and counts
  hypotheses.parquet       one row per front-end hypothesis (workbench.stats)
  choices.parquet          one row per back end x hypothesis (and null component) of each observation
  frames.parquet           one row per back end x frame: errors and time
  annotations.parquet      every (frame, object) with ground truth and a detection
  bop_results.csv          every hypothesis in the BOP results format (scores = weights)
  evaluation.json          written by python -m workbench.evaluate
  trajectories/<name>.tum  ground truth and each back end's final trajectory
  plots/*.png
  parts/                   per-frame table parts while the run goes on (superseded by the tables)
  parts/archive-<backend>/ a fixed-lag back end's retired observations until the final tables
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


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
    annotations = property(lambda self: self.root / "annotations.parquet")
    bop_results = property(lambda self: self.root / "bop_results.csv")
    evaluation = property(lambda self: self.root / "evaluation.json")
    trajectories = property(lambda self: self.root / "trajectories")
    plots = property(lambda self: self.root / "plots")
    parts = property(lambda self: self.root / "parts")

    def trajectory(self, name: str) -> Path:
        return self.trajectories / f"{name}.tum"

    def archive(self, backend: str) -> Path:
        return self.parts / f"archive-{backend}"

    def part(self, table: str, frame: int, tmp: bool = False) -> Path:
        return self.parts / f"{'.' if tmp else ''}{table}-{frame:06d}.parquet"


# summary.json's per-back-end metrics, in the order (and with the short labels) every printout uses
SUMMARY_LABELS = {
    "ape_translation_rmse_m": "APE t (m)",
    "ape_rotation_mean_deg": "APE R (deg)",
    "rpe_translation_rmse_m": "RPE t (m)",
    "landmark_translation_mean_m": "lm t (m)",
    "landmark_chordal_mean": "lm chordal",
    "landmark_chordal_sym_mean": "lm sym",
    "seconds_per_frame": "s/frame",
}
SUMMARY_KEYS = tuple(SUMMARY_LABELS)
