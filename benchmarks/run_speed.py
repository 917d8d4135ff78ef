"""Render time, default run time per frame and each stage's share of it, recording overhead and
size, and the README's command start to exit, with the CPU's flags (a newcomer's benchmark).

    .venv/bin/python benchmarks/run_speed.py [--frames 300] [--repeats 3]

Runs the default job (built-in scene, the shipped MHPE front end, all back ends) with and without
the recording, alternating, `repeats` times each; prints medians, the ratio and the stages' shares
of a frame (summary.json `stage_seconds`: dataset = render, front end, back ends, tables,
recording). Then times `python -m workbench.process synthetic`, start to exit (imports, run,
outputs, recording optimisation), `repeats` times.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS  # noqa: E402
from workbench.frontends.mhpe.options import MhpeOptions  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

OUT = ROOT / "benchmarks" / "out"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frontend", choices=["mhpe", "simulated"], default="mhpe")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    print(f"machine: {machine()}")
    ds = SyntheticDataset(SyntheticConfig(frames=args.frames))
    r = ds.renderer()
    for k in range(5):  # warm-up
        r.render(ds.camera_poses[k])
    t = []
    for k in range(100):
        t0 = time.perf_counter()
        r.render(ds.camera_poses[k % len(ds)])
        t.append(time.perf_counter() - t0)
    print(f"render RGB + depth + labels, 640x480: median {1000 * np.median(t):.1f} ms per frame")
    t = []
    for k in range(50):
        t0 = time.perf_counter()
        ds.frame(k % len(ds))
        t.append(time.perf_counter() - t0)
    print(f"whole built-in frame (render + visibility + boxes): median {1000 * np.median(t):.1f} ms")
    rec_s, norec_s, sizes, stages = [], [], [], []
    for i in range(args.repeats):
        for record in (True, False):
            ds = SyntheticDataset(SyntheticConfig(frames=args.frames))
            t0 = time.perf_counter()
            res = run(
                RunSpec(
                    ds,
                    args.frontend,
                    MhpeOptions(SHIPPED_WEIGHTS) if args.frontend == "mhpe" else None,
                    output=OutputSpec(OUT / "runs", f"speed-{record}", record=record, progress=False),
                )
            )
            dt = time.perf_counter() - t0
            (rec_s if record else norec_s).append(dt / args.frames)
            if record:
                sizes.append((res.folder / "recording.rrd").stat().st_size / args.frames / 1024)
                stages.append(res.summary.stage_seconds)
        print(f"repeat {i}: with recording {1000 * rec_s[-1]:.0f} ms/frame, without {1000 * norec_s[-1]:.0f} ms/frame, {sizes[-1]:.1f} KB/frame")
    print(
        f"default run ({args.frames} frames, 6 back ends): median {1000 * np.median(rec_s):.0f} ms per frame with the recording, "
        f"{1000 * np.median(norec_s):.0f} ms without; overhead ratio {np.median(rec_s) / np.median(norec_s):.2f}; "
        f"recording {np.median(sizes):.1f} KB per frame"
    )
    total = {k: float(np.median([st[k] for st in stages])) for k in stages[0]}
    whole = sum(total.values())
    print(
        "stages of a frame (with the recording, medians): "
        + ", ".join(f"{k} {1000 * v / args.frames:.1f} ms ({100 * v / whole:.0f} %)" for k, v in total.items())
    )
    if args.frames == 300 and args.frontend == "mhpe":
        cli_start_to_exit(args.repeats)


def cli_start_to_exit(repeats: int) -> None:
    """The README's first command, start to exit, split into start-up (to the first frame), the
    frame loop and the finish (last frame to exit: final estimates, tables, plots, closing and
    optimising the recording), with every stage of its summary.json."""
    import subprocess

    from workbench.core.summary import read_summary

    parts: list[tuple[float, float, float, float]] = []
    stages: list[dict[str, float]] = []
    for _ in range(repeats):
        t0 = time.time()
        subprocess.run(
            [sys.executable, "-m", "workbench.process", "synthetic", "--out", str(OUT / "runs"), "--name", "cli"],
            check=True,
            capture_output=True,
            cwd=ROOT,
        )
        t1 = time.time()
        s = read_summary(OUT / "runs" / "cli" / "summary.json")
        assert s.loop_started is not None and s.loop_ended is not None
        parts.append((t1 - t0, s.loop_started - t0, s.loop_ended - s.loop_started, t1 - s.loop_ended))
        stages.append(s.stage_seconds)
    med = np.median(np.array(parts), axis=0)
    print(
        f"`python -m workbench.process synthetic` (the default job), start to exit: median {med[0]:.1f} s "
        f"({', '.join(f'{p[0]:.1f}' for p in parts)}): start-up {med[1]:.1f} s, frame loop {med[2]:.1f} s, last frame to exit {med[3]:.1f} s"
    )
    print("its stages (summary.json stage_seconds, medians): " + ", ".join(f"{k} {np.median([st[k] for st in stages]):.1f} s" for k in stages[0]))


if __name__ == "__main__":
    main()
