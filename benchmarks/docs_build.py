"""The documentation's targets (issue 43): the README's length, the site's strict build time.

    .venv/bin/python benchmarks/docs_build.py [--repeats 3]

Builds the site `--repeats` times with `mkdocs build --strict` (as .ci/run does) into a scratch
folder and prints the median, the README's and each docs page's line count, and the CPU's flags.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    mkdocs = Path(sys.executable).parent / "mkdocs"
    times = []
    for _ in range(a.repeats):
        with tempfile.TemporaryDirectory() as site:
            t0 = time.perf_counter()
            p = subprocess.run(
                [str(mkdocs), "build", "--strict", "--quiet", "--site-dir", site],
                cwd=ROOT,
                capture_output=True,
                text=True,
                env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
            )
            times.append(time.perf_counter() - t0)
            if p.returncode != 0:
                sys.exit(f"mkdocs build --strict failed:\n{p.stderr[-2000:]}")
    print(machine())
    readme = len((ROOT / "README.md").read_text().splitlines())
    print(f"README.md: {readme} lines (target <= 200)")
    pages = sorted((ROOT / "docs").glob("*.md"))
    print("docs pages: " + ", ".join(f"{p.stem} {len(p.read_text().splitlines())}" for p in pages))
    print(f"mkdocs build --strict: median {statistics.median(times):.1f} s of {a.repeats} ({', '.join(f'{t:.1f}' for t in times)}) (target <= 60 s)")


if __name__ == "__main__":
    main()
