"""Running a batch's videos: one `workbench.run.pipeline.run(spec)` per video in a Ray task, its output
in the video folder's batch.log, its result or typed error back to the batch."""

from __future__ import annotations

import json
import logging
import math
import sys
import time
import traceback
from collections import deque
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from workbench.batch.merge import LOG, MERGE_LOCK, MERGE_WAIT_S, incomplete
from workbench.batch.plan import OPTIONS, Batch, BatchError, other_options
from workbench.core import runlock
from workbench.core.errors import WorkbenchError
from workbench.core.layout import RunFolder
from workbench.run.spec import RunSpec

OBJECT_STORE_BYTES = 256 * 1024 * 1024  # only small results travel; Ray's default takes 30 % of the RAM


@dataclass
class VideoOutcome:
    video: str
    status: str  # "done", "failed", "in use" (by another run: not run here) or "skipped" (another run finished it meanwhile)
    seconds: float = 0.0
    error: str | None = None
    log: Path | None = None


def video_lock(video: str, folder: Path, batch_folder: Path) -> runlock.FolderLock:
    """The video's run folder lock, taken while no merge goes on (a merge holds every video's lock
    for its whole length: a run refused by it would be reported in use for nothing)."""
    merge_lock = Path(batch_folder) / MERGE_LOCK
    with runlock.holding(
        merge_lock, None, runlock.in_use_message(batch_folder, "a merge has held it for too long"), shared=True, wait_s=MERGE_WAIT_S
    ):
        return runlock.acquire(
            RunFolder(folder).lock,
            f"python -m workbench.batch, video {video} of {batch_folder}",
            runlock.in_use_message(folder, "not run by this batch"),
            wait_for_writer=True,
        )


def run_video(
    video: str, spec: RunSpec, folder: str, threads: int, torch_threads: bool, options: list[str], batch_folder: str, command: str
) -> VideoOutcome:
    """One video's run (the Ray task's body), its output in FOLDER/batch.log, under the video
    folder's lock for the whole of it: a video another run holds comes back "in use", one finished
    meanwhile (by another batch) with these options "skipped"."""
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
        if torch_threads:
            import torch

            torch.set_num_threads(threads)  # the runtime env's OMP_NUM_THREADS covers what reads it at start
        return _run_logged(video, spec, run, command, t0)
    finally:
        runlock.release(lock)


def _run_logged(video: str, spec: RunSpec, run: Path, command: str, t0: float) -> VideoOutcome:
    """run(spec) with everything it says (print, log, progress bar) in RUN/batch.log; its error, typed."""
    from workbench.run.cli import report
    from workbench.run.pipeline import run as run_spec

    log_path = run / LOG
    with open(log_path, "w", encoding="utf8") as log, redirect_stdout(log), redirect_stderr(log), _logging_to(log):
        print(command, flush=True)
        try:
            result = run_spec(spec, announce=print, command=command)
            rc = report(result)
        except WorkbenchError as exc:
            print(f"error: {exc}")
            return VideoOutcome(video, "failed", time.perf_counter() - t0, str(exc), log_path)
        except Exception as exc:  # a bug: its traceback in the log, the batch goes on
            traceback.print_exc(file=log)
            return VideoOutcome(video, "failed", time.perf_counter() - t0, f"crashed: {type(exc).__name__}: {exc}", log_path)
    if rc != 0:
        why = result.stopped or result.recording_incomplete or f"exit code {rc}"
        return VideoOutcome(video, "failed", time.perf_counter() - t0, why, log_path)
    why = incomplete(run)
    return VideoOutcome(video, "failed" if why else "done", time.perf_counter() - t0, why, log_path)


@contextmanager
def _logging_to(stream) -> Iterator[None]:
    """The workbench's log records into `stream` for the task's length."""
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    old = root.level
    root.setLevel(logging.INFO)
    for quiet in ("evo", "numexpr"):
        logging.getLogger(quiet).setLevel(logging.WARNING)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(old)


@contextmanager
def ray_session(batch: Batch) -> Iterator[int]:
    """Ray, local or the cluster at --address; yields how many videos run at once."""
    import ray

    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}  # each task's output is in its batch.log
    if ray.is_initialized() and not batch.address:  # the caller's own Ray (a notebook, a test module): used as it is, left running
        slots = max(1, int(ray.cluster_resources().get("CPU", 1) // batch.threads))
        yield min(slots, batch.workers) if batch.workers else slots
        return
    if batch.address:
        try:
            ray.init(address=batch.address, **quiet)
        except ConnectionError as exc:
            raise BatchError(
                f"--address {batch.address}: cannot connect to a Ray cluster there ({exc}); check the address (`ray status` on the head node), "
                "and for a cluster with token authentication that its token is set here (RAY_AUTH_TOKEN)"
            ) from None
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
        print(
            f"[batch] {self.done}/{self.total} done, {running} running, {self.failed} failed{elsewhere}, {queued} queued{left} | {news}",
            file=sys.stderr,
            flush=True,
        )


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
            running[task.remote(*batch.task(v))] = (v, time.monotonic())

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
