"""python -m workbench.compare RUN_A RUN_B [RUN_C ...] — what changed between runs over the same frames.

Runs of the same dataset and frames (two front ends, N = 5 against N = 1, --icp on and off, the null
component on and off, iSAM2 against fixed-lag, two models), compared from their run folders:
  per back end     every summary.json metric side by side, with its ratio to the first run
  per observation  (frame, object): each run's best, top-weight and active hypothesis ADD(-S) and the
                   branch the back end (--backend, default max-mixture) chose
  per failure kind of `workbench.analysis.failures` (switched, missed, far, null): the observations that fail
                   in one run and not in the other, each with the command that opens the combined
                   recording there
  per class        best-of-N ADD(-S) AUC (PoseCNN protocol) and how often each run's choice was the
                   better one
Runs over other frames, datasets or objects are refused with one line saying what differs. Two
`workbench.batch` folders compare video by video, plus the merged per-class table. Writes
OUT/compare.json and OUT/compare.parquet (the per-observation table); --recording also OUT/compare.rrd
(each run under /run/<label>/, one `frame` timeline; `workbench.recording.comparison`), --open F opens it
at frame F. Labels (--label) default to what differs between the runs' options (summary.json).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from workbench.analysis.failures import ADDS_OK_YCB_M, FAILURE_KINDS, Failures, find_failures
from workbench.backend.builtins import MAX_MIXTURE
from workbench.core import runlock
from workbench.core.entities import bad_run_label
from workbench.core.errors import InputError
from workbench.core.layout import finished_run, read_table
from workbench.core.metrics import auc, scaled_threshold
from workbench.core.summary import METRIC_LABELS, METRICS, RunSummary, read_summary

KEY = ["frame", "object"]
BATCH_SUMMARY = "dataset_summary.json"  # workbench.batch.merge.SUMMARY_JSON (batch imports Ray-free merge; so may we)


class CompareError(InputError):
    """Runs that cannot be compared (other frames, datasets, objects), said in one line."""


@dataclass
class Run:
    label: str
    folder: Path
    summary: RunSummary
    hypotheses: pl.DataFrame  # frame, image_id, object, hypothesis, weight, add_s_m
    choices: pl.DataFrame  # backend, frame, object, hypothesis, active_final
    annotations: pl.DataFrame  # frame, object

    @property
    def scale(self) -> float:
        return float(self.summary.object_scale)


@dataclass
class Comparison:
    runs: list[Run]
    backend: str
    metrics: pl.DataFrame  # backend, metric, <label>..., ratio <label>...
    observations: pl.DataFrame  # frame, object, then per run: best/top/active ADD(-S), active branch
    failures: dict[str, pl.DataFrame]  # kind -> frame, object, fails_in, not_in
    classes: pl.DataFrame  # object, auc <label>..., better <label> (vs the first run)
    open_frame: int | None  # where the runs' active errors differ most
    videos: list[str] = field(default_factory=list)  # batches: the videos compared

    @property
    def labels(self) -> list[str]:
        return [r.label for r in self.runs]


def load_run(folder: Path, label: str | None = None) -> Run:
    folder = Path(folder)
    runlock.refuse_if_running(folder, "compare")
    run = finished_run(folder, "compare", ("hypotheses", "choices", "annotations", "summary"))
    hyp = read_table(run.hypotheses, ("frame", "image_id", "object", "hypothesis", "weight", "add_s_m")).select(
        "frame", "image_id", "object", "hypothesis", "weight", "add_s_m"
    )
    ch = read_table(run.choices, ("backend", "frame", "object", "hypothesis", "active_final")).select(
        "backend", "frame", "object", "hypothesis", "active_final"
    )
    ann = read_table(run.annotations, ("frame", "object")).select(KEY)
    return Run(label or folder.name, folder, read_summary(run.summary), hyp, ch, ann)


def check_comparable(runs: list[Run]) -> None:
    """The same dataset, frames (image ids) and annotated objects, or a CompareError saying which differs."""
    a = runs[0]
    for b in runs[1:]:
        where = f"{b.folder} and {a.folder} cannot be compared"
        if a.summary.dataset != b.summary.dataset:
            raise CompareError(f"{where}: other datasets ({b.summary.dataset} vs {a.summary.dataset})")
        fa, fb = _image_ids(a), _image_ids(b)
        if fa != fb:
            only = sorted(fa ^ fb)
            raise CompareError(f"{where}: other frames ({len(fb)} vs {len(fa)} frames with hypotheses; image {only[0]} is in one run only)")
        oa, ob = set(a.annotations["object"].unique()), set(b.annotations["object"].unique())
        if oa != ob:
            raise CompareError(f"{where}: other objects ({', '.join(sorted(oa ^ ob))} in one run only)")


def _image_ids(run: Run) -> set[int]:
    return set(run.hypotheses["image_id"].unique().to_list())


def default_labels(runs: list[Run]) -> list[str]:
    """What differs between the runs' options: the front end where it differs (its model where two
    run MHPE), else the options that differ (at most two), else the folder names."""
    opts = [r.summary.options or {"frontend": r.summary.frontend} for r in runs]
    names = [str(o.get("frontend")) for o in opts]
    if len(set(names)) > 1:
        models = [Path(str((o.get("frontend_options") or {}).get("weights") or "")).stem for o in opts]
        labels = [f"{n}.{m}" if m and names.count(n) > 1 else n for n, m in zip(names, models)]
    else:
        flat = [_flatten(o) for o in _presence(opts)]
        keys = [k for k in dict.fromkeys(k for f in flat for k in f) if len({json.dumps(f.get(k)) for f in flat}) > 1]
        labels = [".".join(_short(k, f.get(k)) for k in keys[:2]) for f in flat] if keys else []
    if not labels or len(set(labels)) < len(runs):
        labels = [r.folder.name for r in runs]
    labels = [re.sub(r"[^A-Za-z0-9_.\-]", "-", label) for label in labels]  # each names a root run/<label> of the recording
    return labels if len(set(labels)) == len(runs) else [f"{i}-{label}" for i, label in enumerate(labels)]


def _presence(opts: list[dict]) -> list[dict]:
    """An option that is a dataclass in one run and None in another (--icp) is told by being there."""
    keys = {k for o in opts for k, v in o.items() if isinstance(v, dict)}
    mixed = {k for k in keys if any(o.get(k) is None for o in opts)}
    return [{k: (o.get(k) is not None if k in mixed else v) for k, v in o.items()} for o in opts]


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short(key: str, value) -> str:
    if key == "frontend":
        return str(value)
    name = key.split(".")[-1]
    if isinstance(value, bool):
        return name if value else f"no-{name}"
    return f"{name}-{Path(value).stem if isinstance(value, str) and '/' in value else value}"


def metrics_table(runs: list[Run]) -> pl.DataFrame:
    rows = []
    backends = list(dict.fromkeys(b for r in runs for b in r.summary.backends))
    for b in backends:
        for k in METRICS:
            vals = [getattr(r.summary.backends[b], k) if b in r.summary.backends else None for r in runs]
            row = {"backend": b, "metric": k} | {r.label: v for r, v in zip(runs, vals)}
            row |= {f"ratio {r.label}": (v / vals[0] if v is not None and vals[0] else None) for r, v in zip(runs[1:], vals[1:])}
            rows.append(row)
    schema = {"backend": pl.String, "metric": pl.String} | {r.label: pl.Float64 for r in runs} | {f"ratio {r.label}": pl.Float64 for r in runs[1:]}
    return pl.DataFrame(rows, schema=schema, orient="row") if rows else pl.DataFrame(schema=schema)


def run_observations(run: Run, backend: str) -> pl.DataFrame:
    """Per (frame, object) of one run: best, top-weight and active ADD(-S), the active branch."""
    h = run.hypotheses.sort("weight", descending=True)
    per = h.group_by(KEY).agg(
        pl.col("add_s_m").min().alias("best"), pl.col("add_s_m").first().alias("top"), pl.col("hypothesis").first().alias("top_branch")
    )
    act = (
        run.choices.filter((pl.col("backend") == backend) & pl.col("active_final"))
        .select(*KEY, pl.col("hypothesis").alias("active_branch"))
        .join(
            run.hypotheses.select(*KEY, pl.col("hypothesis").alias("active_branch"), pl.col("add_s_m").alias("active")),
            on=[*KEY, "active_branch"],
            how="left",
        )
    )
    obs = run.annotations.unique().join(per, on=KEY, how="left").join(act, on=KEY, how="left")
    return obs.select(*KEY, "best", "top", "top_branch", "active", "active_branch").sort(KEY)


def observations_table(runs: list[Run], backend: str) -> pl.DataFrame:
    out = None
    for r in runs:
        o = run_observations(r, backend).rename({c: f"{c} {r.label}" for c in ("best", "top", "top_branch", "active", "active_branch")})
        out = o if out is None else out.join(o, on=KEY, how="full", coalesce=True)
    return out.sort(KEY)


def failure_differences(runs: list[Run], backend: str) -> dict[str, pl.DataFrame]:
    """Per kind: the observations failing in one run and not in another (each run against the first)."""
    ok = ADDS_OK_YCB_M * runs[0].scale  # one yardstick for every run
    found: list[Failures | None] = []
    for r in runs:
        found.append(find_failures(r.folder, backend, ok) if backend in r.summary.backends else None)
    out = {}
    for kind in FAILURE_KINDS:
        rows = []
        keys = [set() if f is None else set(getattr(f, kind).select(KEY).iter_rows()) for f in found]
        for r, k in zip(runs[1:], keys[1:]):
            rows += [{"frame": fr, "object": ob, "fails_in": r.label, "not_in": runs[0].label} for fr, ob in sorted(k - keys[0])]
            rows += [{"frame": fr, "object": ob, "fails_in": runs[0].label, "not_in": r.label} for fr, ob in sorted(keys[0] - k)]
        out[kind] = pl.DataFrame(rows, schema={"frame": pl.Int64, "object": pl.String, "fails_in": pl.String, "not_in": pl.String}).sort(KEY)
    return out


def classes_table(runs: list[Run], observations: pl.DataFrame) -> pl.DataFrame:
    """Per class (and All): each run's best-of-N ADD(-S) AUC, and how often each later run's active
    hypothesis was better (smaller ADD(-S)) than the first run's, and worse."""
    threshold = scaled_threshold(runs[0].scale)
    first = runs[0].label
    rows = []
    for obj in [*sorted(observations["object"].unique().to_list()), "All"]:
        o = observations if obj == "All" else observations.filter(pl.col("object") == obj)
        row: dict = {"object": obj, "observations": o.height}
        for r in runs:
            row[f"auc {r.label}"] = auc(o[f"best {r.label}"].fill_null(float("inf")).to_numpy(), threshold)
        for r in runs[1:]:
            both = o.filter(pl.col(f"active {r.label}").is_not_null() & pl.col(f"active {first}").is_not_null())
            diff = (both[f"active {r.label}"] - both[f"active {first}"]).to_numpy()
            row[f"better {r.label}"] = float((diff < -1e-9).mean()) if len(diff) else None
            row[f"worse {r.label}"] = float((diff > 1e-9).mean()) if len(diff) else None
        rows.append(row)
    return pl.DataFrame(rows)


def differ_most(runs: list[Run], observations: pl.DataFrame) -> int | None:
    """The first frame where the runs' active errors differ most (summed over its objects)."""
    cols = [f"active {r.label}" for r in runs]
    spread = (
        observations.with_columns(pl.max_horizontal(cols).sub(pl.min_horizontal(cols)).fill_null(0.0).alias("d"))
        .group_by("frame")
        .agg(pl.col("d").sum())
    )
    if spread.height == 0 or spread["d"].max() <= 0:
        return None
    return int(spread.filter(pl.col("d") == spread["d"].max())["frame"].min())


def compare(folders: list[Path], labels: list[str] | None = None, backend: str = MAX_MIXTURE) -> Comparison:
    if len(folders) < 2:
        raise InputError("compare needs two run folders or more")
    if labels and len(labels) != len(folders):
        raise InputError(f"--label given {len(labels)} times for {len(folders)} runs: give one per run, in their order")
    if all(is_batch(Path(f)) for f in folders):
        return compare_batches([Path(f) for f in folders], labels, backend)
    runs = [load_run(f) for f in folders]
    check_comparable(runs)
    for r, label in zip(runs, labels or default_labels(runs)):
        why = bad_run_label(label)
        if why:
            raise InputError(f"--label {label!r} (of {r.folder}): {why}")
        r.label = label
    obs = observations_table(runs, backend)
    return Comparison(runs, backend, metrics_table(runs), obs, failure_differences(runs, backend), classes_table(runs, obs), differ_most(runs, obs))


def is_batch(folder: Path) -> bool:
    return (folder / BATCH_SUMMARY).is_file()


def compare_batches(folders: list[Path], labels: list[str] | None, backend: str) -> Comparison:
    """Video by video (the videos every batch finished), then one comparison of them all."""
    videos = sorted(set.intersection(*({p.parent.name for p in f.glob("*/summary.json")} for f in folders)))
    if not videos:
        raise CompareError(f"{', '.join(map(str, folders))}: no video finished in every batch")
    per = [compare([f / v for f in folders], labels, backend) for v in videos]
    runs = [
        Run(label, f, RunSummary(object_scale=first.summary.object_scale), pl.DataFrame(), pl.DataFrame(), pl.DataFrame())
        for label, f, first in zip(per[0].labels, folders, per[0].runs)
    ]
    metrics = pl.concat([c.metrics.with_columns(pl.lit(v).alias("video")) for v, c in zip(videos, per)]).select("video", pl.exclude("video"))
    obs = pl.concat([c.observations.with_columns(pl.lit(v).alias("video")) for v, c in zip(videos, per)]).select("video", pl.exclude("video"))
    fails = {
        k: pl.concat([c.failures[k].with_columns(pl.lit(v).alias("video")) for v, c in zip(videos, per)]).select("video", pl.exclude("video"))
        for k in FAILURE_KINDS
    }
    return Comparison(runs, backend, metrics, obs, fails, classes_table(runs, obs), None, videos)


def write(c: Comparison, out: Path) -> tuple[Path, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "runs": {r.label: str(r.folder) for r in c.runs},
        "backend": c.backend,
        "videos": c.videos,
        "open_frame": c.open_frame,
        "metrics": c.metrics.to_dicts(),
        "classes": c.classes.to_dicts(),
        "failures": {k: [row | {"open": open_command(c, out, row["frame"])} for row in df.to_dicts()] for k, df in c.failures.items()},
    }
    (out / "compare.json").write_text(json.dumps(data, indent=1))
    c.observations.write_parquet(out / "compare.parquet")
    return out / "compare.json", out / "compare.parquet"


def report(c: Comparison, out: Path, limit: int = 10) -> str:
    labels = c.labels
    lines = [f"{len(c.runs)} runs: " + "; ".join(f"{r.label} = {r.folder}" for r in c.runs) + (f" ({len(c.videos)} videos)" if c.videos else "")]
    m = c.metrics if not c.videos else c.metrics.group_by("backend", "metric", maintain_order=True).agg(pl.exclude("video").median())
    lines.append(
        f"\n{'back end':<12} {'metric':<12}" + "".join(f"{lab[:14]:>15}" for lab in labels) + "".join(f"{'x ' + lab[:12]:>15}" for lab in labels[1:])
    )
    for row in m.iter_rows(named=True):
        vals = [row[lab] for lab in labels] + [row[f"ratio {lab}"] for lab in labels[1:]]
        lines.append(
            f"{row['backend']:<12} {METRIC_LABELS[row['metric']]:<12}" + "".join(f"{v:>15.4f}" if v is not None else f"{'-':>15}" for v in vals)
        )
    lines.append(
        f"\nper class ({c.backend}; auc: best-of-N ADD(-S) AUC; better / worse: how often its active hypothesis beat / lost to {labels[0]}'s)"
    )
    with pl.Config(tbl_rows=-1, tbl_cols=-1, tbl_width_chars=240, float_precision=3, tbl_hide_dataframe_shape=True, tbl_hide_column_data_types=True):
        lines.append(str(c.classes))
    for kind, df in c.failures.items():
        lines.append(f"\n{kind}: {df.height} observations fail in one run and not in the other")
        for r in df.head(limit).iter_rows(named=True):
            lines.append(
                f"  frame {r['frame']:>5}  {r['object']:<24} fails in {r['fails_in']}, not in {r['not_in']}   open: {open_command(c, out, r['frame'])}"
            )
        if df.height > limit:
            lines.append(f"  ... {df.height - limit} more (compare.json)")
    if c.open_frame is not None:
        lines.append(f"\nthe runs' choices differ most first at frame {c.open_frame}: {open_command(c, out, c.open_frame)}")
    return "\n".join(lines)


def open_command(c: Comparison, out: Path, frame: int) -> str:
    return "python -m workbench.compare " + " ".join(str(r.folder) for r in c.runs) + f" --out {out} --recording --open {frame}"
