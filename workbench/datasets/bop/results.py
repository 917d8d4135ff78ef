"""The BOP results CSV (bop19: the columns RESULT_COLUMNS, R 9 values row-major, t in mm), read and
written as the toolkit's load_bop_results / save_bop_results, and the ids the rows of a run carry
for any dataset (`bop_obj_ids`, `bop_scene_id`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from workbench.core.errors import InputError
from workbench.core.geometry import make_pose
from workbench.core.records import PoseHypotheses
from workbench.datasets.base import Dataset
from workbench.datasets.bop.inout import MM, as_rotation, write_text

log = logging.getLogger("workbench.bop")

RESULT_COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
RESULTS_HEADER = ",".join(RESULT_COLUMNS)  # the one place the header is spelled


class BopResultsError(InputError):
    """A BOP results file that cannot be read at all (missing, no header columns)."""


@dataclass
class BopResult:
    """One row of a BOP results CSV (bop19 format)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_co: np.ndarray  # 4x4, metres
    time: float = -1.0  # seconds for the image; -1 = not measured (allowed by the toolkit)


def is_bop_results_file(path: Path) -> bool:
    """Does the file start with the results header (spaces ignored)? A file without one is not
    recognised, though read_bop_results reads it."""
    try:
        with open(path, encoding="utf8", errors="replace") as f:
            return f.readline().replace(" ", "").startswith(",".join(RESULT_COLUMNS[:3]))
    except OSError:
        return False  # the reader says what is wrong with the file


def read_bop_results(path: Path) -> tuple[list[BopResult], dict[str, int]]:
    """Rows of a BOP results CSV (RESULT_COLUMNS; R 9 values row-major, t in mm, space-separated
    inside their fields) and counts of the rows dropped: wrong field count or a
    field that is not a number (bad_fields), NaN / infinite values (nan), R not a rotation within
    inout.ROTATION_TOL (not_rotation). The header may be left out, as the toolkit allows; `time` is optional."""
    path = Path(path)
    if not path.is_file():
        raise BopResultsError(f"{path}: BOP results file does not exist")
    try:
        lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise BopResultsError(f"{path}: cannot read ({exc.strerror})") from None
    lines = [(n, ln) for n, ln in enumerate(lines, 1) if ln.strip()]
    if lines:
        lines[0] = (lines[0][0], lines[0][1].lstrip("\ufeff"))
    cols = list(RESULT_COLUMNS)
    if lines and not lines[0][1].split(",")[0].strip().lstrip("-").isdigit():
        cols = [c.strip() for c in lines.pop(0)[1].split(",")]
        missing = [c for c in RESULT_COLUMNS[:6] if c not in cols]
        if missing:
            raise BopResultsError(f"{path}: header lacks column(s) {', '.join(missing)} (need {RESULTS_HEADER})")
    at = {c: cols.index(c) for c in RESULT_COLUMNS if c in cols}
    counts = {"rows": len(lines), "dropped_bad_fields": 0, "dropped_nan": 0, "dropped_not_rotation": 0}
    rows = []
    for lineno, line in lines:
        f = line.split(",")
        try:
            if len(f) != len(cols):
                raise ValueError
            ids = [int(f[at[c]]) for c in ("scene_id", "im_id", "obj_id")]
            score = float(f[at["score"]])
            R = np.array([float(v) for v in f[at["R"]].split()])
            t = np.array([float(v) for v in f[at["t"]].split()])
            run_time = float(f[at["time"]]) if "time" in at else -1.0
            if R.size != 9 or t.size != 3:
                raise ValueError
        except ValueError:
            counts["dropped_bad_fields"] += 1
            continue
        if not (np.isfinite(score) and np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.abs(t).max() < 1e9):
            counts["dropped_nan"] += 1
            continue
        try:
            R = as_rotation(R, "R")
        except ValueError:
            counts["dropped_not_rotation"] += 1
            continue
        rows.append(BopResult(ids[0], ids[1], ids[2], score, make_pose(R, t / MM), run_time))
    dropped = {k: v for k, v in counts.items() if k != "rows" and v}
    if dropped:
        log.warning("%s: %s", path, ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items()))
    return rows, counts


def _result_line(r: BopResult) -> str:
    R = " ".join(repr(float(v)) for v in r.T_co[:3, :3].reshape(-1))
    t = " ".join(repr(float(v) * MM) for v in r.T_co[:3, 3])
    run_time = repr(float(r.time)) if r.time >= 0 else "-1"
    return f"{r.scene_id},{r.im_id},{r.obj_id},{float(r.score)!r},{R},{t},{run_time}"


def write_bop_results(path: Path, rows: Iterable[BopResult]) -> None:
    """A results CSV the toolkit's load_bop_results reads (t in mm, time -1 where not measured)."""
    write_text(Path(path), "\n".join([RESULTS_HEADER, *map(_result_line, rows)]) + "\n")


class BopResultsStream:
    """A results CSV written frame by frame (a killed run keeps the frames it finished)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf8")
        self._f.write(RESULTS_HEADER + "\n")

    def add(self, rows: Iterable[BopResult]) -> None:
        lines = [_result_line(r) for r in rows]
        if lines:
            self._f.write("\n".join(lines) + "\n")
            self._f.flush()

    def close(self) -> None:
        self._f.close()


# --- the ids of a run's rows ----------------------------------------------------------------


def bop_scene_id(dataset: Dataset) -> int:
    """The scene id a dataset's results rows carry (`Dataset.scene_id`): a BOP dataset's own, a
    YCB-Video video's number (BOP's ycbv scene i is video i), else 0 (the built-in scene as
    `generate --format bop` writes it)."""
    return int(dataset.scene_id)


def bop_result_rows(scene_id: int, im_id: int, hypotheses: Iterable[PoseHypotheses], obj_ids: dict[str, int], time: float = -1.0) -> list[BopResult]:
    """Every hypothesis of one image as a results row; score = its weight (equal weights where none)."""
    rows = []
    for h in hypotheses:
        if h.object not in obj_ids:
            raise InputError(f"object {h.object!r} has no BOP obj_id (known: {', '.join(sorted(obj_ids)) or 'none'})")
        for T, w in zip(h.poses, h.weights_or_equal()):
            rows.append(BopResult(int(scene_id), int(im_id), obj_ids[h.object], float(w), np.array(T, dtype=np.float64), time))
    return rows


def bop_obj_ids(dataset: Dataset) -> dict[str, int]:
    """name -> BOP obj_id: a BOP dataset's own ids, else class index + 1 (YCB-Video class i is ycbv obj_id i)."""
    return dict(dataset.obj_ids)
