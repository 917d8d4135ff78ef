"""Is a class ambiguous for this network, and does the back end's choice matter for it? One row per
class of a finished run (`python -m workbench.failures RUN --by-class` prints it, writes
ambiguity.parquet and plots/ambiguity.png; notebooks/ambiguity_failures.ipynb loads them).

Per class (the tables' `object`), over its observations (frame x object with hypotheses):
  observations     how many
  modes_mean       distinct modes of an observation's N hypotheses, on average: the fewest groups
  modes_max        they split into with any two in a group within the close threshold of each other
  multimodal       by the class's own metric (ADD-S for the classes scored with it, ADD otherwise: a
                   symmetric object's look-alike poses are one mode); multimodal: the share of
                   observations with two or more modes. Needs objects.parquet (the run's model
                   points, written by every run since it existed).
  best_changes     the share of consecutive observations (of the same object) where the best
                   hypothesis changed to one more than the close threshold better than the one that
                   was best before: how often "which branch" really changes along the run
  top_is_best, mean_top_weight, ece, log_loss
                   the weights as a forecast of the best (workbench.core.uncertainty.reliability), over the
                   observations with all N hypotheses
  kept_excess_median_m
                   median ADD(-S) of the back end's kept (final) branch minus the best one's
  <kind>           observations of each failure kind (workbench.analysis.failures: broken, missed, far, null,
                   off_map, and the other switch classes)
Without ground truth only the modes and null/off_map are there; the others are null and `absent`
says why. The figure: one row per class over the frames, the ADD(-S) of the best, the kept and the
top-weight hypothesis, the close threshold dashed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from workbench.analysis.failures import FAILURE_KINDS, SWITCH_KINDS, Failures
from workbench.analysis.tables import OBJECT_COLUMNS, backend_view
from workbench.core.geometry import pose_from_quat
from workbench.core.layout import RunFolder, read_table
from workbench.core.metrics import nearest_tree
from workbench.core.records import POSE_COLUMNS
from workbench.core.uncertainty import reliability

MODE_POINTS = 200  # model points per class for the modes (a subsample: modes need centimetres, not the metric's last digit)
KIND_COLUMNS = (*SWITCH_KINDS, *(k for k in FAILURE_KINDS if k != "switched"))
TRUTH_COLUMNS = ("best_changes", "top_is_best", "mean_top_weight", "ece", "log_loss", "kept_excess_median_m")


@dataclass
class AmbiguityReport:
    backend: str
    adds_ok_m: float
    classes: pl.DataFrame  # one row per class: see the module docstring
    series: pl.DataFrame  # frame, object, modes, best_add_s_m, kept_add_s_m, top_add_s_m: the figure's lines
    absent: dict[str, str]  # column -> why it is null


def class_report(folder: Path, f: Failures) -> AmbiguityReport:
    """The by-class report of a finished run folder, for the back end and threshold of `f`
    (`workbench.analysis.failures.find_failures`, which checks the folder)."""
    view = backend_view(folder, f.backend).sort("frame", "object", "hypothesis")
    absent: dict[str, str] = {}
    obs = _observations(view)
    modes, why = observation_modes(folder, view, f.adds_ok_m)
    if modes is None:
        absent["modes"] = why
        obs = obs.with_columns(pl.lit(None, pl.Int64).alias("modes"))
    else:
        obs = obs.join(modes, on=["frame", "object"], how="left")
    truth = obs["best_add_s_m"].null_count() < obs.height
    if not truth:
        absent |= dict.fromkeys(TRUTH_COLUMNS, "the run has no ground-truth object poses")
    rows = []
    for (obj,), g in obs.sort("frame").group_by("object", maintain_order=True):
        rows.append({"object": obj, **_mode_stats(g), **(_truth_stats(g, f.adds_ok_m) if truth else dict.fromkeys(TRUTH_COLUMNS))})
    classes = pl.DataFrame(rows, schema_overrides=dict.fromkeys(TRUTH_COLUMNS, pl.Float64)) if rows else pl.DataFrame({"object": []})
    counts = f.counts_by_class()  # a column per kind with rows
    n = {k: dict(zip(counts["object"], counts[k])) for k in counts.columns if k in KIND_COLUMNS}
    classes = classes.with_columns(
        pl.col("object").replace_strict(n.get(k, {}), default=0, return_dtype=pl.Int64).alias(k) for k in KIND_COLUMNS if k not in f.absent
    ).sort("object")
    absent |= {k: why for k, why in f.absent.items() if k in KIND_COLUMNS}
    series = obs.select("frame", "object", "modes", "best_add_s_m", "kept_add_s_m", "top_add_s_m").sort("object", "frame")
    return AmbiguityReport(f.backend, f.adds_ok_m, classes, series, absent)


def _observations(view: pl.DataFrame) -> pl.DataFrame:
    """One row per observation: its best, kept and top-weight ADD(-S), and its N weights and errors."""
    return view.group_by("frame", "object").agg(
        pl.len().alias("n"),
        pl.col("add_s_m").min().alias("best_add_s_m"),
        pl.col("hypothesis").sort_by("add_s_m").first().alias("best"),
        pl.col("add_s_m").filter(pl.col("active_final").fill_null(False)).first().alias("kept_add_s_m"),
        pl.col("add_s_m").sort_by("weight", descending=True).first().alias("top_add_s_m"),
        pl.col("weight"),
        pl.col("add_s_m"),
    )


def _mode_stats(g: pl.DataFrame) -> dict:
    m = g["modes"].drop_nulls()
    return {
        "observations": g.height,
        "modes_mean": float(m.mean()) if m.len() else None,
        "modes_max": int(m.max()) if m.len() else None,
        "multimodal": float((m >= 2).mean()) if m.len() else None,
    }


def _truth_stats(g: pl.DataFrame, adds_ok_m: float) -> dict:
    n = int(g["n"].max())
    full = g.filter((pl.col("n") == n) & pl.col("best_add_s_m").is_not_null())
    out: dict = dict.fromkeys(TRUTH_COLUMNS)
    if full.height:
        err, w = np.stack(full["add_s_m"].to_list()), np.stack(full["weight"].to_list())
        r = reliability(w, err.argmin(axis=1))
        out |= {k: r[k] for k in ("top_is_best", "mean_top_weight", "ece", "log_loss")}
        # the best changes where the slot that was best before is now worse than the best by more than the threshold
        before = err[:-1].argmin(axis=1)
        worse = err[1:][np.arange(len(before)), before] - err[1:].min(axis=1)
        out["best_changes"] = float((worse > adds_ok_m).mean()) if len(before) else None
    excess = (g["kept_add_s_m"] - g["best_add_s_m"]).drop_nulls()
    out["kept_excess_median_m"] = float(excess.median()) if excess.len() else None
    return out


def observation_modes(folder: Path, view: pl.DataFrame, adds_ok_m: float) -> tuple[pl.DataFrame | None, str]:
    """(frame, object, modes) of every observation, or (None, why) where the run folder has no
    model points (objects.parquet, written by runs since the by-class report)."""
    run = RunFolder(folder)
    if not run.objects.is_file():
        return None, f"{run.objects} is missing (a run folder written before it was); run again to count the modes"
    objects = read_table(run.objects, OBJECT_COLUMNS)
    out = []
    for (obj,), g in view.group_by("object"):
        row = objects.filter(pl.col("object") == obj)
        if not row.height:
            continue
        points = np.asarray(row["points"][0], dtype=np.float64).reshape(-1, 3)
        points = points[:: max(1, len(points) // MODE_POINTS)]
        g = g.sort("frame", "hypothesis")
        n = g.group_by("frame").len()
        for (count,), part in g.join(n, on="frame").group_by("len"):
            q = part.sort("frame", "hypothesis").select(POSE_COLUMNS).to_numpy()
            poses = pose_from_quat(q[:, :4], q[:, 4:]).reshape(-1, count, 4, 4)
            close = pairwise_add(poses, points, bool(row["adds"][0])) <= adds_ok_m
            modes = fewest_groups(close)
            out.append(pl.DataFrame({"frame": part["frame"].unique(maintain_order=True), "object": obj, "modes": modes}))
    return (pl.concat(out) if out else pl.DataFrame(schema={"frame": pl.Int64, "object": pl.String, "modes": pl.Int64})), ""


def fewest_groups(close: np.ndarray) -> np.ndarray:
    """(S,) for (S, N, N) symmetric "close" matrices: the fewest groups each set's N items split
    into with every two items of a group close (a minimum clique cover, found exactly: N is the
    number of hypotheses, and each distinct pattern is solved once)."""
    S, N = close.shape[:2]
    iu = np.triu_indices(N, 1)
    keys, inverse = np.unique(close[:, iu[0], iu[1]], axis=0, return_inverse=True)
    counts = np.empty(len(keys), dtype=np.int64)
    for k, key in enumerate(keys):
        adj = np.eye(N, dtype=bool)
        adj[iu], adj[iu[::-1]] = key, key
        counts[k] = _clique_cover(adj)
    return counts[inverse.ravel()]


def _clique_cover(adj: np.ndarray) -> int:
    best = len(adj)

    def place(i: int, groups: list[list[int]]) -> None:
        nonlocal best
        if len(groups) >= best:
            return
        if i == len(adj):
            best = len(groups)
            return
        for g in groups:
            if all(adj[i, j] for j in g):
                g.append(i)
                place(i + 1, groups)
                g.pop()
        groups.append([i])
        place(i + 1, groups)
        groups.pop()

    place(0, [])
    return best


def pairwise_add(poses: np.ndarray, points: np.ndarray, symmetric: bool) -> np.ndarray:
    """(S, N, N) ADD (ADD-S where `symmetric`) between the N poses of each of S sets: entry (i, j)
    scores pose i against pose j as the truth (metrics.hypothesis_errors' definitions), made
    symmetric by the larger of the two directions (a distance to group by)."""
    S, N = poses.shape[:2]
    R, t = poses[..., :3, :3], poses[..., :3, 3]
    moved = np.swapaxes(R @ points.T, -1, -2) + t[..., None, :]  # (S, N, P, 3)
    out = np.zeros((S, N, N))
    tree = nearest_tree(points) if symmetric else None
    for i in range(N):
        if tree is None:
            for j in range(i + 1, N):
                out[:, i, j] = out[:, j, i] = np.linalg.norm(moved[:, i] - moved[:, j], axis=-1).mean(axis=-1)
            continue
        # every pose's points (each the "truth") in pose i's object frame: R_i^T (x - t_i)
        local = (moved - t[:, i, None, None, :]) @ R[:, i, None]  # (S, N, P, 3): row vectors times R_i = R_i^T x
        d, _ = tree.query(np.ascontiguousarray(local.reshape(-1, 3)), k=1)
        out[:, i, :] = d.reshape(S, N, -1).mean(axis=-1)
    return np.maximum(out, out.transpose(0, 2, 1))


def write_report(r: AmbiguityReport, folder: Path) -> tuple[Path, Path | None]:
    """ambiguity.parquet (the per-class table) and plots/ambiguity.png (None where there is nothing to draw)."""
    from workbench.core.errors import OutputError

    run = RunFolder(folder)
    try:
        r.classes.write_parquet(run.ambiguity)
        png = None
        if r.series.height and r.series["best_add_s_m"].null_count() < r.series.height:
            from workbench.analysis import plots

            run.plots.mkdir(exist_ok=True)
            png = run.plots / "ambiguity.png"
            plots.ambiguity(png, r.series, r.adds_ok_m, r.backend)
    except OSError as exc:
        raise OutputError(f"cannot write the by-class report under {folder} ({exc.strerror or exc}): the run folder must be writable") from None
    return run.ambiguity, png


def report_text(r: AmbiguityReport) -> str:
    """The per-class table as text, one line per class."""
    c = r.classes
    head = f"ambiguity per class ({r.backend}; close = within {r.adds_ok_m:g} m)"
    cols = [k for k in c.columns if k != "object"]
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    width = max([len("class"), *(len(o) for o in c["object"])]) if c.height else 5
    lines = [head, "  ".join([f"{'class':<{width}}", *(f"{k:>12}" for k in cols)])]
    for row in c.iter_rows(named=True):
        lines.append("  ".join([f"{row['object']:<{width}}", *(f"{fmt(row[k]):>12}" for k in cols)]))
    for k, why in r.absent.items():
        lines.append(f"{k}: absent: {why}")
    return "\n".join(lines)
