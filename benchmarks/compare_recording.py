"""The comparison recording of two default-shaped runs: its size and the time to build it, beside
copying the two recordings.

    .venv/bin/python benchmarks/compare_recording.py [--frames 300] [--repeats 3] [--reuse]

Two runs of the built-in scene (rendering on, the simulated front end, all default back ends) over
the same frames, the second with inclusion rate 0.5; then, alternating, `repeats` times each:
`write_comparison_recording` of the two, and `shutil.copy` of their two recording.rrd files (both
into the page cache, side by side). Also times only reading (decoding) both recordings with Rerun's
chunk reader: the floor of any build that goes through Rerun. Targets: combined size <= 1.1 x the
sum, build time <= 1.5 x the copy time. --reuse: keep runs already in benchmarks/out/compare_recording.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.simulated import SimulatorConfig  # noqa: E402
from workbench.recording.comparison import write_comparison_recording  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "compare_recording"
RUNS = {"rate0.9": 0.9, "rate0.5": 0.5}


def cpu_flags() -> str:
    p = subprocess.run("lscpu | grep -o 'amx[a-z_0-9]*\\|avx512_bf16'", shell=True, capture_output=True, text=True)
    return " ".join(p.stdout.split()) or "(no amx, no avx512_bf16)"


def make_runs(frames: int, reuse: bool) -> dict[str, Path]:
    folders = {}
    for name, rate in RUNS.items():
        folder = OUT / name
        if not (reuse and (folder / "recording.rrd").is_file()):
            t0 = time.perf_counter()
            ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=0))
            run(RunSpec(ds, "simulated", SimulatorConfig(inclusion_rate=rate), output=OutputSpec(OUT, name, progress=False, plots=False)))
            print(f"run {name}: {frames} frames in {time.perf_counter() - t0:.1f} s")
        folders[name] = folder
    return folders


def read_both(folders: dict[str, Path]) -> None:
    from rerun.chunk import RrdReader

    for f in folders.values():
        RrdReader(f / "recording.rrd").stream().to_chunks()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reuse", action="store_true")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    print(f"machine: {machine()}; CPU flags: {cpu_flags()}")
    folders = make_runs(args.frames, args.reuse)
    runs = list(folders.items())
    work = OUT / "work"
    work.mkdir(parents=True, exist_ok=True)
    out = write_comparison_recording(runs, work / "compare.rrd")  # warm-up: imports, page cache
    times: dict[str, list[float]] = {"build": [], "copy": [], "read": []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = write_comparison_recording(runs, work / "compare.rrd")
        times["build"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for name, f in runs:
            shutil.copy(f / "recording.rrd", work / f"{name}.rrd")
        times["copy"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        read_both(folders)
        times["read"].append(time.perf_counter() - t0)
    sizes = {name: (f / "recording.rrd").stat().st_size for name, f in runs}
    total, combined = sum(sizes.values()), out.stat().st_size
    print(
        "sizes: " + ", ".join(f"{n} {s / 1e6:.2f} MB" for n, s in sizes.items()) + f"; sum {total / 1e6:.2f} MB; combined {combined / 1e6:.2f} MB; "
        f"ratio {combined / total:.3f} (target <= 1.1)"
    )
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(
        f"build {1000 * med['build']:.0f} ms vs copy {1000 * med['copy']:.0f} ms (medians of {args.repeats}, alternating): "
        f"ratio {med['build'] / med['copy']:.1f} (target <= 1.5)"
    )
    print(
        f"reading both recordings alone (Rerun's chunk reader, no writing): {1000 * med['read']:.0f} ms = {med['read'] / med['copy']:.1f} x the copy"
    )
    print("all times (ms): " + "; ".join(f"{k} " + ", ".join(f"{1000 * t:.0f}" for t in v) for k, v in times.items()))


if __name__ == "__main__":
    main()
