"""Per-hypothesis and per-frame tables (polars -> parquet) for notebooks.

annotations.parquet: every (frame, object) with ground truth and a detection, and whether the front
  end gave it hypotheses (a miss counts as a failure in evaluation).
hypotheses.parquet: one row per frame x object x hypothesis x back end; columns
  frame, object, hypothesis, qw, qx, qy, qz, tx, ty, tz (camera frame, after ICP where --icp),
  weight, add_m, adds_m, rotation_error_deg (against ground truth; null where unknown),
  icp_fitness, icp_rmse_m (null without --icp), backend, active_online, active_final, mahalanobis.
frames.parquet: one row per frame and back end: camera errors, landmark error, time taken.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
import polars as pl
from scipy.spatial import cKDTree

from workbench.backend.slam import ObjectSlam
from workbench.geometry import inv, matrix_to_quat, rotation_angle_deg
from workbench.metrics import add_error, adds_error, landmark_errors, per_frame_camera_errors
from workbench.records import Frame, ObjectModel, PoseHypotheses

HYPOTHESIS_SCHEMA = {
    "frame": pl.Int64,
    "object": pl.String,
    "hypothesis": pl.Int64,
    "qw": pl.Float64,
    "qx": pl.Float64,
    "qy": pl.Float64,
    "qz": pl.Float64,
    "tx": pl.Float64,
    "ty": pl.Float64,
    "tz": pl.Float64,
    "weight": pl.Float64,
    "add_m": pl.Float64,
    "adds_m": pl.Float64,
    "rotation_error_deg": pl.Float64,
    "icp_fitness": pl.Float64,
    "icp_rmse_m": pl.Float64,
}
BACKEND_SCHEMA = {
    "frame": pl.Int64,
    "object": pl.String,
    "hypothesis": pl.Int64,
    "backend": pl.String,
    "active_online": pl.Boolean,
    "active_final": pl.Boolean,
    "mahalanobis": pl.Float64,
}


class PoseQuality:
    """ADD / ADD-S / rotation error of hypotheses against ground truth, one KD-tree per model."""

    def __init__(self, models: dict[str, ObjectModel]):
        self.models = models
        self._trees: dict[str, cKDTree] = {}

    def __call__(self, name: str, T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float]:
        pts = self.models[name].points
        if name not in self._trees:
            self._trees[name] = cKDTree(pts)
        return add_error(T_est, T_gt, pts), adds_error(T_est, T_gt, pts, self._trees[name]), rotation_angle_deg(T_est[:3, :3], T_gt[:3, :3])


@dataclass
class HypothesisTable:
    models: dict[str, ObjectModel]
    rows: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)  # (frame, object) with ground truth: misses count

    def __post_init__(self) -> None:
        self.quality = PoseQuality(self.models)

    def add(self, frame: Frame, hyps: list[PoseHypotheses], icp: dict[str, list] | None = None) -> list[dict]:
        """Rows of one frame's hypotheses (front-end part); returns them (for incremental writing)."""
        seen = {h.object for h in hyps}
        for d in frame.detections:
            if d.object in frame.gt_object_poses:
                self.annotations.append({"frame": frame.index, "object": d.object, "has_hypotheses": d.object in seen})
        new = []
        for h in hyps:
            gt = frame.gt_object_poses.get(h.object)
            w = h.weights_or_equal()
            for j, T in enumerate(h.poses):
                q = matrix_to_quat(T[:3, :3])
                add = adds = rot = None
                if gt is not None and h.object in self.models:
                    add, adds, rot = self.quality(h.object, T, gt)
                res = (icp or {}).get(h.object)
                new.append({
                    "frame": frame.index, "object": h.object, "hypothesis": j,
                    "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3],
                    "tx": T[0, 3], "ty": T[1, 3], "tz": T[2, 3], "weight": float(w[j]),
                    "add_m": add, "adds_m": adds, "rotation_error_deg": rot,
                    "icp_fitness": res[j].fitness if res else None,
                    "icp_rmse_m": res[j].inlier_rmse if res else None,
                })  # fmt: skip
        self.rows.extend(new)
        return new

    def frame(self) -> pl.DataFrame:
        return pl.DataFrame(self.rows, schema=HYPOTHESIS_SCHEMA)


def backend_rows(slam: ObjectSlam) -> pl.DataFrame:
    """active_online / active_final / mahalanobis (to the final estimate) per hypothesis."""
    cams, lms = slam.cameras(), slam.landmarks()
    final = slam.final_active()
    rows = []
    for rec, fin in zip(slam.records, final):
        h = gtsam.Pose3(inv(cams[rec.camera]) @ lms[rec.object])
        maha = rec.mixture.mahalanobis(h)
        for j in range(rec.hypotheses.n):
            rows.append({
                "frame": rec.frame, "object": rec.object, "hypothesis": j, "backend": slam.name,
                "active_online": None if rec.active_online is None else rec.active_online == j,
                "active_final": None if fin is None else fin == j,
                "mahalanobis": float(maha[j]),
            })  # fmt: skip
    return pl.DataFrame(rows, schema=BACKEND_SCHEMA)


def hypotheses_table(front: pl.DataFrame, backends: dict[str, ObjectSlam]) -> pl.DataFrame:
    """Every front-end row for every back end, with that back end's columns (null where it did
    not use the observation, e.g. odometry)."""
    names = pl.DataFrame({"backend": list(backends)}, schema={"backend": pl.String})
    base = front.join(names, how="cross")
    per = [backend_rows(s) for s in backends.values()]
    bk = pl.concat(per) if per else pl.DataFrame(schema=BACKEND_SCHEMA)
    return base.join(bk, on=["frame", "object", "hypothesis", "backend"], how="left")


def frames_table(backends: dict[str, ObjectSlam], gt_poses: list[np.ndarray | None], gt_landmarks: dict[str, np.ndarray]) -> pl.DataFrame:
    rows = []
    for name, slam in backends.items():
        est = np.stack(slam.online_cameras) if slam.online_cameras else np.zeros((0, 4, 4))
        have = [g is not None for g in gt_poses]
        rot = trans = [None] * len(est)
        if len(est) and all(have):
            r, t = per_frame_camera_errors(est, np.stack(gt_poses))
            rot, trans = r.tolist(), t.tolist()
        n_obs: dict[int, int] = {}
        for rec in slam.records:
            n_obs[rec.frame] = n_obs.get(rec.frame, 0) + 1
        for i, f in enumerate(slam.frame_indices):
            le = landmark_errors(slam.online_landmarks[i], gt_landmarks)
            rows.append({
                "frame": f, "backend": name, "timestamp": slam.timestamps[i],
                "rotation_error_deg": rot[i], "translation_error_m": trans[i],
                "landmark_translation_error_m": float(np.mean([e[0] for e in le.values()])) if le else None,
                "observations": n_obs.get(f, 0), "seconds": slam.seconds[i],
            })  # fmt: skip
    schema = {"frame": pl.Int64, "backend": pl.String, "timestamp": pl.Float64, "rotation_error_deg": pl.Float64,
              "translation_error_m": pl.Float64, "landmark_translation_error_m": pl.Float64, "observations": pl.Int64, "seconds": pl.Float64}  # fmt: skip
    return pl.DataFrame(rows, schema=schema)


def write_part(folder: Path, frame_index: int, rows: list[dict], backends: dict[str, ObjectSlam]) -> Path:
    """This frame's rows, written as soon as the frame is done (a killed run keeps them): the
    front-end columns and, per back end, active_online; active_final and mahalanobis need the
    final estimate and come with the full table at the end."""
    parts = folder / "parts"
    parts.mkdir(exist_ok=True)
    front = pl.DataFrame(rows, schema=HYPOTHESIS_SCHEMA)
    out = []
    for name, slam in backends.items():
        act = {r.object: r.active_online for r in slam.records_of_frame(frame_index)}
        flags = [None if act.get(r["object"]) is None else act[r["object"]] == r["hypothesis"] for r in rows]
        out.append(front.with_columns(pl.lit(name).alias("backend"), pl.Series("active_online", flags, dtype=pl.Boolean)))
    tmp = parts / f".hypotheses-{frame_index:06d}.parquet"
    (pl.concat(out) if out else front).write_parquet(tmp)
    final = parts / f"hypotheses-{frame_index:06d}.parquet"
    tmp.replace(final)  # whole files only
    return final


def read_parts(folder: Path) -> pl.DataFrame | None:
    """The per-frame parts of a run that did not finish (None if there are none)."""
    files = sorted((Path(folder) / "parts").glob("hypotheses-*.parquet"))
    return pl.concat([pl.read_parquet(f) for f in files], how="diagonal") if files else None


def write_tables(folder: Path, table: HypothesisTable, backends: dict[str, ObjectSlam], gt_poses, gt_landmarks) -> None:
    pl.DataFrame(table.annotations, schema={"frame": pl.Int64, "object": pl.String, "has_hypotheses": pl.Boolean}).write_parquet(folder / "annotations.parquet")
    front = table.frame()
    if not backends:  # no back end ran: the front end's rows alone
        front.with_columns(pl.lit(None, pl.String).alias("backend")).write_parquet(folder / "hypotheses.parquet")
        return
    hypotheses_table(front, backends).sort(["backend", "frame", "object", "hypothesis"]).write_parquet(folder / "hypotheses.parquet")
    frames_table(backends, gt_poses, gt_landmarks).write_parquet(folder / "frames.parquet")
    for f in (folder / "parts").glob("*hypotheses-*.parquet"):  # the full table supersedes the parts
        f.unlink()
    if (folder / "parts").is_dir():
        (folder / "parts").rmdir()
