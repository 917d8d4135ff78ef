"""External hypotheses: any network's output, as a table (parquet or CSV) with the columns of
hypotheses.parquet: frame, object, hypothesis, qw, qx, qy, qz, tx, ty, tz (camera->object,
metres) and an optional weight. A table with an `image_id` column (a run's own hypotheses.parquet)
is keyed on it, the dataset's stable frame id, rather than on the run's frame position.

Rows that cannot be a pose (NaN, zero-norm quaternion, unknown object, a missing key) are dropped
and counted; a table with a `backend` column (a run's own hypotheses.parquet) is read for one back
end; two rows with the same (frame, object, hypothesis) are an error;
non-unit quaternions are normalised (counted too); a weight of 0 or below, a missing column or a column of the wrong
type stops the run with a message naming it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import polars as pl

from workbench.core.errors import InputError
from workbench.core.geometry import pose_from_quat
from workbench.core.records import POSE_COLUMNS, Frame, PoseHypotheses

log = logging.getLogger("workbench.frontends.file")

REQUIRED = ("frame", "object", "hypothesis", *POSE_COLUMNS)
NUMERIC = POSE_COLUMNS


class HypothesisFileError(InputError):
    pass


def read_hypotheses(
    path: Path, known_objects: set[str] | None = None, n_frames: int | None = None
) -> tuple[dict[int, list[PoseHypotheses]], dict[str, int]]:
    """See _read_hypotheses; a panic in the table library (Rust) on odd data becomes an error naming the file."""
    try:
        return _read_hypotheses(Path(path), known_objects, n_frames)
    except pl.exceptions.PanicException as exc:
        raise HypothesisFileError(f"{path}: the table could not be read ({str(exc).splitlines()[0][:100]})") from None


def _read_hypotheses(path: Path, known_objects: set[str] | None, n_frames: int | None) -> tuple[dict[int, list[PoseHypotheses]], dict[str, int]]:
    """{frame: [PoseHypotheses]} and counts of what was dropped or fixed. With `n_frames`, rows
    of frames outside 0..n_frames-1 are skipped (and counted) before any pose is built, so a
    huge table costs memory for the frames the run uses only."""
    path = Path(path)
    df, pushed_down = _load_table(path, n_frames)
    if "image_id" in df.columns:  # keyed on the dataset's own ids: the run positions may differ
        df = df.drop("frame", strict=False).rename({"image_id": "frame"})
        n_frames = None
    df = _checked_table(path, df)
    counts = {"rows": df.height + pushed_down, "outside_run": pushed_down}
    if n_frames is not None:
        inside = df.filter(pl.col("frame").is_null() | pl.col("frame").is_between(0, n_frames - 1))
        counts["outside_run"] += df.height - inside.height
        df = inside
    counts |= {
        "dropped_nan": 0,
        "dropped_zero_norm": 0,
        "dropped_unknown_object": 0,
        "normalised": 0,
        "dropped_bad_weight": 0,
        "dropped_missing_key": 0,
    }
    vals, keep = _pose_values(df, counts)
    if known_objects is not None:
        unknown = ~df["object"].is_in(list(known_objects)).fill_null(False).to_numpy().astype(bool)
        counts["dropped_unknown_object"] = int((keep & unknown).sum())
        keep &= ~unknown
    frames = df["frame"].fill_null(-1).to_numpy()
    objects = df["object"].fill_null("").to_list()
    hyp_idx = df["hypothesis"].fill_null(-1).to_numpy()
    w = df["weight"].to_numpy().astype(np.float64) if "weight" in df.columns else None
    if w is not None:
        _refuse_nonpositive_weights(path, w, keep, frames, objects, hyp_idx)
        bad = keep & ~(np.isfinite(w) & (w < 1e12))
        counts["dropped_bad_weight"] = int(bad.sum())
        keep &= ~bad
    out = _grouped(vals, keep, frames, objects, hyp_idx, w, _covariances(df, counts))
    dropped = {k: v for k, v in counts.items() if k not in ("rows", "outside_run") and v}
    if dropped:
        log.warning("%s: %s", path, ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items()))
    return out, counts


def _load_table(path: Path, n_frames: int | None) -> tuple[pl.DataFrame, int]:
    """The table, and how many rows of frames outside 0..n_frames-1 the parquet reader left in the file."""
    if not path.is_file():
        raise HypothesisFileError(f"{path}: hypotheses file does not exist")
    try:
        if path.suffix == ".parquet":  # pyarrow: polars' reader panics (Rust) on some damaged files
            import pyarrow.parquet as pq

            pf = pq.ParquetFile(path)
            total = pf.metadata.num_rows
            table = None
            if (
                n_frames is not None and "image_id" not in pf.schema_arrow.names
            ):  # only the run's frames leave the file (bounded memory for huge tables)
                try:
                    table = pq.read_table(path, filters=[("frame", ">=", 0), ("frame", "<", n_frames)])
                except Exception:
                    table = None  # no integer frame column: read it all, the checks below say what is wrong
            df = pl.from_arrow(table if table is not None else pq.read_table(path))
            return df, (total - df.height if table is not None else 0)
        return pl.read_csv(path, infer_schema_length=None, encoding="utf8-lossy"), 0  # bad UTF-8 in names: replaced, not a panic later
    except (Exception, pl.exceptions.PanicException) as exc:
        raise HypothesisFileError(
            f"{path}: cannot read as {'parquet' if path.suffix == '.parquet' else 'CSV'} ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})"
        ) from None


def _checked_table(path: Path, df: pl.DataFrame) -> pl.DataFrame:
    """The columns and their types checked (an error names the column), one back end's copy, unique keys."""
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise HypothesisFileError(f"{path}: missing column(s) {', '.join(missing)} (need {', '.join(REQUIRED)}[, weight])")
    for c in ("frame", "hypothesis"):
        if not df.schema[c].is_integer():
            raise HypothesisFileError(f"{path}: column '{c}' must hold integers, found {df.schema[c]}")
    for c in NUMERIC + (("weight",) if "weight" in df.columns else ()):
        if not df.schema[c].is_numeric():
            raise HypothesisFileError(f"{path}: column '{c}' must be numeric, found {df.schema[c]}")
    if df.schema["object"] != pl.String:
        df = df.with_columns(pl.col("object").cast(pl.String))
    if "backend" in df.columns:
        # a run's own hypotheses.parquet repeats the front end's hypotheses once per back end: read one copy
        names = sorted(str(b) for b in df["backend"].drop_nulls().unique().to_list())
        if names:
            df = df.filter(pl.col("backend").cast(pl.String) == names[0])
    dup = df.filter(pl.struct("frame", "object", "hypothesis").is_duplicated() & pl.col("frame").is_not_null())
    if dup.height:
        r = dup.row(0, named=True)
        raise HypothesisFileError(
            f"{path}: {dup.height} rows share a key, e.g. frame {r['frame']}, object {r['object']!r}, hypothesis {r['hypothesis']} "
            "(each (frame, object, hypothesis) must appear once)"
        )
    return df


def _pose_values(df: pl.DataFrame, counts: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """The rows' qw..tz with unit quaternions, and which rows can be a pose (the others counted)."""
    vals = df.select(NUMERIC).cast(pl.Float64).to_numpy().astype(np.float64)
    missing_key = df.select(pl.any_horizontal(pl.col("frame", "hypothesis", "object").is_null())).to_series().to_numpy()
    finite = np.all(np.isfinite(vals), axis=1) & (np.abs(vals).max(axis=1, initial=0) < 1e12)  # beyond: overflow, not a pose
    q = np.where(finite[:, None], vals[:, :4], 0.0)
    qn = np.linalg.norm(q, axis=1)
    zero = finite & (qn < 1e-8)
    counts["dropped_missing_key"] = int(missing_key.sum())
    counts["dropped_nan"] = int((~finite & ~missing_key).sum())
    counts["dropped_zero_norm"] = int((zero & ~missing_key).sum())
    counts["normalised"] = int((finite & ~zero & ~missing_key & (np.abs(qn - 1) > 1e-3)).sum())
    keep = finite & ~zero & ~missing_key
    vals[keep, :4] /= qn[keep, None]
    return vals, keep


def _refuse_nonpositive_weights(path: Path, w: np.ndarray, keep: np.ndarray, frames: np.ndarray, objects: list, hyp_idx: np.ndarray) -> None:
    nonpos = keep & np.isfinite(w) & (w <= 0)
    if nonpos.any():
        i = int(np.nonzero(nonpos)[0][0])
        raise HypothesisFileError(
            f"{path}: row {i + 1} (frame {frames[i]}, object {objects[i]!r}, hypothesis {hyp_idx[i]}) has weight {w[i]:g}: "
            f"weights must be > 0 ({int(nonpos.sum())} such rows; drop a hypothesis instead of giving it weight 0)"
        )


def _covariances(df: pl.DataFrame, counts: dict[str, int]) -> np.ndarray | None:
    """(rows, 6, 6) from a `covariance` column (36 values a row, gtsam's Pose3 local coordinates, as a
    run's hypotheses.parquet writes it), NaN rows where a row has none or a bad one; None without the column."""
    from workbench.core.layout import COVARIANCE_COLUMN

    if COVARIANCE_COLUMN not in df.columns or not isinstance(df.schema[COVARIANCE_COLUMN], pl.List):
        return None
    out = np.full((df.height, 6, 6), np.nan)
    for i, c in enumerate(df[COVARIANCE_COLUMN].to_list()):
        if c is not None and len(c) == 36:
            m = np.asarray(c, dtype=np.float64).reshape(6, 6)
            if np.all(np.isfinite(m)) and np.allclose(m, m.T, rtol=1e-6, atol=1e-12) and np.linalg.eigvalsh(m)[0] > 0:
                out[i] = m
                continue
        counts["fixed_covariance"] = counts.get("fixed_covariance", 0) + 1
    return out


def _grouped(
    vals: np.ndarray, keep: np.ndarray, frames: np.ndarray, objects: list, hyp_idx: np.ndarray, w: np.ndarray | None, covs: np.ndarray | None = None
) -> dict[int, list[PoseHypotheses]]:
    """The kept rows as one PoseHypotheses per (frame, object), hypotheses in index order."""
    idx = np.nonzero(keep)[0]
    obj_arr = np.array(objects, dtype=object)[idx]
    codes = {o: i for i, o in enumerate(sorted(set(obj_arr.tolist())))}
    ocode = np.array([codes[o] for o in obj_arr], dtype=np.int64)
    order = np.lexsort((hyp_idx[idx], ocode, frames[idx]))  # by frame, object, hypothesis
    idx, ocode = idx[order], ocode[order]
    poses = pose_from_quat(vals[idx, :4], vals[idx, 4:]) if len(idx) else np.zeros((0, 4, 4))
    key_f = frames[idx]
    starts = np.nonzero(np.r_[True, (key_f[1:] != key_f[:-1]) | (ocode[1:] != ocode[:-1])])[0] if len(idx) else np.array([], int)
    ends = np.r_[starts[1:], len(idx)]
    out: dict[int, list[PoseHypotheses]] = {}
    for a0, b0 in zip(starts, ends):
        weights = None if w is None else w[idx[a0:b0]]
        c = None if covs is None else covs[idx[a0:b0]]
        c = None if c is None or np.isnan(c).any() else c  # a set with any hypothesis lacking one gets the fixed covariance
        out.setdefault(int(key_f[a0]), []).append(PoseHypotheses(objects[idx[a0]], poses[a0:b0], weights, c))
    return out


class FileFrontend:
    name = "file"

    def __init__(self, path: Path, known_objects: set[str] | None = None, n_frames: int | None = None):
        self.path = Path(path)
        self.by_image_id = _has_column(self.path, "image_id")
        self.by_frame, self.counts = read_hypotheses(self.path, known_objects, n_frames)

    def __str__(self) -> str:
        return f"hypotheses file {self.path}"

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        return self.by_frame.get(frame.image_id if self.by_image_id else frame.index, [])

    def describe(self) -> dict:
        return {"path": str(self.path), "counts": dict(self.counts)}


def _has_column(path: Path, name: str) -> bool:
    try:
        if path.suffix == ".parquet":
            import pyarrow.parquet as pq

            return name in pq.ParquetFile(path).schema_arrow.names
        with open(path, encoding="utf8", errors="replace") as f:
            return name in [c.strip().strip('"') for c in f.readline().split(",")]
    except Exception:
        return False  # unreadable: read_hypotheses says why


def make_file_frontend(dataset, options, seed: int = 0) -> FileFrontend:
    from workbench.datasets.base import DatasetError

    if options.hypotheses is None:
        raise DatasetError("--frontend file needs --hypotheses FILE")
    try:
        return FileFrontend(options.hypotheses, set(dataset.models), len(dataset))
    except HypothesisFileError as exc:
        raise DatasetError(str(exc)) from None
