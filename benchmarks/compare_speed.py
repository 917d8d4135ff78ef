"""How long `python -m workbench.compare` takes on two 300-frame default runs (target: tables and
printout <= 5 s). Makes the two runs (MHPE, the default, and the ambiguity simulator) under
benchmarks/out/compare/ unless given:

    .venv/bin/python benchmarks/compare_speed.py [RUN_A RUN_B] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "compare"


def default_runs() -> list[Path]:
    runs = []
    for name, extra in (("mhpe", []), ("simulated", ["--frontend", "simulated"])):
        folder = OUT / name
        if not (folder / "summary.json").is_file():
            subprocess.run(
                [sys.executable, "-m", "workbench.process", "synthetic", "--out", str(OUT), "--name", name, "--no-plots", *extra],
                check=True,
                stdout=subprocess.DEVNULL,
            )
        runs.append(folder)
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="*")
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args()
    runs = a.runs or default_runs()
    from workbench.analysis.compare import compare, report, write

    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        c = compare(runs)
        write(c, OUT / "out")
        text = report(c, OUT / "out")
        times.append(time.perf_counter() - t0)
    print(f"machine: {machine()}")
    print(f"runs: {', '.join(map(str, runs))} ({c.observations.height} observations, {c.metrics.height} metric rows)")
    print(
        f"compare + write + printout: median {statistics.median(times):.2f} s over {a.repeats} (min {min(times):.2f}, max {max(times):.2f}); target <= 5 s"
    )
    print(f"printout: {len(text.splitlines())} lines")
    cli = []
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "workbench.compare", *map(str, runs), "--out", str(OUT / "out")], check=True, stdout=subprocess.DEVNULL)
        cli.append(time.perf_counter() - t0)
    print(f"python -m workbench.compare, start to exit: median {statistics.median(cli):.2f} s over 3")


if __name__ == "__main__":
    main()
