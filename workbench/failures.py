"""python -m workbench.failures RUN_FOLDER — where pose ambiguity broke a run, frame by frame.

Prints the same lists as notebooks/ambiguity_failures.ipynb (both call `find_failures`):
  switched  observations whose active component changed between their own frame and the end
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
A folder whose run is still going (its run.lock held, workbench.runlock) is refused, exit code 2:
its tables and its recording are complete only when the run ends.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from workbench import runlock
from workbench.errors import InputError, RunFolderError, WorkbenchError
from workbench.layout import WRITTEN_BY, RunFolder, finished_run, object_scale, one_line, read_summary, table_columns
from workbench.tables import backend_view, null_choices

ADDS_OK_YCB_M = 0.02  # "a hypothesis within 2 cm ADD-S" at YCB-Video size; scaled with the run's objects
MAHALANOBIS_OK = 4.10  # sqrt of chi-square(6 DoF)'s 99 % quantile: a kept branch farther than this disagrees with the map
HYPOTHESIS_COLUMNS = ("frame", "object", "hypothesis", "adds_m", "add_s_m")
CHOICE_COLUMNS = ("backend", "frame", "object", "hypothesis", "active_online", "active_final", "mahalanobis")
FAILURE_KINDS = ("switched", "missed", "far", "null", "off_map")
NEEDS_TRUTH = ("missed", "far")


@dataclass
class Failures:
    backend: str
    adds_ok_m: float
    observations: int
    switched: pl.DataFrame  # frame, object, online, final
    missed: pl.DataFrame  # frame, object, best_adds_m, best_add_s_m
    far: pl.DataFrame  # frame, object, hypothesis, chosen_add_s_m, best_add_s_m, excess_m
    null: pl.DataFrame  # frame, object, active_online, active_final
    off_map: pl.DataFrame  # frame, object, hypothesis, mahalanobis
    absent: dict[str, str]  # kind -> why it could not be listed (no ground truth)

    def frames(self) -> list[int]:
        """Every frame worth opening, once."""
        out: set[int] = set()
        for kind in FAILURE_KINDS:
            out |= set(getattr(self, kind)["frame"].to_list())
        return sorted(out)


def find_failures(folder: Path, backend: str = "max-mixture", adds_ok_m: float | None = None) -> Failures:
    runlock.refuse_if_running(folder, "failures")  # the tables are written at the run's end
    run = finished_run(folder, "failures", ("hypotheses", "choices", "summary"))
    summary = read_summary(run)
    ran = summary.get("backends") or {}
    if not isinstance(ran, (dict, list)):
        raise RunFolderError(f"{run.summary}: its backends are not a list of names; run {WRITTEN_BY} again to write it")
    if backend not in ran:
        raise InputError(f"{folder}: back end {backend!r} did not run; it ran {', '.join(ran) or 'none'}: pick one of those with --backend")
    if adds_ok_m is None:
        adds_ok_m = ADDS_OK_YCB_M * object_scale(run, summary)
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
    best = view.group_by("frame", "object").agg(pl.col("adds_m").min().alias("best_adds_m"), pl.col("add_s_m").min().alias("best_add_s_m"))
    missed = best.filter(pl.col("best_adds_m") > adds_ok_m).sort("frame", "object")
    chosen = view.filter(pl.col("active_final")).select("frame", "object", "hypothesis", pl.col("add_s_m").alias("chosen_add_s_m"))
    far = (
        chosen.join(best.select("frame", "object", "best_add_s_m"), on=["frame", "object"])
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


def report(f: Failures, folder: Path, limit: int = 20) -> str:
    """The lists as text, each row with the command that opens its frame."""
    lines = [f"{folder}: {f.backend}, {f.observations} observations; a hypothesis counts as close within {f.adds_ok_m:g} m"]
    sections = (
        ("switched", f.switched, "observations whose active branch changed between their own frame and the end", ("online", "final")),
        ("missed", f.missed, f"observations with no hypothesis within {f.adds_ok_m:g} m ADD-S (the front end failed)", ("best_adds_m",)),
        (
            "far",
            f.far,
            f"observations where {f.backend} kept a branch more than {f.adds_ok_m:g} m ADD(-S) worse than the best",
            ("hypothesis", "excess_m"),
        ),
        ("null", f.null, "observations where the null component won", ("active_online", "active_final")),
        (
            "off_map",
            f.off_map,
            f"observations whose kept branch is more than {MAHALANOBIS_OK:g} (Mahalanobis) from {f.backend}'s final estimate",
            ("hypothesis", "mahalanobis"),
        ),
    )
    for name, df, what, cols in sections:
        if name in f.absent:
            lines.append(f"\n{name}: absent: {f.absent[name]}")
            continue
        lines.append(f"\n{name}: {df.height} {what}")
        for r in df.head(limit).iter_rows(named=True):
            vals = "  ".join(f"{c} {r[c]:.3f}" if isinstance(r[c], float) else f"{c} {r[c]}" for c in cols)
            lines.append(f"  frame {r['frame']:>5}  {r['object']:<24} {vals:<36} open: {open_command(folder, r['frame'])}")
        if df.height > limit:
            lines.append(f"  ... {df.height - limit} more (--limit)")
    frames = f.frames()
    lines.append(f"\n{len(frames)} frames to open: {frames[:60]}{' ...' if len(frames) > 60 else ''}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m workbench.failures", description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="a finished run folder written by python -m workbench.process; one whose run is still going is refused")
    p.add_argument("--backend", default="max-mixture", help="the back end whose choices to judge (default max-mixture)")
    p.add_argument("--adds-ok", type=float, help="ADD(-S) within which a hypothesis counts as close, metres (default 0.02 x the run's object scale)")
    p.add_argument("--limit", type=int, default=20, help="rows shown per list (default 20)")
    p.add_argument("--open", type=int, metavar="FRAME", help="open the recording at FRAME in a Rerun viewer instead of listing")
    p.add_argument("--url", help="with --open: the gRPC address of a running viewer (default: spawn one)")
    a = p.parse_args(argv)
    try:
        if a.open is not None:
            open_in_viewer(a.run, a.open, a.url)
            print(f"viewer at frame {a.open} of {RunFolder(a.run).recording}")
            return 0
        print(report(find_failures(a.run, a.backend, a.adds_ok), a.run, a.limit))
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the viewer could not start or be reached (no display, wrong --url)
        if a.open is None:
            raise
        print(
            f"error: could not show frame {a.open} in a Rerun viewer ({type(exc).__name__}: {exc}); open it by hand: rerun {RunFolder(a.run).recording}, "
            f"then set the 'frame' timeline to {a.open}",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
