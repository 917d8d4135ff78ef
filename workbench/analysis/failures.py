"""python -m workbench.failures RUN_FOLDER — where pose ambiguity broke a run, frame by frame.

Prints the same lists as notebooks/ambiguity_failures.ipynb (both call `find_failures`):
  switched  observations whose active component changed between their own frame and the end, each
            classified by what the change did to the observation (from the tables: the ADD(-S) and
            ADD-S of the online and the final branch against the truth, close = within ADDS_OK_M):
              equivalent  the switch moved its ADD(-S) by no more than the close threshold: the two
                          branches are as near the truth as each other (look-alikes under the
                          object's symmetry, ADD-S for the objects whose metric it is): it changed nothing
              recovered   the online branch was far, the final one is close
              broken      the online branch was close, the final one is far
              wandering   far both times
            By default only `broken` is listed (with missed, far, null and off_map: what needs a look);
            --all lists every kind. Without ground truth the kinds are absent and every change is listed.
  missed    observations with no hypothesis within ADDS_OK_M (ADD-S) of the truth: the front end failed
  far       observations where the back end kept a branch more than ADDS_OK_M worse than the best
            (ADD(-S): ADD-S for the objects whose metric it is, ADD for the rest)
  null      observations where the null component ("every hypothesis is wrong") won (--null-hypothesis)
  off_map   observations whose kept branch lies more than MAHALANOBIS_OK from the back end's final
            estimate of camera and object (the map disagrees with what it kept)
missed and far need the ground-truth object poses; on a run without them (a robot's own bag) they
are absent, with the reason, and switched, null and off_map are what there is. Each row comes
with the command that opens the recording at that frame:
  python -m workbench.failures RUN_FOLDER --open FRAME
opens (or reuses) a Rerun viewer, loads the run's recording and moves its time cursor to FRAME on
the `frame` timeline, paused (rerun.experimental.ViewerClient, rerun-sdk 0.41). The web viewer's
`#when=frame@N` URL fragment did not move the cursor for a served .rrd in 0.41, so no URL is offered.
--by-class prints the ambiguity report per class instead (workbench.analysis.ambiguity: modes, best changes,
the weights' calibration, the kept branch's excess, the failure counts) and writes ambiguity.parquet
and plots/ambiguity.png. --mark rewrites the run's recording with the failure marks (failures/<kind>
per frame, log/failures entries; workbench.recording.marks), for recordings made before a run marked
its own at its end.
A folder whose run is still going (its run.lock held, workbench.core.runlock) is refused, exit code 2:
its tables and its recording are complete only when the run ends.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from workbench.analysis.tables import backend_view, null_choices
from workbench.backend.builtins import MAX_MIXTURE
from workbench.core import runlock
from workbench.core.errors import InputError, RunFolderError
from workbench.core.layout import (
    WRITTEN_BY,
    RunFolder,
    finished_run,
    one_line,
    read_table,
    table_columns,
)
from workbench.core.summary import CAMERA_METRICS, LANDMARK_METRICS, read_summary

ADDS_OK_YCB_M = 0.02  # "a hypothesis within 2 cm ADD-S" at YCB-Video size; scaled with the run's objects
MAHALANOBIS_OK = 4.10  # sqrt of chi-square(6 DoF)'s 99 % quantile: a kept branch farther than this disagrees with the map
HYPOTHESIS_COLUMNS = ("frame", "object", "hypothesis", "adds_m", "add_s_m")
CHOICE_COLUMNS = ("backend", "frame", "object", "hypothesis", "active_online", "active_final", "mahalanobis")
FAILURE_KINDS = ("switched", "missed", "far", "null", "off_map")
SWITCH_KINDS = ("equivalent", "recovered", "broken", "wandering")
NEEDS_TRUTH = ("missed", "far", *SWITCH_KINDS)
SHOWN = ("broken", "missed", "far", "null", "off_map")  # the default listing: what needs a look


@dataclass
class Failures:
    backend: str
    adds_ok_m: float
    observations: int
    switched: pl.DataFrame  # frame, object, online, final, online_add_s_m, final_add_s_m, kind (SWITCH_KINDS; null without truth)
    missed: pl.DataFrame  # frame, object, best_adds_m, best_add_s_m
    far: pl.DataFrame  # frame, object, hypothesis, chosen_add_s_m, best, best_add_s_m, excess_m
    null: pl.DataFrame  # frame, object, active_online, active_final
    off_map: pl.DataFrame  # frame, object, hypothesis, mahalanobis
    absent: dict[str, str]  # kind -> why it could not be listed (no ground truth)

    def frames(self, kinds: tuple[str, ...] = FAILURE_KINDS) -> list[int]:
        """Every frame worth opening (of these kinds), once."""
        out: set[int] = set()
        for kind in kinds:
            out |= set(self.rows(kind)["frame"].to_list())
        return sorted(out)

    def rows(self, kind: str) -> pl.DataFrame:
        """The rows of one kind: a FAILURE_KINDS list, or the switches of one SWITCH_KINDS class."""
        if kind in SWITCH_KINDS:
            return self.switched.filter(pl.col("kind") == kind)
        return getattr(self, kind)

    def table(self) -> pl.DataFrame:
        """Every row of every kind in one table (failures.parquet): kind, frame, object, the branches
        and the values that put it there (null where a kind has none)."""
        parts = [self.rows(k).with_columns(pl.lit(k).alias("kind")) for k in ("missed", "far", "null", "off_map")]
        parts.append(self.switched.with_columns(pl.col("kind").fill_null("switched")))  # a switch's kind, or "switched" without truth
        parts = [p for p in parts if p.height]
        if not parts:
            return pl.DataFrame()
        out = pl.concat(parts, how="diagonal_relaxed")
        return out.select("kind", "frame", "object", pl.exclude("kind", "frame", "object")).sort("frame", "object")

    def counts_by_class(self) -> pl.DataFrame:
        """Per object class, how many rows of each kind (the listing's header)."""
        t = self.table()
        if not t.height:
            return pl.DataFrame()
        return t.pivot(on="kind", index="object", values="frame", aggregate_function="len").fill_null(0).sort("object")


def find_failures(folder: Path, backend: str = MAX_MIXTURE, adds_ok_m: float | None = None) -> Failures:
    runlock.refuse_if_running(folder, "failures")  # the tables are written at the run's end
    return read_failures(folder, backend, adds_ok_m)


def read_failures(folder: Path, backend: str = MAX_MIXTURE, adds_ok_m: float | None = None) -> Failures:
    """`find_failures` without the run-lock check: for the run itself, once its tables are written."""
    run = finished_run(folder, "failures", ("hypotheses", "choices", "summary"))
    summary = read_summary(run.summary)
    ran = summary.backends
    if backend not in ran:
        raise InputError(f"{folder}: back end {backend!r} did not run; it ran {', '.join(ran) or 'none'}: pick one of those with --backend")
    if adds_ok_m is None:
        adds_ok_m = ADDS_OK_YCB_M * summary.object_scale
    table_columns(run.hypotheses, HYPOTHESIS_COLUMNS)
    table_columns(run.choices, CHOICE_COLUMNS)
    try:
        return _failures(folder, backend, adds_ok_m)
    except (OSError, pl.exceptions.PolarsError) as exc:  # a table damaged past its schema
        raise RunFolderError(f"{folder}: its tables cannot be read ({one_line(exc)}); run {WRITTEN_BY} again to write them") from None


def _failures(folder: Path, backend: str, adds_ok_m: float) -> Failures:
    view = backend_view(folder, backend)
    act = (
        view.group_by("frame", "object")
        .agg(
            pl.col("hypothesis").filter(pl.col("active_online")).first().alias("online"),
            pl.col("hypothesis").filter(pl.col("active_final")).first().alias("final"),
        )
        .sort("frame", "object")
    )
    switched = act.filter(pl.col("online").is_not_null() & pl.col("final").is_not_null() & (pl.col("online") != pl.col("final")))
    switched = classify_switches(switched, view, adds_ok_m).join(last_switches(folder, backend), on=["frame", "object"], how="left")
    best = view.group_by("frame", "object").agg(
        pl.col("adds_m").min().alias("best_adds_m"),
        pl.col("add_s_m").min().alias("best_add_s_m"),
        pl.col("hypothesis").sort_by("add_s_m").first().alias("best"),
    )
    missed = best.filter(pl.col("best_adds_m") > adds_ok_m).drop("best").sort("frame", "object")
    chosen = view.filter(pl.col("active_final")).select("frame", "object", "hypothesis", pl.col("add_s_m").alias("chosen_add_s_m"))
    far = (
        chosen.join(best.select("frame", "object", "best", "best_add_s_m"), on=["frame", "object"])
        .with_columns((pl.col("chosen_add_s_m") - pl.col("best_add_s_m")).alias("excess_m"))
        .filter(pl.col("excess_m") > adds_ok_m)
        .sort("excess_m", descending=True)
    )
    null = null_choices(folder, backend).select("frame", "object", "active_online", "active_final").sort("frame", "object")
    off_map = (
        view.filter(pl.col("active_final") & (pl.col("mahalanobis") > MAHALANOBIS_OK))
        .select("frame", "object", "hypothesis", "mahalanobis")
        .sort("mahalanobis", descending=True)
    )
    absent = {}
    if view.height and view["adds_m"].null_count() == view.height:  # no hypothesis has an error: no truth
        why = "the run has no ground-truth object poses (hypotheses.parquet's adds_m is null)"
        absent = dict.fromkeys(NEEDS_TRUTH, why)
    return Failures(backend, adds_ok_m, act.height, switched, missed, far, null, off_map, absent)


def last_switches(folder: Path, backend: str) -> pl.DataFrame:
    """Per observation (its frame, object), the frame of the back end's last switch of it
    (`switched_at`) and whether the final re-check made it (`at_end`), from switches.parquet
    (empty for a run written before it)."""
    path = RunFolder(folder).switches
    empty = pl.DataFrame(schema={"frame": pl.Int64, "object": pl.String, "switched_at": pl.Int64, "at_end": pl.Boolean})
    if not path.is_file():
        return empty
    ev = read_table(path, ("backend", "frame", "object", "observed_at", "final")).filter(pl.col("backend") == backend)
    if not ev.height:
        return empty
    return (
        ev.group_by("observed_at", "object")
        .agg(pl.col("frame").last().alias("switched_at"), pl.col("final").last().alias("at_end"))
        .rename({"observed_at": "frame"})
        .select(empty.columns)
    )


def classify_switches(switched: pl.DataFrame, view: pl.DataFrame, adds_ok_m: float) -> pl.DataFrame:
    """Each switch (frame, object, online, final) with its branches' ADD(-S) and its kind (SWITCH_KINDS;
    null where the tables have no truth). See the module docstring for the rule."""
    err = view.select("frame", "object", "hypothesis", "add_s_m").unique(["frame", "object", "hypothesis"])
    on = err.rename({"hypothesis": "online", "add_s_m": "online_add_s_m"})
    fi = err.rename({"hypothesis": "final", "add_s_m": "final_add_s_m"})
    out = switched.join(on, on=["frame", "object", "online"], how="left").join(fi, on=["frame", "object", "final"], how="left")
    close_on, close_fi = pl.col("online_add_s_m") <= adds_ok_m, pl.col("final_add_s_m") <= adds_ok_m
    same = (pl.col("online_add_s_m") - pl.col("final_add_s_m")).abs() <= adds_ok_m
    kind = (
        pl.when(pl.col("online_add_s_m").is_null() | pl.col("final_add_s_m").is_null())
        .then(None)
        .when(same)
        .then(pl.lit("equivalent"))
        .when(~close_on & close_fi)
        .then(pl.lit("recovered"))
        .when(close_on & ~close_fi)
        .then(pl.lit("broken"))
        .otherwise(pl.lit("wandering"))
    )
    return out.with_columns(kind.alias("kind")).sort("frame", "object")


def _value(column: str, row: dict) -> str:
    """One value of a listed row: a float to the millimetre, the last switch's frame with "end" for the final re-check's."""
    v = row.get(column)
    if column == "switched_at":
        return "switched at the end" if row.get("at_end") else ("" if v is None else f"switched at frame {v}")
    return f"{column} {v:.3f}" if isinstance(v, float) else f"{column} {v}"


def failure_marks(f: Failures, frames: list[int] | None = None):
    """The failures as marks for the recording (workbench.recording.marks): a count per frame of
    each kind there is (the switch classes, or every branch change without truth; missed, far,
    null, off_map) over `frames` (default: the observations' frames), and a text-log entry per
    failure: WARN for what needs a look (SHOWN), INFO for the other switches, DEBUG for equivalent."""
    from workbench.recording.messages import FailureMarks

    truth = not set(SWITCH_KINDS) & set(f.absent)
    kinds = [k for k in ((*SWITCH_KINDS,) if truth else ("switched",)) + ("missed", "far", "null", "off_map") if k not in f.absent]
    table = f.table()
    frames = sorted(set(frames or []) | set(f.frames()))  # f.frames(): every row's frame
    at = {fr: i for i, fr in enumerate(frames)}
    counts = np.zeros((len(frames), len(kinds)), dtype=np.int64)
    entries = []
    for r in table.iter_rows(named=True) if table.height else ():
        if r["kind"] not in kinds:
            continue
        counts[at[r["frame"]], kinds.index(r["kind"])] += 1
        level = "WARN" if r["kind"] in SHOWN else ("DEBUG" if r["kind"] == "equivalent" else "INFO")
        entries.append((int(r["frame"]), r["kind"], r["object"], level, mark_text(r, f)))
    if f.absent:
        entries.append(
            (
                frames[0] if frames else 0,
                "absent",
                "all",
                "INFO",
                f"failure kinds absent: {', '.join(dict.fromkeys(f.absent))} ({next(iter(f.absent.values()))})",
            )
        )
    return FailureMarks(f.backend, tuple(kinds), np.asarray(frames, dtype=np.int64), counts, tuple(entries))


def mark_text(r: dict, f: Failures) -> str:
    """One failure row as a log line: its kind, object and branches, and the values that put it there."""
    kind, obj = r["kind"], r["object"]
    m = lambda v: "?" if v is None else f"{v:.3f} m"  # noqa: E731
    if kind in (*SWITCH_KINDS, "switched"):
        values = f" (ADD(-S) {m(r.get('online_add_s_m'))} -> {m(r.get('final_add_s_m'))})" if r.get("online_add_s_m") is not None else ""
        when = (
            " (switched at the end)" if r.get("at_end") else (f" (switched at frame {r['switched_at']})" if r.get("switched_at") is not None else "")
        )
        return f"{kind}: {obj} branch {r['online']} online -> {r['final']} final{values}{when}"
    if kind == "missed":
        return f"missed: {obj}: no hypothesis within {f.adds_ok_m:g} m (best ADD-S {m(r['best_adds_m'])})"
    if kind == "far":
        return f"far: {obj}: {f.backend} kept branch {r['hypothesis']} ({m(r['chosen_add_s_m'])}), the best was {r['best']} ({m(r['best_add_s_m'])})"
    if kind == "null":
        return f"null: {obj}: the null component won (online {r['active_online']}, final {r['active_final']})"
    return f"off_map: {obj}: kept branch {r['hypothesis']} is {r['mahalanobis']:.1f} (Mahalanobis) from {f.backend}'s final estimate"


def mark_run(folder: Path, f: Failures) -> Path:
    """`failures RUN --mark`: the run's recording rewritten with `f`'s marks and a layout that
    shows them (the run's own back ends, 3D eye and absent plots). Returns the recording's path."""
    from workbench.recording import blueprint, mark_recording, recording_eye

    runlock.refuse_if_running(folder, "failures --mark")
    run = RunFolder(folder)
    if not run.recording.is_file():
        raise RunFolderError(f"{run.recording}: no recording in this run folder (was it run with --no-record, or --save elsewhere?): nothing to mark")
    from rerun.chunk import RrdReader

    try:
        reader = RrdReader(run.recording)
        eye = recording_eye(reader)
    except (OSError, ValueError, RuntimeError) as exc:
        raise RunFolderError(f"{run.recording}: not a readable Rerun recording ({one_line(exc)}); run {WRITTEN_BY} again to write it") from None
    summary = read_summary(run.summary)
    ran = list(summary.backends)
    gone = summary.ground_truth.absent
    absent = {}
    if any(k in gone for k in CAMERA_METRICS):
        why = next(gone[k] for k in CAMERA_METRICS if k in gone)
        absent |= {"camera_translation_m": why, "camera_rotation_deg": why}
    if any(k in gone for k in LANDMARK_METRICS):
        absent["landmark_m"] = next(gone[k] for k in LANDMARK_METRICS if k in gone)
    frames = read_table(run.frames, ("frame",))["frame"].unique().sort().to_list() if run.frames.is_file() else None
    bp = blueprint(tuple(ran), f.backend, None, absent, failures=True, eye=eye)
    try:
        mark_recording(run.recording, failure_marks(f, frames), bp)
    except OSError as exc:
        from workbench.core.errors import OutputError

        raise OutputError(f"cannot rewrite {run.recording} ({exc.strerror or exc}); it is left as it was") from None
    return run.recording


def open_command(folder: Path, frame: int) -> str:
    return f"python -m workbench.failures {folder} --open {frame}"


def open_in_viewer(folder: Path, frame: int, url: str | None = None):
    """Show the run's recording at `frame` in a Rerun viewer (see `open_recording`)."""
    runlock.refuse_if_running(folder, "failures --open")  # a recording is readable once its writer has closed it
    rrd = RunFolder(folder).recording
    if not rrd.is_file():
        raise RunFolderError(
            f"{rrd}: no recording in this run folder (was it run with --no-record, or --save elsewhere?): open that file with rerun instead"
        )
    return open_recording(rrd, frame, url)


def open_recording(rrd: Path, frame: int, url: str | None = None):
    """Show a recording at `frame` in a Rerun viewer: the one at `url` (gRPC, e.g. a viewer started
    with `rerun`), else a new one spawned here. Returns the ViewerClient."""
    from rerun.experimental import ViewerClient

    if not Path(rrd).is_file():
        raise InputError(f"{rrd}: no such recording (compare writes it with --recording)")
    if url:
        client = ViewerClient(url)
    else:  # the venv's own viewer: the same version as the recording (PATH may not hold it)
        exe = Path(sys.executable).parent / "rerun"
        client = ViewerClient.spawn(executable_path=str(exe) if exe.exists() else None)
    client.open(str(Path(rrd).resolve()))
    client.set_time("frame", sequence=int(frame), play_state="paused")
    return client


def report(f: Failures, folder: Path, limit: int = 20, every: bool = False) -> str:
    """The lists as text, each row with the command that opens its frame: what needs a look (SHOWN),
    or with `every` each kind; per-class counts at the top."""
    lines = [f"{folder}: {f.backend}, {f.observations} observations; a hypothesis counts as close within {f.adds_ok_m:g} m"]
    counts = f.counts_by_class()
    if counts.height:
        kinds = [c for c in counts.columns if c != "object"]
        lines.append(
            "per class: " + "; ".join(f"{r['object']}: " + ", ".join(f"{k} {r[k]}" for k in kinds if r[k]) for r in counts.iter_rows(named=True))
        )
    t = f.adds_ok_m
    what = {
        "switched": ("observations whose active branch changed between their own frame and the end", ("online", "final", "switched_at")),
        "equivalent": (
            f"switches between look-alike branches (ADD(-S) moved <= {t:g} m): nothing changed",
            ("online", "final", "final_add_s_m", "switched_at"),
        ),
        "recovered": ("switches from a far branch to a close one", ("online", "final", "online_add_s_m", "final_add_s_m", "switched_at")),
        "broken": (
            f"switches from a close branch to one more than {t:g} m off",
            ("online", "final", "online_add_s_m", "final_add_s_m", "switched_at"),
        ),
        "wandering": ("switches between far branches", ("online", "final", "online_add_s_m", "final_add_s_m", "switched_at")),
        "missed": (f"observations with no hypothesis within {t:g} m ADD-S (the front end failed)", ("best_adds_m",)),
        "far": (f"observations where {f.backend} kept a branch more than {t:g} m ADD(-S) worse than the best", ("hypothesis", "excess_m")),
        "null": ("observations where the null component won", ("active_online", "active_final")),
        "off_map": (
            f"observations whose kept branch is more than {MAHALANOBIS_OK:g} (Mahalanobis) from {f.backend}'s final estimate",
            ("hypothesis", "mahalanobis"),
        ),
    }
    truth = not set(SWITCH_KINDS) & set(f.absent)
    kinds = (*SWITCH_KINDS, "missed", "far", "null", "off_map") if every else SHOWN
    if not truth:  # no truth: the switches cannot be classified, so every branch change is what there is
        kinds = ("switched", *(k for k in kinds if k not in SWITCH_KINDS))
    elif not every:
        hidden = {k: f.rows(k).height for k in SWITCH_KINDS if k not in kinds and f.rows(k).height}
        if hidden:
            lines.append("not listed (--all lists them): " + ", ".join(f"{n} {k} switches" for k, n in hidden.items()))
    shown = []
    for name in kinds:
        if name in f.absent:
            lines.append(f"\n{name}: absent: {f.absent[name]}")
            continue
        df, (text, cols) = f.rows(name), what[name]
        shown.append(name)
        lines.append(f"\n{name}: {df.height} {text}")
        for r in df.head(limit).iter_rows(named=True):
            vals = "  ".join(_value(c, r) for c in cols)
            lines.append(f"  frame {r['frame']:>5}  {r['object']:<24} {vals:<36} open: {open_command(folder, r['frame'])}")
        if df.height > limit:
            lines.append(f"  ... {df.height - limit} more (--limit)")
    absent = [k for k in (*SWITCH_KINDS, *NEEDS_TRUTH) if k in f.absent]
    if absent:
        lines.append(f"\nabsent without ground truth: {', '.join(dict.fromkeys(absent))}")
    frames = f.frames(tuple(shown))
    lines.append(f"\n{len(frames)} frames to open: {frames[:60]}{' ...' if len(frames) > 60 else ''}")
    return "\n".join(lines)


def write_failures(f: Failures, path: Path) -> None:
    """failures.parquet: `Failures.table()` (an OutputError naming the file where it cannot be written)."""
    from workbench.core.errors import OutputError

    try:
        f.table().write_parquet(path)
    except OSError as exc:
        raise OutputError(f"cannot write {path} ({exc.strerror or exc}): the run folder must be writable") from None
