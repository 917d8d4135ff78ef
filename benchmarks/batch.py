"""Batch on Ray: 4 generated videos with 1 and with 2 Ray workers (throughput, videos per second),
and the same outputs as 4 sequential `python -m workbench.process` runs.

    .venv/bin/python benchmarks/batch.py               # 4 videos x 150 frames, about 5 minutes on 2 idle cores
    .venv/bin/python benchmarks/batch.py --frames 40   # a smoke check

Every run is `--frontend simulated --no-record` (the default front end on a YCB-Video root is the
simulator anyway; a recording adds a writer process per run, which on 2 cores would measure the
recorder, not the batch). A control without Ray, two `process` runs at once against one after
another, says what parallelism the machine had to give at the time (it is shared). Prints the
figures and writes benchmarks/out/batch.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.batch.execute import ray_session, run_videos  # noqa: E402
from workbench.batch.merge import merge  # noqa: E402
from workbench.batch.plan import plan  # noqa: E402
from workbench.core.summary import TIMING_FIELDS  # noqa: E402
from workbench.generate import generate_videos  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
OPTIONS = ["--frontend", "simulated", "--no-record"]
TIMING = set(TIMING_FIELDS)  # differ run to run; every other summary number must not


def without_timing(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in TIMING}
    out["backends"] = {b: {k: v for k, v in m.items() if k not in TIMING} for b, m in summary["backends"].items()}
    return out


def _process_argv(data: Path, v: str, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "workbench.process",
        str(data),
        "--video",
        v,
        "--odometry",
        str(data / "trajectories/odometry" / f"{v}.txt"),
        "--out",
        str(out),
        "--name",
        v,
        *OPTIONS,
    ]


def _wait(p: subprocess.Popen) -> None:
    _, err = p.communicate()
    if p.returncode:
        sys.exit(f"{' '.join(map(str, p.args))} failed:\n{err[-2000:]}")


def sequential(data: Path, videos: list[str], out: Path) -> list[float]:
    """Each video as its own `python -m workbench.process`, one after another; seconds of each."""
    seconds = []
    for v in videos:
        t0 = time.perf_counter()
        _wait(subprocess.Popen(_process_argv(data, v, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        seconds.append(time.perf_counter() - t0)
    return seconds


def side_by_side(data: Path, videos: list[str], out: Path) -> float:
    """The control: `process` runs of `videos` all at once, no Ray; seconds until the last ends.
    Against the same runs one after another it says how much parallelism the machine has to give."""
    t0 = time.perf_counter()
    for p in [subprocess.Popen(_process_argv(data, v, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for v in videos]:
        _wait(p)
    return time.perf_counter() - t0


def batch(data: Path, out: Path, workers: int) -> dict:
    """The batch as main() runs it, timed: the tasks alone, and end to end (Ray start, merge)."""
    b = plan(
        [
            str(data),
            "--videos",
            "all",
            "--odometry",
            str(data / "trajectories/odometry"),
            "--out",
            str(out.parent),
            "--name",
            out.name,
            "--workers",
            str(workers),
            *OPTIONS,
        ]
    )
    t0 = time.perf_counter()
    with ray_session(b) as slots:
        t1 = time.perf_counter()
        outcomes = list(run_videos(b, b.videos, slots))
        t2 = time.perf_counter()
    merge(b.folder)
    t3 = time.perf_counter()
    failed = [o for o in outcomes if o.status != "done"]
    if failed:
        sys.exit(f"{len(failed)} videos failed with {workers} workers: " + "; ".join(f"{o.video}: {o.error} ({o.log})" for o in failed))
    n = len(outcomes)
    return {
        "workers": workers,
        "videos": n,
        "tasks_s": t2 - t1,
        "end_to_end_s": t3 - t0,
        "ray_start_s": t1 - t0,
        "videos_per_s": n / (t2 - t1),
        "videos_per_s_end_to_end": n / (t3 - t0),
        "per_video_s": sorted(round(o.seconds, 2) for o in outcomes),
    }


def same_outputs(a: Path, b: Path, videos: list[str]) -> list[str]:
    """Differences between two sets of run folders: summary numbers but timing, and the tables
    without a time column."""
    diffs = []
    for v in videos:
        sa, sb = (json.loads((f / v / "summary.json").read_text()) for f in (a, b))
        if without_timing(sa) != without_timing(sb):
            diffs.append(f"{v}: summary.json")
        for table in ("hypotheses", "choices", "annotations"):
            if not pl.read_parquet(a / v / f"{table}.parquet").equals(pl.read_parquet(b / v / f"{table}.parquet")):
                diffs.append(f"{v}: {table}.parquet")
        fa, fb = (pl.read_parquet(f / v / "frames.parquet").drop("seconds") for f in (a, b))
        if not fa.equals(fb):
            diffs.append(f"{v}: frames.parquet")
    return diffs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--videos", type=int, default=4)
    args = ap.parse_args()
    work = OUT / "batch"
    shutil.rmtree(work, ignore_errors=True)
    data = work / "data"
    load = [os.getloadavg()[0]]
    t = time.perf_counter()
    videos = generate_videos(data, list(range(args.videos)), args.frames)
    print(f"generated {len(videos)} videos x {args.frames} frames in {time.perf_counter() - t:.0f} s -> {data}", flush=True)
    seq = sequential(data, videos, work / "sequential")
    seq_s = sum(seq)
    print(f"sequential process runs: {seq_s:.1f} s ({len(videos) / seq_s:.4f} videos/s), each {[round(x, 1) for x in seq]}", flush=True)
    pair_s = side_by_side(data, videos[:2], work / "side_by_side")
    control = sum(seq[:2]) / pair_s
    print(
        f"control, no Ray: {videos[0]} and {videos[1]} as two process runs at once: {pair_s:.1f} s, {control:.2f}x the throughput of one after another",
        flush=True,
    )
    runs = {}
    for w in (1, 2):
        runs[w] = batch(data, work / f"workers{w}", w)
        load.append(os.getloadavg()[0])
        print(
            f"{w} worker{'s' * (w > 1)}: tasks {runs[w]['tasks_s']:.1f} s ({runs[w]['videos_per_s']:.4f} videos/s), end to end {runs[w]['end_to_end_s']:.1f} s "
            f"(Ray start {runs[w]['ray_start_s']:.1f} s), per video {runs[w]['per_video_s']}",
            flush=True,
        )
    ratio = runs[2]["videos_per_s"] / runs[1]["videos_per_s"]
    ratio_e2e = runs[2]["videos_per_s_end_to_end"] / runs[1]["videos_per_s_end_to_end"]
    diffs = {f"workers{w}": same_outputs(work / "sequential", work / f"workers{w}", videos) for w in (1, 2)}
    result = {
        "machine": machine(),
        "load_average_1min": load,  # before, after 1 worker, after 2: the machine is shared
        "frames": args.frames,
        "videos": videos,
        "options": OPTIONS,
        "sequential_s": seq,
        "side_by_side_s": pair_s,
        "control_ratio_two_process_runs_at_once": control,
        "runs": runs,
        "throughput_ratio_2_over_1": ratio,
        "throughput_ratio_2_over_1_end_to_end": ratio_e2e,
        "differences_from_sequential": diffs,
    }
    OUT.mkdir(exist_ok=True)
    (OUT / "batch.json").write_text(json.dumps(result, indent=2))
    print(f"\nmachine: {result['machine']}; 1-min load average {', '.join(f'{x:.1f}' for x in load)}")
    print(f"throughput 2 workers / 1 worker: {ratio:.2f} (tasks), {ratio_e2e:.2f} (end to end, with Ray's start and the merge); target >= 1.6")
    print(f"what this machine gave two plain process runs at once (the control): {control:.2f}")
    for k, d in diffs.items():
        print(f"{k} vs sequential process runs: {'identical (summary numbers but timing, tables)' if not d else 'DIFFERENT: ' + ', '.join(d)}")
    print(f"wrote {OUT / 'batch.json'}")


if __name__ == "__main__":
    main()
