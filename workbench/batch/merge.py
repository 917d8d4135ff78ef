"""The merged outputs of a batch folder: every finished video's tables and a dataset summary.
Needs no Ray: `merge(OUT/NAME)` rebuilds them from the run folders there."""

from __future__ import annotations

import json
import shutil
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import polars as pl

from workbench.core import runlock
from workbench.core.errors import RunFolderError, WorkbenchError
from workbench.core.layout import RunFolder
from workbench.core.summary import METRIC_LABELS, METRICS, read_summary

TABLES = ("hypotheses", "choices", "frames", "annotations")
LOG = "batch.log"  # in each video's run folder: everything its run printed
MERGED = "tables"
SUMMARY_JSON = "dataset_summary.json"
SUMMARY_PARQUET = "dataset_summary.parquet"
MERGE_LOCK = "merge.lock"  # held by a merge; shared, for a moment, by a video's run taking its lock
MERGE_WAIT_S = 600.0  # a merge reads and writes tables only: minutes at the most
STATISTICS = ("median", "mean")  # the `video` of the summary's rows over all videos


class MergeRefused(WorkbenchError):
    """A video of the batch folder is still running (or another merge holds the folder)."""

    def __init__(self, message: str, busy: dict[str, str]):
        super().__init__(message)
        self.busy = busy  # video -> who holds it


def incomplete(folder: Path) -> str | None:
    """Why `folder` is not a finished run folder (None if it is one)."""
    run = RunFolder(folder)
    if not run.summary.is_file():
        return "no summary.json"
    try:
        summary = read_summary(run.summary)
    except RunFolderError as exc:
        return f"summary.json unreadable ({exc})"
    if summary.interrupted:
        return "the run was interrupted"
    if summary.stopped:
        return f"the run stopped early: {summary.stopped}"
    missing = [t for t in TABLES if not getattr(run, t).is_file()]
    return f"no {', '.join(f'{t}.parquet' for t in missing)}" if missing else None


def _runs(folder: Path) -> tuple[dict[str, Path], dict[str, str]]:
    """The finished run folders in a batch folder, and why the others are left out."""
    runs, left_out = {}, {}
    for p in sorted(folder.iterdir()):
        if not p.is_dir() or p.name == MERGED or p.name.startswith("."):
            continue
        why = incomplete(p)
        if why is None:
            runs[p.name] = p
        elif (p / LOG).is_file() or RunFolder(p).summary.is_file():  # a run folder, not some other folder
            left_out[p.name] = why
    return runs, left_out


def _stat(values: list[float | None], how: str) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals) if how == "median" else np.mean(vals)) if vals else None


def dataset_summary(runs: dict[str, Path]) -> dict:
    """Per video x back end the summary metrics; per back end their median and mean over the videos
    where it ran (a metric missing in some videos: over the others)."""
    per_video = {}
    for v, p in runs.items():
        per_video[v] = {b: m.values() for b, m in read_summary(RunFolder(p).summary).backends.items()}
    backends = list(dict.fromkeys(b for rows in per_video.values() for b in rows))
    out: dict = {
        "keys": list(METRICS),
        "videos": list(per_video),
        "per_video": per_video,
        "videos_per_backend": {b: sum(b in rows for rows in per_video.values()) for b in backends},
    }
    for how in STATISTICS:
        out[how] = {b: {k: _stat([rows[b][k] for rows in per_video.values() if b in rows], how) for k in METRICS} for b in backends}
    return out


def summary_frame(summary: dict) -> pl.DataFrame:
    """dataset_summary.parquet: one row per video x back end, then one per statistic x back end
    (`video` is "median" / "mean" there; `videos` is how many videos each row covers)."""
    rows = [{"video": v, "backend": b, "videos": 1, **m} for v, bs in summary["per_video"].items() for b, m in bs.items()]
    rows += [{"video": how, "backend": b, "videos": summary["videos_per_backend"][b], **m} for how in STATISTICS for b, m in summary[how].items()]
    schema = {"video": pl.String, "backend": pl.String, "videos": pl.Int64} | {k: pl.Float64 for k in METRICS}
    return pl.DataFrame(rows, schema=schema)


def _video_folders(folder: Path) -> list[Path]:
    """The folders of `folder` a run has started in (a run takes its run.lock before anything else)."""
    return [
        p
        for p in sorted(folder.iterdir())
        if p.is_dir()
        and p.name != MERGED
        and not p.name.startswith(".")
        and (RunFolder(p).lock.is_file() or (p / LOG).is_file() or RunFolder(p).summary.is_file())
    ]


def merge(folder: Path) -> dict | None:
    """Rebuild the merged tables and the dataset summary from the finished run folders in `folder`
    (a batch folder OUT/NAME); returns the summary (with `left_out`: video -> why), None if no run is finished.
    Holds FOLDER/merge.lock and every video folder's lock while it reads: MergeRefused (the merged
    outputs left as they were) while a video of the folder is running."""
    folder = Path(folder)
    with ExitStack() as held:
        try:
            held.enter_context(
                runlock.holding(
                    folder / MERGE_LOCK,
                    f"merge of {folder} ({runlock.this_command()})",
                    runlock.in_use_message(folder, "another merge of it is going"),
                    wait_s=MERGE_WAIT_S,
                )
            )
        except runlock.FolderInUse as exc:
            raise MergeRefused(f"not merged: {exc}", {}) from None
        busy = {}
        for p in _video_folders(folder):
            try:
                held.enter_context(runlock.holding(RunFolder(p).lock, f"merge of {folder} ({runlock.this_command()})", runlock.in_use_message(p, "")))
            except runlock.FolderInUse as exc:
                busy[p.name] = exc.holder.describe()
        if busy:
            raise MergeRefused(
                f"{folder}: not merged while a video of it is running ({'; '.join(f'{v}: in use by {h}' for v, h in busy.items())}); "
                "the merged outputs are left as they were: the batch running it merges when it finishes, or merge again then",
                busy,
            )
        return _merge_runs(folder)


def _merge_runs(folder: Path) -> dict | None:
    runs, left_out = _runs(folder)
    if not runs:
        return None
    tmp = folder / f".{MERGED}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    for v, p in runs.items():
        run = RunFolder(p)
        for t in TABLES:
            part = tmp / t / f"video={v}" / "part.parquet"
            part.parent.mkdir(parents=True)
            # `video` in the files too: a hive scan would otherwise read 0048 as the integer 48
            pl.read_parquet(getattr(run, t)).with_columns(pl.lit(v, pl.String).alias("video")).write_parquet(part)
    shutil.rmtree(folder / MERGED, ignore_errors=True)
    tmp.replace(folder / MERGED)  # written whole first: a failed merge leaves the previous one
    summary = dataset_summary(runs) | {"folder": str(folder), "left_out": left_out}
    (folder / SUMMARY_JSON).write_text(json.dumps(summary, indent=2))
    summary_frame(summary).write_parquet(folder / SUMMARY_PARQUET)
    return summary


def format_summary(summary: dict) -> str:
    df = summary_frame(summary)
    width = max(8, *(len(v) for v in df["video"]))
    lines = [f"{'video':<{width}}  {'back end':<12}" + "".join(f"{METRIC_LABELS[k]:>12}" for k in METRICS)]
    for r, before in zip(df.iter_rows(named=True), [None, *df["video"]]):
        if r["video"] in STATISTICS and before not in STATISTICS:
            lines.append("")  # the statistics apart from the videos
        lines.append(f"{r['video']:<{width}}  {r['backend']:<12}" + "".join(f"{r[k]:>12.4f}" if r[k] is not None else f"{'-':>12}" for k in METRICS))
    return "\n".join(lines)
