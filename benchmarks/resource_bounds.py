"""Resource bounds: peak memory of reading a hypotheses table of 10 million rows.

    .venv/bin/python benchmarks/resource_bounds.py [--rows 10000000]

Writes a parquet table (frames x 5 objects x 5 hypotheses) and reads it with the file front end's
reader in a fresh process, (a) as a 300-frame run does (rows of other frames skipped before any
pose is built) and (b) whole; prints each one's peak resident memory and time.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

CHILD = """
import resource, sys, time
from workbench.frontends.file import read_hypotheses
t = time.perf_counter()
by_frame, counts = read_hypotheses(sys.argv[1], {"mug", "can", "box", "bowl", "clamp"}, None if sys.argv[2] == "all" else int(sys.argv[2]))
print(len(by_frame), sum(len(v) for v in by_frame.values()), time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def main() -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=10_000_000)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    n = args.rows
    rng = np.random.default_rng(0)
    idx = np.arange(n)
    objects = np.array(["mug", "can", "box", "bowl", "clamp"])
    q = rng.normal(size=(n, 4))
    table = pa.table(
        {
            "frame": idx // 25,
            "object": objects[(idx // 5) % 5],
            "hypothesis": idx % 5,
            "qw": q[:, 0],
            "qx": q[:, 1],
            "qy": q[:, 2],
            "qz": q[:, 3],
            "tx": rng.normal(0, 1, n),
            "ty": rng.normal(0, 1, n),
            "tz": rng.uniform(2, 8, n),
            "weight": rng.uniform(0.1, 1, n),
        }
    )
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "big.parquet"
        pq.write_table(table, path)
        del table, q
        print(f"{n:,} rows ({n // 25:,} frames x 5 objects x 5 hypotheses), {path.stat().st_size / 1e6:.0f} MB parquet")
        for frames in ("300", "all"):
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", CHILD, str(path), frames], capture_output=True, text=True, cwd=ROOT)
            if out.returncode != 0:
                print(f"  frames {frames}: failed: {out.stderr[-400:]}")
                continue
            nf, nh, secs, rss = out.stdout.split()
            print(
                f"  read for {'a 300-frame run' if frames == '300' else 'all frames':<16}: {int(nf):>9,} frames, {int(nh):>10,} hypothesis sets, "
                f"{float(secs):6.1f} s, peak resident memory {float(rss):7.0f} MB (wall {time.perf_counter() - t0:.1f} s)"
            )


if __name__ == "__main__":
    main()
