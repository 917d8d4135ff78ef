"""python -m workbench.batch DATASET --videos SPEC | --scenes SPEC — every video of a dataset, on Ray.

One Ray task per video (YCB-Video root: --videos 0048-0059, 0048,0050 or all; BOP root: --scenes
48-59 or all), each running exactly what `python -m workbench.process DATASET --video V --out
OUT/NAME --name V [options]` runs, into OUT/NAME/<video>/ (its output in OUT/NAME/<video>/batch.log).
Every option the batch does not know goes to each video's run; `--trajectories DIR` and
`--odometry DIR` hold one <video>.txt per video. A video whose run folder is complete is skipped,
so rerunning the same command resumes a batch; one finished with other options (its batch.json)
runs again. Then the merged outputs:

  OUT/NAME/tables/<table>/video=<id>/part.parquet   hypotheses, choices, frames, annotations of every
                                                     video (hive-partitioned; the files carry `video` too)
  OUT/NAME/dataset_summary.json, .parquet            per video x back end the metrics of
                                                     pipeline.SUMMARY_KEYS, and their median and mean

`merge(OUT/NAME)` rebuilds them from the run folders there.

One run per video folder, even across batches: each video's run holds its folder's lock
(workbench.runlock) from before it looks at the folder until its last output, so a video that
another batch (or a `process`) is running is reported as in use, and not run twice; one that
another batch finished meanwhile is not run again. The merge holds OUT/NAME/merge.lock and every
video's lock while it reads, and refuses while any video of the folder is running: of two batches
over the same videos, the one that finishes last merges everything. Exit codes: 0 all done and
merged, 1 a video failed, 2 the batch cannot start, 3 nothing failed but some videos were in use by
another run and the merged outputs do not hold them (not merged, or left out): run the same
command again once that run has finished, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shlex
import shutil
import sys
import time
import traceback
from collections import deque
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, TextIO

import numpy as np
import polars as pl

from workbench import runlock
from workbench.errors import WorkbenchError
from workbench.layout import RunFolder
from workbench.pipeline import SUMMARY_KEYS

TABLES = ("hypotheses", "choices", "frames", "annotations")
LOG = "batch.log"  # in each video's run folder: everything its run printed
OPTIONS = "batch.json"  # in each video's run folder: the process options the batch ran it with
MERGED = "tables"
SUMMARY_JSON = "dataset_summary.json"
SUMMARY_PARQUET = "dataset_summary.parquet"
MERGE_LOCK = "merge.lock"  # held by a merge; shared, for a moment, by a video's run taking its lock
MERGE_WAIT_S = 600.0  # a merge reads and writes tables only: minutes at the most
STATISTICS = ("median", "mean")  # the `video` of the summary's rows over all videos
# process options the batch sets per video (an abbreviation of the batch's own, e.g. --odo, lands here too)
PER_VIDEO = {"video": "give --videos", "scene": "give --scenes", "trajectory": "give --trajectories DIR (one <video>.txt each)",
             "odometry": "give --odometry DIR (one <video>.txt each), spelled in full", "out": "spell out --out in full", "name": "spell out --name in full"}
NOT_IN_BATCH = ("save", "connect", "serve", "stdout")  # one recording stream or file cannot take many runs
OBJECT_STORE_BYTES = 256 * 1024 * 1024  # only small results travel; Ray's default takes 30 % of the RAM


class BatchError(Exception):
    """The batch cannot start (said before any work)."""


class MergeRefused(WorkbenchError):
    """A video of the batch folder is still running (or another merge holds the folder)."""

    def __init__(self, message: str, busy: dict[str, str]):
        super().__init__(message)
        self.busy = busy  # video -> who holds it


@dataclass
class Batch:
    dataset: Path
    format: str  # "ycbv" (videos) or "bop" (scenes)
    videos: list[str]  # folder names: data/<video> or <split>/<scene>
    folder: Path  # OUT/NAME
    options: list[str]  # passed to every video's run
    trajectories: Path | None
    odometry: Path | None
    workers: int | None  # videos at once (None with --address: as many as the cluster's CPUs allow)
    threads: int  # CPUs per video: Ray's num_cpus per task, torch / OpenMP / BLAS threads
    address: str | None
    torch: bool  # the front end runs torch: set its thread count in the task

    def argv(self, video: str) -> list[str]:
        """The `process` command line of one video."""
        where = ["--video", video] if self.format == "ycbv" else ["--scene", str(int(video))]
        files = []
        if self.trajectories is not None:
            files += ["--trajectory", str(self.trajectories / f"{video}.txt")]
        if self.odometry is not None:
            files += ["--odometry", str(self.odometry / f"{video}.txt")]
        return [str(self.dataset), *where, *files, "--out", str(self.folder), "--name", video, *self.options]


@dataclass
class VideoOutcome:
    video: str
    status: str  # "done", "failed", "in use" (by another run: not run here) or "skipped" (another run finished it meanwhile)
    seconds: float = 0.0
    error: str | None = None
    log: Path | None = None


# --- the command line ----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    # allow_abbrev=False: `--trajectory FILE` (process's) must not be taken for `--trajectories`
    p = argparse.ArgumentParser(prog="python -m workbench.batch", description=__doc__.split("\n")[0], allow_abbrev=False,
                                epilog="Every other option is passed to each video's run: see python -m workbench.process --help "
                                       "(--video, --scene, --trajectory, --odometry FILE, --out, --name are set per video; "
                                       "--save, --connect, --serve, --stdout cannot be shared by many runs). A video another run is writing is not run (reported in use); "
                                       "the merge refuses while a video of the folder runs: exit code 3 when such videos are not in the merged outputs (1: a video failed).")  # fmt: skip
    p.add_argument("dataset", type=Path, help="a YCB-Video root (with --videos) or a BOP dataset root (with --scenes)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--videos", help="YCB-Video videos: 0048-0059, 0048,0050, 0048-0050,0055 or all")
    which.add_argument("--scenes", help="BOP scenes: 48-59, 48,50 or all")
    p.add_argument("--trajectories", type=Path, metavar="DIR", help="ground-truth trajectories, DIR/<video>.txt (each run's --trajectory)")
    p.add_argument("--odometry", type=Path, metavar="DIR", help="odometry, DIR/<video>.txt (each run's --odometry)")
    p.add_argument("--out", type=Path, default=Path("recordings"), help="parent folder of the batch folder (default recordings/)")
    p.add_argument("--name", help="batch folder name (default: the dataset folder's name)")
    p.add_argument("--workers", type=int, help="videos at once (default: the cores over --threads; with --address: the cluster's CPUs over --threads)")
    p.add_argument("--threads", type=int, default=1, help="CPUs per video: torch, OpenMP and BLAS threads (default 1)")
    p.add_argument("--address", help="an existing Ray cluster (e.g. auto, or 10.0.0.1:6379) instead of a local Ray instance; paths must be the same on every node")
    return p


def cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def plan(argv: list[str] | None) -> Batch:
    """The batch's videos and each run's options, all checked before any work."""
    from workbench import process
    from workbench.outputs import check_output_folder

    args, rest = build_parser().parse_known_args(argv)
    if args.threads < 1:
        raise BatchError(f"--threads {args.threads}: at least 1")
    if args.workers is not None and args.workers < 1:
        raise BatchError(f"--workers {args.workers}: at least 1")
    dataset = args.dataset.resolve()  # absolute: the runs need not share the batch's working directory
    try:
        process.load_cli_plugins(rest)  # a plugin's names must be among the choices of process's parser
    except WorkbenchError as exc:
        raise BatchError(str(exc)) from None
    try:
        opts = process.build_parser().parse_args([str(dataset), *rest])
    except SystemExit:  # argparse said why, naming python -m workbench.process
        raise BatchError("the options above are passed to each video's run (python -m workbench.process) and it refused them") from None
    for dest, instead in PER_VIDEO.items():
        if getattr(opts, dest) not in (None, Path("recordings")):
            raise BatchError(f"--{dest}: the batch sets it for each video's run: {instead}")
    for dest in NOT_IN_BATCH:
        if getattr(opts, dest, False):
            raise BatchError(f"--{dest}: every video's run would use the same recording stream or file; each run writes its own OUT/NAME/<video>/recording.rrd")
    problem = process.check_limits(opts)
    if problem:
        raise BatchError(problem)
    fmt = "ycbv" if args.videos is not None else "bop"
    if opts.format not in (None, fmt):
        raise BatchError(f"--format {opts.format}: {'--videos' if fmt == 'ycbv' else '--scenes'} is for {fmt} datasets")
    available = _available(dataset, fmt, opts.split)
    videos = select(args.videos or args.scenes, available, "--videos" if fmt == "ycbv" else "--scenes")
    for flag, d in (("--trajectories", args.trajectories), ("--odometry", args.odometry)):
        if d is not None and not d.is_dir():
            raise BatchError(f"{flag} {d}: not a folder (it holds one <video>.txt per video, e.g. {d / videos[0]}.txt)")
    name = args.name or dataset.name
    try:
        folder = check_output_folder(args.out.resolve(), name)
    except WorkbenchError as exc:
        raise BatchError(str(exc)) from None
    return Batch(dataset, fmt, videos, folder, rest, args.trajectories and args.trajectories.resolve(), args.odometry and args.odometry.resolve(),
                 args.workers if args.workers or args.address else max(1, cores() // args.threads), args.threads, args.address,
                 torch=(opts.frontend or process.default_frontend(opts)[0]) == "mhpe")  # fmt: skip


def _available(root: Path, fmt: str, split: str) -> list[str]:
    from workbench.datasets.bop.dataset import is_bop_root
    from workbench.datasets.ycbv import is_ycbv_root

    if fmt == "ycbv":
        if not is_ycbv_root(root):
            raise BatchError(f"{root}: not a YCB-Video root (data/ and classes.txt inside); a BOP root takes --scenes")
        return sorted(p.name for p in (root / "data").iterdir() if p.is_dir())
    if not is_bop_root(root):
        raise BatchError(f"{root}: not a BOP dataset root (models/ and <split>/<scene>/scene_camera.json inside); a YCB-Video root takes --videos")
    if not (root / split).is_dir():
        raise BatchError(f"{root / split}: no such split folder (--split)")
    return sorted(p.name for p in (root / split).iterdir() if p.is_dir() and p.name.isdigit())


def _same(a: str, b: str) -> bool:
    return int(a) == int(b) if a.isdigit() and b.isdigit() else a == b  # 48 names 000048


def select(spec: str, available: list[str], flag: str) -> list[str]:
    """Videos of `available` named by SPEC: all, or comma-separated ids and ranges (a-b, both ends in)."""
    have = ", ".join(available) or "none"
    if spec == "all":
        if not available:
            raise BatchError(f"{flag} all: the dataset has no videos")
        return available
    chosen: set[str] = set()
    for item in filter(None, (s.strip() for s in spec.split(","))):
        lo, dash, hi = item.partition("-")
        if dash:
            if not (lo.isdigit() and hi.isdigit()) or int(lo) > int(hi):
                raise BatchError(f"{flag} {item}: a range is FIRST-LAST, two numbers, FIRST <= LAST")
            inside = [v for v in available if v.isdigit() and int(lo) <= int(v) <= int(hi)]
            if not inside:
                raise BatchError(f"{flag} {item}: none of the dataset's videos is in this range (it has {have})")
            missing = sorted(set(range(int(lo), int(hi) + 1)) - {int(v) for v in inside})
            if missing:
                print(f"note: {flag} {item}: {', '.join(f'{m:0{len(lo)}d}' for m in missing)} not in the dataset; running the {len(inside)} that are", file=sys.stderr)
            chosen.update(inside)
        else:
            match = [v for v in available if _same(v, item)]
            if not match:
                raise BatchError(f"{flag}: {item} is not in the dataset (it has {have})")
            chosen.update(match)
    if not chosen:
        raise BatchError(f"{flag} {spec!r}: names no video")
    return [v for v in available if v in chosen]


# --- one video, in a Ray task --------------------------------------------------------------


def incomplete(folder: Path) -> str | None:
    """Why `folder` is not a finished run folder (None if it is one)."""
    run = RunFolder(folder)
    if not run.summary.is_file():
        return "no summary.json"
    try:
        summary = json.loads(run.summary.read_text())
    except (OSError, ValueError) as exc:
        return f"summary.json unreadable ({exc})"
    if summary.get("interrupted"):
        return "the run was interrupted"
    if summary.get("stopped"):
        return f"the run stopped early: {summary['stopped']}"
    missing = [t for t in TABLES if not getattr(run, t).is_file()]
    return f"no {', '.join(f'{t}.parquet' for t in missing)}" if missing else None


def other_options(folder: Path, options: list[str]) -> str | None:
    """How the options a finished video ran with differ from `options` (None: the same, or not
    known: a run folder made by `process` itself counts as done)."""
    try:
        before = json.loads((folder / OPTIONS).read_text())["options"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if before == options:
        return None
    return f"was: {shlex.join(before) or 'none'}; now: {shlex.join(options) or 'none'}"


@contextmanager
def _output_to(log: TextIO) -> Iterator[None]:
    """Everything written to stdout / stderr, by Python, C libraries and child processes, into `log`."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


def _last_error(log: Path) -> str | None:
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.startswith("error:")]
    return lines[-1] if lines else None


def video_lock(video: str, folder: Path, batch_folder: Path) -> runlock.FolderLock:
    """The video's run folder lock, taken while no merge goes on (a merge holds every video's lock
    for its whole length: a run refused by it would be reported in use for nothing)."""
    merge_lock = Path(batch_folder) / MERGE_LOCK
    with runlock.holding(merge_lock, None, runlock.in_use_message(batch_folder, "a merge has held it for too long"), shared=True, wait_s=MERGE_WAIT_S):
        return runlock.acquire(RunFolder(folder).lock, f"python -m workbench.batch, video {video} of {batch_folder}",
                               runlock.in_use_message(folder, "not run by this batch"), wait_for_writer=True)


def run_video(video: str, argv: list[str], folder: str, threads: int, torch_threads: bool, options: list[str], batch_folder: str) -> VideoOutcome:
    """One video's `process` run, its output in FOLDER/batch.log (the Ray task's body), under the
    video folder's lock for the whole of it: a video another run holds comes back "in use", one
    finished meanwhile (by another batch) with these options "skipped"."""
    run = Path(folder)
    t0 = time.perf_counter()
    try:
        lock = video_lock(video, run, Path(batch_folder))
    except runlock.FolderInUse as exc:
        return VideoOutcome(video, "in use", time.perf_counter() - t0, f"in use by {exc.holder.describe()}")
    try:
        # looked at again under the lock: the batch's own look came before another batch could finish it
        if incomplete(run) is None and other_options(run, options) is None:
            return VideoOutcome(video, "skipped", time.perf_counter() - t0, None, run / LOG)
        (run / OPTIONS).write_text(json.dumps({"options": options}, indent=1))
        return _run_process(video, argv, run, threads, torch_threads, t0)
    finally:
        runlock.release(lock)


def _run_process(video: str, argv: list[str], run: Path, threads: int, torch_threads: bool, t0: float) -> VideoOutcome:
    log = run / LOG
    crash = None
    with open(log, "w", encoding="utf8") as f, _output_to(f):
        print("python -m workbench.process " + shlex.join(argv), flush=True)
        try:
            if torch_threads:
                import torch

                torch.set_num_threads(threads)  # the runtime env's OMP_NUM_THREADS covers what reads it at start
            from workbench.process import main

            rc = main(argv)
        except SystemExit as exc:  # argparse refusing an option (checked by the batch already)
            rc = exc.code if isinstance(exc.code, int) else 2
        except Exception as exc:
            traceback.print_exc()
            rc, crash = 1, f"{type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - t0
    if rc != 0:
        error = crash or _last_error(log) or f"python -m workbench.process exited with code {rc}"
    else:
        error = incomplete(run)
    return VideoOutcome(video, "failed" if error else "done", seconds, error, log)


# --- the batch -----------------------------------------------------------------------------


@contextmanager
def ray_session(batch: Batch) -> Iterator[int]:
    """Ray, local or the cluster at --address; yields how many videos run at once."""
    import ray

    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}  # each task's output is in its batch.log
    if batch.address:
        try:
            ray.init(address=batch.address, **quiet)
        except ConnectionError as exc:
            raise BatchError(f"--address {batch.address}: cannot connect to a Ray cluster there ({exc}); check the address (`ray status` on the head node), "
                             "and for a cluster with token authentication that its token is set here (RAY_AUTH_TOKEN)") from None
    else:
        ray.init(address="local", num_cpus=batch.workers * batch.threads, include_dashboard=False, object_store_memory=OBJECT_STORE_BYTES, **quiet)
    try:
        slots = max(1, int(ray.cluster_resources().get("CPU", 1) // batch.threads))
        yield min(slots, batch.workers) if batch.workers else slots
    finally:
        ray.shutdown()


def _videos(n: int) -> str:
    return f"{n} video{'s' * (n != 1)}"


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min" if s < 5400 else f"{s / 3600:.1f} h"


@dataclass
class Progress:
    """Counts over the videos, one line on stderr per event."""

    total: int
    slots: int
    done: int = 0
    failed: int = 0
    in_use: int = 0
    seconds: list[float] = field(default_factory=list)

    def line(self, running: int, queued: int, news: str) -> None:
        left = ""
        if self.seconds and running + queued:
            left = f", ~{_duration(np.mean(self.seconds) * math.ceil((running + queued) / self.slots))} left"
        elsewhere = f", {self.in_use} in use by another run" if self.in_use else ""
        print(f"[batch] {self.done}/{self.total} done, {running} running, {self.failed} failed{elsewhere}, {queued} queued{left} | {news}", file=sys.stderr, flush=True)


def run_videos(batch: Batch, videos: list[str], slots: int, heartbeat_s: float = 60.0) -> Iterator[VideoOutcome]:
    """Run `videos` as Ray tasks, `slots` at a time (Ray must be initialised); yields each outcome
    as it comes (so a Ctrl-C keeps those)."""
    import ray

    env = {k: str(batch.threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "POLARS_MAX_THREADS")}
    env["TQDM_MININTERVAL"] = "10"  # the run's progress bar: a line in batch.log every 10 s, not ten a second
    task = ray.remote(run_video).options(num_cpus=batch.threads, max_retries=0, runtime_env={"env_vars": env})  # a crash is reported, not retried
    queue = deque(videos)
    running: dict = {}  # ObjectRef -> (video, start)
    progress = Progress(len(videos), slots)

    def fill() -> None:
        while queue and len(running) < slots:
            v = queue.popleft()
            running[task.remote(v, batch.argv(v), str(batch.folder / v), batch.threads, batch.torch, batch.options, str(batch.folder))] = (v, time.monotonic())

    fill()
    while running:
        ready, _ = ray.wait(list(running), num_returns=1, timeout=heartbeat_s)
        if not ready:
            now = time.monotonic()
            progress.line(len(running), len(queue), "running: " + ", ".join(f"{v} ({_duration(now - t)})" for v, t in running.values()))
            continue
        for ref in ready:
            v, t0 = running.pop(ref)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died (a segfault, out of memory)
                what = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                out = VideoOutcome(v, "failed", time.monotonic() - t0, f"the Ray task died ({type(exc).__name__}: {what})", batch.folder / v / LOG)
            fill()  # before the line: it counts the next video as running
            if out.status == "in use":
                progress.in_use += 1
                progress.line(len(running), len(queue), f"{v}: {out.error}: not run by this batch")
                yield out
                continue
            if out.status == "skipped":
                progress.done += 1
                progress.line(len(running), len(queue), f"{v}: finished by another run meanwhile, with these options: not run again")
                yield out
                continue
            progress.seconds.append(out.seconds)
            if out.status == "done":
                progress.done += 1
                news = f"{v} done in {_duration(out.seconds)}"
            else:
                progress.failed += 1
                news = f"{v} FAILED: {out.error} (log: {out.log})"
            progress.line(len(running), len(queue), news)
            yield out


# --- merged outputs ------------------------------------------------------------------------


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
        s = json.loads(RunFolder(p).summary.read_text())
        per_video[v] = {b: {k: m.get(k) for k in SUMMARY_KEYS} for b, m in s["backends"].items()}
    backends = list(dict.fromkeys(b for rows in per_video.values() for b in rows))
    out: dict = {"keys": list(SUMMARY_KEYS), "videos": list(per_video), "per_video": per_video,
                 "videos_per_backend": {b: sum(b in rows for rows in per_video.values()) for b in backends}}  # fmt: skip
    for how in STATISTICS:
        out[how] = {b: {k: _stat([rows[b][k] for rows in per_video.values() if b in rows], how) for k in SUMMARY_KEYS} for b in backends}
    return out


def summary_frame(summary: dict) -> pl.DataFrame:
    """dataset_summary.parquet: one row per video x back end, then one per statistic x back end
    (`video` is "median" / "mean" there; `videos` is how many videos each row covers)."""
    rows = [{"video": v, "backend": b, "videos": 1, **m} for v, bs in summary["per_video"].items() for b, m in bs.items()]
    rows += [{"video": how, "backend": b, "videos": summary["videos_per_backend"][b], **m} for how in STATISTICS for b, m in summary[how].items()]
    schema = {"video": pl.String, "backend": pl.String, "videos": pl.Int64} | {k: pl.Float64 for k in SUMMARY_KEYS}
    return pl.DataFrame(rows, schema=schema)


def _video_folders(folder: Path) -> list[Path]:
    """The folders of `folder` a run has started in (a run takes its run.lock before anything else)."""
    return [p for p in sorted(folder.iterdir()) if p.is_dir() and p.name != MERGED and not p.name.startswith(".")
            and (RunFolder(p).lock.is_file() or (p / LOG).is_file() or RunFolder(p).summary.is_file())]  # fmt: skip


def merge(folder: Path) -> dict | None:
    """Rebuild the merged tables and the dataset summary from the finished run folders in `folder`
    (a batch folder OUT/NAME); returns the summary (with `left_out`: video -> why), None if no run is finished.
    Holds FOLDER/merge.lock and every video folder's lock while it reads: MergeRefused (the merged
    outputs left as they were) while a video of the folder is running."""
    folder = Path(folder)
    with ExitStack() as held:
        try:
            held.enter_context(runlock.holding(folder / MERGE_LOCK, f"merge of {folder} ({runlock.this_command()})",
                                               runlock.in_use_message(folder, "another merge of it is going"), wait_s=MERGE_WAIT_S))
        except runlock.FolderInUse as exc:
            raise MergeRefused(f"not merged: {exc}", {}) from None
        busy = {}
        for p in _video_folders(folder):
            try:
                held.enter_context(runlock.holding(RunFolder(p).lock, f"merge of {folder} ({runlock.this_command()})", runlock.in_use_message(p, "")))
            except runlock.FolderInUse as exc:
                busy[p.name] = exc.holder.describe()
        if busy:
            raise MergeRefused(f"{folder}: not merged while a video of it is running ({'; '.join(f'{v}: in use by {h}' for v, h in busy.items())}); "
                               "the merged outputs are left as they were: the batch running it merges when it finishes, or merge again then", busy)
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


COLUMNS = dict(zip(SUMMARY_KEYS, ["APE t (m)", "APE R (deg)", "RPE t (m)", "lm t (m)", "lm chordal", "lm sym", "s/frame"]))


def format_summary(summary: dict) -> str:
    df = summary_frame(summary)
    width = max(8, *(len(v) for v in df["video"]))
    lines = [f"{'video':<{width}}  {'back end':<12}" + "".join(f"{COLUMNS.get(k, k):>12}" for k in SUMMARY_KEYS)]
    for r, before in zip(df.iter_rows(named=True), [None, *df["video"]]):
        if r["video"] in STATISTICS and before not in STATISTICS:
            lines.append("")  # the statistics apart from the videos
        lines.append(f"{r['video']:<{width}}  {r['backend']:<12}" + "".join(f"{r[k]:>12.4f}" if r[k] is not None else f"{'-':>12}" for k in SUMMARY_KEYS))
    return "\n".join(lines)


# --- main ----------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    try:
        batch = plan(argv)
    except BatchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    todo, in_use = [], {}  # in_use: video -> who holds it
    for v in batch.videos:
        try:
            holder = runlock.running(batch.folder / v)
        except WorkbenchError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if holder is not None:  # its run task checks again, under the lock; this only spares starting it
            in_use[v] = f"in use by {holder.describe()}"
            print(f"{v}: {in_use[v]}: not run by this batch", file=sys.stderr)
            continue
        done, changed = incomplete(batch.folder / v) is None, other_options(batch.folder / v, batch.options)
        if done and changed is None:
            print(f"{v}: already done ({batch.folder / v / 'summary.json'}), skipped; delete {batch.folder / v} to run it again", file=sys.stderr)
        else:
            if done:
                print(f"{v}: done with other options ({changed}); running it again with these", file=sys.stderr)
            todo.append(v)
    outcomes: list[VideoOutcome] = []
    interrupted = False
    if todo:
        if batch.workers and not batch.address and batch.workers * batch.threads > cores():
            print(f"note: {batch.workers} workers x {batch.threads} threads on {cores()} cores: the videos will slow each other down", file=sys.stderr)
        where = f"the Ray cluster at {batch.address}" if batch.address else f"a local Ray instance, {batch.workers} at a time, {batch.threads} CPU each"
        print(f"[batch] {_videos(len(todo))} of {len(batch.videos)} to run on {where} -> {batch.folder}/<video>/", file=sys.stderr)
        t0 = time.perf_counter()
        try:
            with ray_session(batch) as slots:
                if batch.address:
                    print(f"[batch] the cluster runs {slots} at a time, {batch.threads} CPU each", file=sys.stderr)
                for out in run_videos(batch, todo, slots):
                    outcomes.append(out)
        except BatchError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            interrupted = True
            print("\ninterrupted: the unfinished videos are left incomplete; run the same command again to resume", file=sys.stderr)
        print(f"[batch] {_videos(sum(o.status == 'done' for o in outcomes))} run in {_duration(time.perf_counter() - t0)}", file=sys.stderr)
    failed = [o for o in outcomes if o.status == "failed"]
    in_use |= {o.video: o.error for o in outcomes if o.status == "in use"}
    try:
        summary = merge(batch.folder)
    except MergeRefused as exc:
        summary, refused = None, exc
    else:
        refused = None
    if refused is not None:
        print(str(refused), file=sys.stderr)
    elif summary is None:
        print(f"no finished run in {batch.folder}: nothing merged", file=sys.stderr)
    else:
        print(format_summary(summary))
        print(f"wrote {batch.folder / MERGED}/<table>/video=<id>/part.parquet ({', '.join(TABLES)}; {_videos(len(summary['videos']))}), "
              f"{batch.folder / SUMMARY_JSON}, {batch.folder / SUMMARY_PARQUET}")  # fmt: skip
        for v, why in summary["left_out"].items():
            if v not in {o.video for o in failed}:  # those are listed below, with their errors
                print(f"left out of the merged outputs: {v} ({why})", file=sys.stderr)
    # in use by another run, and not (yet) in the merged outputs: that run's batch merges them, or this command run again
    missing = [v for v in in_use if summary is None or v not in summary["videos"]]
    if missing or refused is not None:
        which = f"{', '.join(missing)} {'was' if len(missing) == 1 else 'were'} in use by another run, not run by this batch, and not merged" if missing else \
                "the merged outputs were not written"
        print(f"incomplete: {which}; run the same command again once the other run has finished, to merge everything", file=sys.stderr)
    if failed:
        print(f"error: {len(failed)} of {len(batch.videos)} videos failed (the others are written); fix them and run the same command again:", file=sys.stderr)
        for o in failed:
            print(f"  {o.video}: {o.error} (log: {o.log})", file=sys.stderr)
    return 130 if interrupted else 1 if failed else 3 if missing or refused is not None else 0


def generate_videos(root: Path, seeds: list[int], frames: int) -> list[str]:
    """A YCB-Video root of built-in scenes, video k (0000, 0001, ...) of seed seeds[k], with
    trajectories/{ground_truth,odometry}/<video>.txt: a dataset to try a batch on."""
    from workbench.datasets.synthetic import SyntheticConfig
    from workbench.generate import VIDEO, generate

    root = Path(root)
    videos = []
    for k, seed in enumerate(seeds):
        one = root / f".seed{seed}"
        generate(SyntheticConfig(frames=frames, seed=seed), one, progress=False)  # writes video 0000; moved to its id below
        video = f"{k:04d}"
        (root / "data").mkdir(parents=True, exist_ok=True)
        (one / "data" / VIDEO).rename(root / "data" / video)
        for kind in ("ground_truth", "odometry"):
            (root / "trajectories" / kind).mkdir(parents=True, exist_ok=True)
            (one / "trajectories" / kind / f"{VIDEO}.txt").rename(root / "trajectories" / kind / f"{video}.txt")
        if k == 0:  # the built-in models and classes are the same for every seed
            (one / "models").rename(root / "models")
            (one / "classes.txt").rename(root / "classes.txt")
        shutil.rmtree(one)
        videos.append(video)
    (root / "keyframe.txt").write_text("".join(f"{v}/{i + 1:06d}\n" for v in videos for i in range(frames)))
    return videos


if __name__ == "__main__":
    # run as workbench.batch, not __main__: Ray then ships run_video by reference, not by value
    from workbench.batch import main as _main

    sys.exit(_main())
