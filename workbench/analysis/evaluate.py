"""python -m workbench.evaluate RUN_FOLDER — ADD / ADD-S AUC of a run's hypotheses (PoseCNN protocol).

Reads hypotheses.parquet and annotations.parquet of the run (the front end's hypotheses, one row
each). Per class and "All" pooled: the area under the accuracy-vs-threshold curve up to the
threshold, integrated exactly and scaled to 0-100; an error above it and a missed object count as
failures. The threshold is PoseCNN's 0.1 m scaled to the dataset's objects: 0.1 m for YCB-Video,
0.5 m for the built-in scene (its objects are YCB-sized shapes x5); --threshold overrides. Reported for the best hypothesis of each set (the paper's Table I), for every branch,
and for the first branch. ADD(-S) uses ADD-S for the classes the run's tables scored with it
(`add_s_m`, decided once from each model's symmetry: PoseCNN's five for YCB-Video, the built-in
scene's can, box, bowl and clamp, a BOP dataset's models_info.json) and ADD for the rest.
Beside them the BOP 2019 challenge's MSSD and MSPD average recall (workbench.core.bop_metrics), best
of each set, per branch and first branch: they need the true poses, the models and the camera,
which annotations.parquet holds (gt_qw..gt_tz, fx..height: a run is scored from its folder, an
interrupted one too); the models come from the run's dataset, opened without reading a frame: the
built-in scene from summary.json (dataset, seed), anything else from --dataset (and --models as the
run was made). Run folders written before the annotations held the truth have their dataset's
frames read again (--trajectory as the run was made). The ground truth must reproduce the table's
add_m, or MSSD/MSPD are not reported (bop.unavailable says why; an error where the dataset was given).
Writes RUN_FOLDER/evaluation.json (threshold_m; add_auc, adds_auc, add_s_auc: class -> AUC of the
best hypothesis; mssd_recall, mspd_recall: class -> average recall 0-1 of the best hypothesis;
bop: thresholds, symmetry counts, unavailable; per_branch and first_branch with the same keys).
A folder whose run is still going (its run.lock held, workbench.core.runlock) is refused, exit code 2:
its tables are written when the run ends.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl

from workbench.analysis.tables import CAMERA_COLUMNS, GT_POSE_COLUMNS
from workbench.core import runlock
from workbench.core.bop_metrics import (
    MSPD_THRESHOLDS_PX,
    MSSD_THRESHOLD_FRACTIONS,
    mspd_batch,
    mspd_recall,
    mssd_batch,
    mssd_recall,
    symmetry_transformations,
)
from workbench.core.errors import InputError, OutputError, RunFolderError, WorkbenchError
from workbench.core.geometry import make_pose, pose_from_quat, quat_to_matrix
from workbench.core.layout import RunFolder, finished_run, one_line, read_table, table_columns
from workbench.core.metrics import add_error, auc, scaled_threshold
from workbench.core.objects import symmetry_for
from workbench.core.records import POSE_COLUMNS, QUATERNION_COLUMNS, TRANSLATION_COLUMNS, CameraIntrinsics, ObjectModel, SkippedFrame
from workbench.core.summary import read_summary
from workbench.datasets import Dataset, open_dataset

HYPOTHESIS_COLUMNS = ("frame", "object", "hypothesis", "add_m", "adds_m")  # what every score needs
ANNOTATION_COLUMNS = ("frame", "object")
REBUILD_HINT = "give the run's --dataset, --models and --trajectory"


def error_table(hyp: pl.DataFrame, annotations: pl.DataFrame, extra: tuple[str, ...] = ()) -> tuple[pl.DataFrame, int]:
    """One row per annotated (frame, object) and branch j (null error: no hypothesis = miss);
    `extra`: more per-hypothesis error columns to carry."""
    n = int(hyp["hypothesis"].max()) + 1 if hyp.height else 1
    grid = annotations.select("frame", "object").unique().join(pl.DataFrame({"hypothesis": list(range(n))}), how="cross")
    cols = ["frame", "object", "hypothesis", "add_m", "adds_m", *extra]
    return grid.join(hyp.select(cols), on=["frame", "object", "hypothesis"], how="left"), n


def _by_name_adds() -> pl.Expr:
    return pl.col("object").map_elements(lambda o: symmetry_for(o).adds, return_dtype=pl.Boolean)


def symmetric_classes(annotations: pl.DataFrame) -> list[str]:
    """The classes scored with ADD-S: as the run's tables recorded them (annotations' `adds`,
    from each model's symmetry), by name for tables without it."""
    if "adds" in annotations.columns:
        return sorted(annotations.filter(pl.col("adds"))["object"].unique().to_list())
    return sorted(o for o in annotations["object"].unique().to_list() if symmetry_for(o).adds)


def _by_class(df: pl.DataFrame, score: Callable[[pl.DataFrame], float]) -> dict[str, float]:
    out = {obj: score(g) for (obj,), g in sorted(df.group_by("object"), key=lambda x: x[0][0])}
    out["All"] = score(df)
    return out


def _auc_by_class(df: pl.DataFrame, col: str, threshold: float) -> dict[str, float]:
    return _by_class(df, lambda g: auc(g[col].fill_null(np.inf).to_numpy(), threshold))


def _recall_by_class(df: pl.DataFrame) -> dict[str, dict[str, float]]:
    """MSSD and MSPD average recall per class and pooled; each pair at its object's diameter and its frame's image width."""
    return {
        "mssd_recall": _by_class(df, lambda g: mssd_recall(g["mssd_m"].fill_null(np.inf).to_numpy(), g["diameter_m"].to_numpy())),
        "mspd_recall": _by_class(df, lambda g: mspd_recall(g["mspd_px"].fill_null(np.inf).to_numpy(), g["image_width"].to_numpy())),
    }


@dataclass
class GroundTruth:
    """What MSSD / MSPD need beyond the run folder."""

    poses: dict[tuple[int, str], np.ndarray]  # (frame, object) -> true T_co
    cameras: dict[int, CameraIntrinsics]  # frame -> its camera
    models: dict[str, ObjectModel]
    source: str  # where it came from, for messages


def ground_truth(dataset: Dataset, frames: set[int], source: str) -> GroundTruth:
    """The true object poses and the camera of the given frames of a dataset (read in order, up to the last one)."""
    poses: dict[tuple[int, str], np.ndarray] = {}
    cameras: dict[int, CameraIntrinsics] = {}
    last = max(frames, default=-1)
    for item in dataset:
        if item.index > last:
            break
        if item.index in frames and not isinstance(item, SkippedFrame):
            poses.update({(item.index, o): T for o, T in item.gt_object_poses.items()})
            cameras[item.index] = item.intrinsics or dataset.intrinsics
    return GroundTruth(poses, cameras, dataset.models, source)


def stored_ground_truth(annotations: pl.DataFrame, models: dict[str, ObjectModel], source: str) -> GroundTruth | None:
    """The true poses and cameras annotations.parquet holds (None: a table written without them)."""
    if not all(c in annotations.columns for c in (*GT_POSE_COLUMNS, *CAMERA_COLUMNS)):
        return None
    rows = annotations.select("frame", "object", *GT_POSE_COLUMNS, *CAMERA_COLUMNS).drop_nulls()
    R = quat_to_matrix(rows.select(GT_POSE_COLUMNS[:4]).to_numpy())
    t = rows.select(GT_POSE_COLUMNS[4:]).to_numpy()
    poses = {(f, o): make_pose(Ri, ti) for f, o, Ri, ti in zip(rows["frame"], rows["object"], R, t)}
    cameras = {r["frame"]: CameraIntrinsics(*(r[c] for c in CAMERA_COLUMNS)) for r in rows.unique("frame").iter_rows(named=True)}
    return GroundTruth(poses, cameras, models, source)


def run_ground_truth(
    folder: Path,
    frames: set[int],
    dataset: str | None = None,
    models: Path | None = None,
    trajectory: Path | None = None,
    annotations: pl.DataFrame | None = None,
) -> GroundTruth:
    """The run's ground truth: the poses and cameras of its annotations, the models of its dataset
    (opened, no frame read; summary.json gives its name, with the YCB-Video video, the BOP split
    and scene, and seed; `dataset`, the root or 'synthetic', and `models`, synthetic --models, what
    it does not record). Annotations without the truth (older run folders): the dataset's frames
    read again, without images, up to the run's length (`trajectory`: its --trajectory)."""
    run = RunFolder(folder)
    summary_file = run.summary
    if not summary_file.is_file():
        raise RunFolderError(f"{summary_file} is missing: it names the dataset whose ground truth MSSD / MSPD need")
    summary = read_summary(summary_file)
    name, seed, length = summary.dataset, summary.seed, summary.length
    if not name:
        raise RunFolderError(f"{summary_file}: not a run summary (it names no dataset); run python -m workbench.process again to write it")
    spec = dataset or ("synthetic" if name == "synthetic" else None)
    if spec is None:
        raise InputError(f"{summary_file}: the run's dataset is {name}: give its root with --dataset to score MSSD / MSPD")
    where: dict = {}  # which part of the dataset the run read, from its name
    if name.startswith("ycbv/"):
        where["video"] = name.split("/", 1)[1]
    elif name.startswith("bop/"):  # bop/ROOT_NAME/SPLIT/SCENE
        where["split"], scene = name.split("/")[-2:]
        where["scene"] = int(scene)
    where |= {k: v for k, v in (("trajectory", trajectory), ("models", models)) if v is not None}  # only formats that declare them take them
    ds = open_dataset(spec, frames=length, seed=seed, images=False, **where)
    stored = None if annotations is None else stored_ground_truth(annotations, ds.models, f"{run.annotations} with the models of {spec}")
    return stored or ground_truth(ds, frames, f"{spec} rebuilt from {summary_file} (seed {seed}, {length} frames)")


def bop_errors(hyp: pl.DataFrame, annotations: pl.DataFrame, gt: GroundTruth) -> pl.DataFrame:
    """mssd_m and mspd_px of every hypothesis (columns POSE_COLUMNS) of an annotated object.
    Refuses a ground truth that is not the run's: the ADD it gives every hypothesis must be the table's add_m."""
    keys = annotations.select("frame", "object").unique()
    lost = [(f, o) for f, o in keys.iter_rows() if (f, o) not in gt.poses or o not in gt.models]
    if lost:
        raise InputError(
            f"{gt.source} has no true pose or model of {lost[0][1]} in frame {lost[0][0]} ({len(lost)} annotated objects): "
            f"not the run's dataset ({REBUILD_HINT})"
        )
    rows = hyp.join(keys, on=["frame", "object"], how="semi").sort("frame", "object", "hypothesis")
    frames, objects = rows["frame"].to_list(), rows["object"].to_list()
    R_all = quat_to_matrix(rows.select(QUATERNION_COLUMNS).to_numpy())
    t_all = rows.select(TRANSLATION_COLUMNS).to_numpy()
    table_add = rows["add_m"].cast(pl.Float64).fill_null(np.nan).to_numpy()
    syms = {name: symmetry_transformations(m.symmetry, m.diameter) for name, m in gt.models.items()}
    mssd_m, mspd_px = np.empty(rows.height), np.empty(rows.height)
    starts = [i for i in range(rows.height) if i == 0 or (frames[i], objects[i]) != (frames[i - 1], objects[i - 1])]
    for a, b in zip(starts, starts[1:] + [rows.height]):  # one hypothesis set: one truth against its N estimates
        frame, obj = frames[a], objects[a]
        T_gt, model, R, t = gt.poses[(frame, obj)], gt.models[obj], R_all[a:b], t_all[a:b]
        add = np.array([add_error(make_pose(Rj, tj), T_gt, model.points) for Rj, tj in zip(R, t)])
        if not np.all(np.abs(add - table_add[a:b]) <= 1e-6 * model.diameter):
            raise InputError(
                f"{gt.source} gives {obj} in frame {frame} ADD {np.round(add, 6).tolist()} m, hypotheses.parquet's add_m "
                f"{np.round(table_add[a:b], 6).tolist()} m: not the run's dataset, models or frames ({REBUILD_HINT})"
            )
        mssd_m[a:b] = mssd_batch(R, t, T_gt[:3, :3], T_gt[:3, 3], model.points, syms[obj])
        mspd_px[a:b] = mspd_batch(R, t, T_gt[:3, :3], T_gt[:3, 3], gt.cameras[frame].K, model.points, syms[obj])
    return rows.select("frame", "object", "hypothesis").with_columns(pl.Series("mssd_m", mssd_m), pl.Series("mspd_px", mspd_px))


def with_bop_scales(errs: pl.DataFrame, gt: GroundTruth) -> pl.DataFrame:
    """Each row's MSSD scale (its object's diameter) and MSPD scale (its frame's image width)."""
    return errs.with_columns(
        pl.col("object").replace_strict({o: m.diameter for o, m in gt.models.items()}, return_dtype=pl.Float64).alias("diameter_m"),
        pl.col("frame").replace_strict({f: K.width for f, K in gt.cameras.items()}, return_dtype=pl.Int64).alias("image_width"),
    )


def default_threshold(folder: Path) -> float:
    """PoseCNN's 0.1 m times the run's object scale (summary.json `object_scale`; 1 where absent)."""
    run = RunFolder(folder)
    if not run.summary.is_file():  # tables written by hand
        return scaled_threshold(1.0)
    return scaled_threshold(read_summary(run.summary).object_scale)


def _error_tables(
    run: RunFolder, hyp: pl.DataFrame, ann: pl.DataFrame, own: tuple[str, ...], dataset: str | None, models: Path | None, trajectory: Path | None
) -> tuple[pl.DataFrame, int, GroundTruth | None, str | None]:
    """`error_table` with MSSD / MSPD where the run's ground truth can be rebuilt; else without
    them and why (an error instead where the dataset was given)."""
    try:
        missing = [c for c in POSE_COLUMNS if c not in hyp.columns]
        if missing:
            raise RunFolderError(f"{run.hypotheses} has no pose columns {', '.join(missing)}")
        gt = run_ground_truth(run.root, set(ann["frame"].unique().to_list()), dataset, models, trajectory, ann)
        errs, n = error_table(hyp.join(bop_errors(hyp, ann, gt), on=["frame", "object", "hypothesis"], how="left"), ann, ("mssd_m", "mspd_px", *own))
        return with_bop_scales(errs, gt), n, gt, None
    except (OSError, ValueError, WorkbenchError) as exc:
        if dataset is not None or models is not None or trajectory is not None:
            if isinstance(exc, WorkbenchError):
                raise
            raise InputError(
                f"MSSD / MSPD: the run's ground truth could not be rebuilt ({type(exc).__name__}: {one_line(exc)}); {REBUILD_HINT}"
            ) from exc
        errs, n = error_table(hyp, ann, own)  # the ADD / ADD-S scores do not need it
        return errs, n, None, str(exc)


def evaluate(
    folder: Path, threshold: float | None = None, dataset: str | None = None, models: Path | None = None, trajectory: Path | None = None
) -> dict:
    """The run's scores (see the module docstring). dataset / models / trajectory: as the run was
    made (`process` arguments), to rebuild its ground truth for MSSD / MSPD; given, a ground
    truth that cannot be rebuilt or is not the run's is an error, not a note."""
    folder = Path(folder)
    runlock.refuse_if_running(folder, "evaluate")  # a running run writes its tables at its end: until then they are an earlier run's or none
    run = finished_run(folder, "evaluate", ("hypotheses", "annotations"))
    hyp = read_table(run.hypotheses, HYPOTHESIS_COLUMNS)
    ann = read_table(run.annotations, ANNOTATION_COLUMNS)
    if hyp.filter(pl.col("add_m").is_not_null()).height == 0:
        return without_truth(folder, hyp)
    threshold = default_threshold(folder) if threshold is None else float(threshold)
    if not threshold > 0:
        raise InputError(f"threshold must be > 0 m, got {threshold}: give the AUC threshold in metres (PoseCNN's is 0.1 at YCB-Video size)")
    # ADD or ADD-S per object was decided once, from the model's symmetry, when the run wrote its
    # tables (add_s_m; annotations' adds): read, never decided again here
    own = ("add_s_m",) if "add_s_m" in hyp.columns else ()
    errs, n, gt, unavailable = _error_tables(run, hyp, ann, own, dataset, models, trajectory)
    if not own:  # a table written by hand: ADD-S by the class's name
        errs = errs.with_columns(pl.when(_by_name_adds()).then(pl.col("adds_m")).otherwise(pl.col("add_m")).alias("add_s_m"))
    bop_cols = (
        [pl.col("mssd_m").min(), pl.col("mspd_px").min(), pl.col("diameter_m").first(), pl.col("image_width").first()] if gt is not None else []
    )
    best = errs.group_by("frame", "object").agg(pl.col("add_m").min(), pl.col("adds_m").min(), pl.col("add_s_m").min(), *bop_cols)
    no_bop = {"mssd_recall": None, "mspd_recall": None}
    result = {
        "run": str(folder),
        "threshold_m": threshold,
        "objects": ann.select("frame", "object").unique().height,
        "n_hypotheses": n,
        "add_auc": _auc_by_class(best, "add_m", threshold),
        "adds_auc": _auc_by_class(best, "adds_m", threshold),
        "add_s_auc": _auc_by_class(best, "add_s_m", threshold),
        **(_recall_by_class(best) if gt is not None else no_bop),
        "bop": {
            "mssd_thresholds_x_diameter": MSSD_THRESHOLD_FRACTIONS.tolist(),
            "mspd_thresholds_px_at_640": MSPD_THRESHOLDS_PX.tolist(),  # x image width / 640
            "symmetries": {o: len(symmetry_transformations(m.symmetry, m.diameter)) for o, m in sorted(gt.models.items())}
            if gt is not None
            else None,
            "ground_truth": gt.source if gt is not None else None,
            "unavailable": unavailable,
        },
        "per_branch": {},
        "symmetric_classes_for_add_s": symmetric_classes(ann),
    }
    for j in range(n):
        b = errs.filter(pl.col("hypothesis") == j)
        result["per_branch"][str(j)] = {
            "add_auc": _auc_by_class(b, "add_m", threshold),
            "adds_auc": _auc_by_class(b, "adds_m", threshold),
            **(_recall_by_class(b) if gt is not None else no_bop),
        }
    result["first_branch"] = result["per_branch"]["0"]
    winners = errs.drop_nulls("add_m").sort("add_m").group_by("frame", "object").first()["hypothesis"].value_counts().sort("hypothesis")
    result["branch_wins"] = {str(int(h)): int(c) for h, c in winners.iter_rows()}
    return result | _weights_and_boxes(run, hyp, ann, threshold, gt)


def _weights_and_boxes(run: RunFolder, hyp: pl.DataFrame, ann: pl.DataFrame, threshold: float, gt) -> dict:
    """The weights' and covariances' calibration, and the detections' AP where a detector gave the boxes."""
    models = gt.models if gt is not None else None
    return {"calibration": calibration(hyp, ann, threshold, models, weight_fit_of(run.root)), "detection": detection_scores(run, ann)}


def detection_scores(run: RunFolder, ann: pl.DataFrame) -> dict | None:
    """Where a detector gave the run's boxes (detections.parquet): AP, AP50, AP75 (pycocotools, as the
    BOP toolkit calls it) of every detection against the dataset's own boxes (annotations.parquet);
    None for a run on the dataset's boxes."""
    from workbench.core.detection import box_rows, coco_ap
    from workbench.core.layout import BOX_COLUMNS

    if not run.detections.is_file():
        return None
    if not set(BOX_COLUMNS) <= set(ann.columns) or ann.height == 0:
        return {"absent": "annotations.parquet has no boxes of the dataset's own to score the detections against"}
    gts, dets = box_rows(pl.read_parquet(run.detections), ann)
    missed = int((~ann["has_hypotheses"]).sum()) if "has_hypotheses" in ann.columns else None
    return coco_ap(gts, dets) | {"annotated_without_hypotheses": missed}


def weight_fit_of(folder: Path) -> dict | None:
    """The run's weights file's fitted weight combinations (summary.json's frontend_model), or None."""
    import json

    try:
        got = json.loads((Path(folder) / "summary.json").read_text()).get("frontend_model", {}).get("weight_calibration")
    except (OSError, ValueError, AttributeError):
        return None
    return got if isinstance(got, dict) else None


def calibration(
    hyp: pl.DataFrame, ann: pl.DataFrame, threshold: float, models: dict[str, ObjectModel] | None = None, weight_fit: dict | None = None
) -> dict:
    """How far to trust the weights and the covariances (workbench.core.uncertainty): over the sets with
    all N hypotheses and a true pose, which hypothesis is best (by add_s_m: ADD, ADD-S for the
    symmetric classes), the weights as a forecast of it (the back ends' `weight`, and the
    network's own where the table has it), the top-weight hypothesis's AUC beside the best of N,
    and how often the best one's error lies inside its predicted sigmas, beside the fixed covariance's;
    `by_score`: each score alone and combined (`workbench.analysis.scores`; weight_fit: the weights
    file's fitted combinations, as the run's summary.json keeps them)."""
    from workbench.analysis.scores import by_score
    from workbench.core.layout import NETWORK_WEIGHT_COLUMN
    from workbench.core.uncertainty import reliability

    if "add_s_m" not in hyp.columns or not {"gt_qw", *GT_POSE_COLUMNS} <= set(ann.columns):
        return {"absent": "the tables have no add_s_m or annotated true poses (written by an older workbench)"}
    n = int(hyp["hypothesis"].max()) + 1
    full = hyp.drop_nulls("add_s_m").filter(pl.len().over("frame", "object") == n).sort("frame", "object", "hypothesis")
    S = full.height // n
    if S == 0:
        return {"absent": "no set of hypotheses with a true pose"}
    obj = full["object"].to_numpy()[::n]
    err = full["add_s_m"].to_numpy().reshape(S, n)
    best = err.argmin(axis=1)
    out: dict = {"sets": S, "best_by": "add_s_m (ADD; ADD-S for the symmetric classes)"}
    w = full["weight"].to_numpy().reshape(S, n)
    out["weights"] = reliability(w, best)
    if NETWORK_WEIGHT_COLUMN in full.columns and full[NETWORK_WEIGHT_COLUMN].null_count() == 0:
        out["network_weights"] = reliability(full[NETWORK_WEIGHT_COLUMN].to_numpy().reshape(S, n), best)
    top = w.argmax(axis=1)
    rows = np.arange(S)
    add = full["add_m"].to_numpy().reshape(S, n)
    adds = full["adds_m"].to_numpy().reshape(S, n)
    per = {
        "add": add[rows, top],
        "adds": adds[rows, top],
        "add_s": err[rows, top],
        "best_of_n_add": add.min(axis=1),
        "best_of_n_adds": adds.min(axis=1),
        "best_of_n_add_s": err.min(axis=1),
    }
    out["top_weight_auc"] = {k: _auc_by_class(pl.DataFrame({"object": obj, "e": v}), "e", threshold) for k, v in per.items()}
    out["by_score"] = by_score(full, S, n, obj, best, add, err, threshold, weight_fit)
    out["coverage"], out["best_error_abs_median"] = _coverage(full, ann, obj, best, n, models)
    return out


def _coverage(
    full: pl.DataFrame, ann: pl.DataFrame, obj: np.ndarray, best: np.ndarray, n: int, models: dict[str, ObjectModel] | None
) -> tuple[dict, dict]:
    """The best hypothesis's error vector against its learned sigmas and the fixed ones (where the
    diameters are known), and the median error."""
    from workbench.backend.params import NoiseParams
    from workbench.core.layout import SIGMA_COLUMNS
    from workbench.core.uncertainty import coverage, error_vector, masked_axes

    gt = ann.select("frame", "object", *GT_POSE_COLUMNS).unique(["frame", "object"])
    b = full.join(
        pl.DataFrame({"frame": full["frame"].to_numpy()[::n], "object": obj, "hypothesis": best}), on=["frame", "object", "hypothesis"]
    ).join(gt, on=["frame", "object"])
    sym = {o: (models[o].symmetry if models is not None and o in models else symmetry_for(o)) for o in set(obj)}
    diam = {o: (models[o].diameter if models is not None and o in models else None) for o in set(obj)}
    P = b.select(*POSE_COLUMNS).to_numpy()
    G = b.select(*GT_POSE_COLUMNS).to_numpy()
    names = b["object"].to_list()
    e = np.stack([error_vector(pose_from_quat(p[:4], p[4:]), pose_from_quat(g[:4], g[4:]), sym[o]) for p, g, o in zip(P, G, names)])
    masked = np.stack([np.concatenate([masked_axes(sym[o]), np.zeros(3, bool)]) for o in names])
    noise = NoiseParams()
    cov: dict = {}
    if all(c in b.columns for c in SIGMA_COLUMNS) and b[SIGMA_COLUMNS[0]].null_count() == 0:
        cov["learned"] = coverage(e, b.select(*SIGMA_COLUMNS).to_numpy(), masked)
    if all(d is not None for d in diam.values()):
        fixed = np.array([noise.fixed_sigmas(diam[o]) for o in names])
        cov["fixed"] = coverage(e, fixed, masked)
    median = {"rotation_rad": float(np.median(np.abs(e[:, :3])[~masked[:, :3]])), "translation_m": float(np.median(np.abs(e[:, 3:])))}
    return cov, median


NO_TRUTH = "the run has no ground-truth object poses (hypotheses.parquet's add_m is null)"


def without_truth(folder: Path, hyp: pl.DataFrame) -> dict:
    """What a run without ground truth can be scored by, per class and All: its observations, the
    mean weight of each set's top hypothesis, and how far a set's hypotheses spread (RMS distance
    of their positions from the top one's, metres). The accuracy scores are absent, with the reason."""
    table_columns(RunFolder(folder).hypotheses, ("weight", "tx", "ty", "tz"))
    top = (
        hyp.sort("weight", descending=True)
        .group_by("frame", "object")
        .first()
        .select("frame", "object", *(pl.col(c).alias(f"top_{c}") for c in ("tx", "ty", "tz")), pl.col("weight").alias("top_weight"))
    )
    sets = (
        hyp.join(top, on=["frame", "object"])
        .with_columns(
            ((pl.col("tx") - pl.col("top_tx")) ** 2 + (pl.col("ty") - pl.col("top_ty")) ** 2 + (pl.col("tz") - pl.col("top_tz")) ** 2).alias("d2")
        )
        .group_by("frame", "object")
        .agg(pl.col("top_weight").first(), pl.col("d2").mean().sqrt().alias("spread_m"), pl.len().alias("n"))
    )

    def per_class(col: str) -> dict[str, float]:
        out = {o: float(g[col].mean()) for (o,), g in sorted(sets.group_by("object"), key=lambda kv: kv[0])}
        return out | {"All": float(sets[col].mean()) if sets.height else None}

    absent = dict.fromkeys(("add_auc", "adds_auc", "add_s_auc", "mssd_recall", "mspd_recall", "per_branch", "first_branch", "branch_wins"), NO_TRUTH)
    return {
        "run": str(folder),
        "observations": {o: int(n) for (o,), n in sorted((k, g.height) for k, g in sets.group_by("object"))} | {"All": sets.height},
        "n_hypotheses": int(sets["n"].max()) if sets.height else 0,
        "top_weight_mean": per_class("top_weight"),
        "spread_m": per_class("spread_m"),
        "absent": absent,
    }


def write_evaluation(path: Path, result: dict) -> None:
    try:
        path.write_text(json.dumps(result, indent=2))
    except OSError as exc:
        raise OutputError(f"cannot write {path} ({exc.strerror or exc}): the run folder must be writable") from None
