"""External hypotheses: any network's output, as a table (parquet or CSV) with the columns of
hypotheses.parquet: frame, object, hypothesis, qw, qx, qy, qz, tx, ty, tz (camera->object,
metres) and an optional weight.

Rows that cannot be a pose (NaN, zero-norm quaternion, unknown object) are dropped and counted;
non-unit quaternions are normalised (counted too); a weight of 0 or below, a missing column or a column of the wrong
type stops the run with a message naming it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import polars as pl

from workbench.geometry import pose_from_quat
from workbench.records import Frame, PoseHypotheses

log = logging.getLogger("workbench.frontends.file")

REQUIRED = ("frame", "object", "hypothesis", "qw", "qx", "qy", "qz", "tx", "ty", "tz")
NUMERIC = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")


class HypothesisFileError(ValueError):
    pass


def read_hypotheses(path: Path, known_objects: set[str] | None = None) -> tuple[dict[int, list[PoseHypotheses]], dict[str, int]]:
    """{frame: [PoseHypotheses]} and counts of what was dropped or fixed."""
    path = Path(path)
    if not path.is_file():
        raise HypothesisFileError(f"{path}: hypotheses file does not exist")
    try:
        df = pl.read_parquet(path) if path.suffix == ".parquet" else pl.read_csv(path, infer_schema_length=None)
    except Exception as exc:
        raise HypothesisFileError(f"{path}: cannot read as {'parquet' if path.suffix == '.parquet' else 'CSV'} ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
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
    counts = {"rows": df.height, "dropped_nan": 0, "dropped_zero_norm": 0, "dropped_unknown_object": 0, "normalised": 0, "dropped_bad_weight": 0}
    vals = df.select(NUMERIC).to_numpy().astype(np.float64)
    finite = np.all(np.isfinite(vals), axis=1)
    qn = np.linalg.norm(np.where(np.isfinite(vals[:, :4]), vals[:, :4], 0.0), axis=1)
    zero = finite & (qn < 1e-8)
    counts["dropped_nan"] = int((~finite).sum())
    counts["dropped_zero_norm"] = int(zero.sum())
    counts["normalised"] = int((finite & ~zero & (np.abs(qn - 1) > 1e-3)).sum())
    keep = finite & ~zero
    if known_objects is not None:
        unknown = ~df["object"].is_in(list(known_objects)).to_numpy()
        counts["dropped_unknown_object"] = int((keep & unknown).sum())
        keep &= ~unknown
    frames = df["frame"].to_numpy()
    objects = df["object"].to_list()
    hyp_idx = df["hypothesis"].to_numpy()
    w = df["weight"].to_numpy().astype(np.float64) if "weight" in df.columns else None
    if w is not None:
        nonpos = keep & np.isfinite(w) & (w <= 0)
        if nonpos.any():
            i = int(np.nonzero(nonpos)[0][0])
            raise HypothesisFileError(
                f"{path}: row {i + 1} (frame {frames[i]}, object {objects[i]!r}, hypothesis {hyp_idx[i]}) has weight {w[i]:g}: "
                f"weights must be > 0 ({int(nonpos.sum())} such rows; drop a hypothesis instead of giving it weight 0)"
            )
        bad = keep & ~np.isfinite(w)
        counts["dropped_bad_weight"] = int(bad.sum())
        keep &= ~bad
    groups: dict[tuple[int, str], list[int]] = {}
    for i in np.nonzero(keep)[0]:
        groups.setdefault((int(frames[i]), objects[i]), []).append(int(i))
    out: dict[int, list[PoseHypotheses]] = {}
    for (f, obj), idx in sorted(groups.items()):
        idx = sorted(idx, key=lambda i: hyp_idx[i])
        poses = np.stack([pose_from_quat(vals[i, :4], vals[i, 4:]) for i in idx])
        weights = None if w is None else w[idx]
        out.setdefault(f, []).append(PoseHypotheses(obj, poses, weights))
    dropped = {k: v for k, v in counts.items() if k != "rows" and v}
    if dropped:
        log.warning("%s: %s", path, ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items()))
    return out, counts


class FileFrontend:
    name = "file"

    def __init__(self, path: Path, known_objects: set[str] | None = None):
        self.path = Path(path)
        self.by_frame, self.counts = read_hypotheses(self.path, known_objects)

    def __str__(self) -> str:
        return f"hypotheses file {self.path}"

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        return self.by_frame.get(frame.index, [])
