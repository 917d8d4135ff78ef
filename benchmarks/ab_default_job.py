"""The README's main job, start to exit, for two checkouts side by side (alternating, medians), with
each run's summary.json stages: how a change moved the job's time on this machine.

    .venv/bin/python benchmarks/ab_default_job.py OLD_CHECKOUT NEW_CHECKOUT [--repeats 3] [--frames 300]

Each checkout runs with this venv (PYTHONPATH=CHECKOUT), `python -m workbench.process synthetic`,
into benchmarks/out/ab/. Prints per run the start-to-exit seconds, the frame loop's seconds
(wall_seconds), the start-up (to the first frame) and the finish (last frame to exit), and its
stages, then the medians and the new/old ratios, and the CPU's flags.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "ab"


def one(checkout: Path, name: str, frames: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    t0, started = time.perf_counter(), time.time()
    subprocess.run(
        [sys.executable, "-m", "workbench.process", "synthetic", "--frames", str(frames), "--out", str(OUT), "--name", name],
        check=True,
        capture_output=True,
        cwd=checkout,
        env=env,
    )
    wall, ended = time.perf_counter() - t0, time.time()
    s = json.loads((OUT / name / "summary.json").read_text())
    split = {}
    if s.get("loop_started") and s.get("loop_ended"):  # summaries since 2026-12-20
        split = {"start-up_s": s["loop_started"] - started, "finish_s": ended - s["loop_ended"]}
    return {"exit_s": wall, "loop_s": s["wall_seconds"], **split, **{f"stage {k}": v for k, v in s["stage_seconds"].items()}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=300)
    a = ap.parse_args()
    print(f"machine: {machine()}")
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    for i in range(a.repeats):
        for which, path in (("old", a.old), ("new", a.new)):
            r = one(path.resolve(), f"{which}-{i}", a.frames)
            runs[which].append(r)
            print(f"repeat {i} {which}: " + ", ".join(f"{k} {v:.1f}" for k, v in r.items()), flush=True)
    keys = sorted({k for rs in runs.values() for r in rs for k in r}, key=lambda k: (k != "exit_s", k != "loop_s", k))
    med = {w: {k: float(np.median([r.get(k, 0.0) for r in rs])) for k in keys} for w, rs in runs.items()}
    print(f"medians of {a.repeats} ({a.frames} frames):")
    for k in keys:
        o, n = med["old"][k], med["new"][k]
        print(f"  {k:<22} old {o:7.1f} s   new {n:7.1f} s   new/old {n / o if o else float('nan'):.2f}")


if __name__ == "__main__":
    main()
