"""Long sequences: bounded back-end cost with the fixed-lag smoother, keyframes, and memory.

    .venv/bin/python benchmarks/long_runs.py                # everything (about an hour on 2 cores)
    .venv/bin/python benchmarks/long_runs.py --quick        # 300 / 1,000 frames, one seed: a smoke check

1. Per-frame back-end time (max-mixture, median over the last 200 frames) at 1k and 10k frames:
   full iSAM2 and the fixed-lag smoother (--lag seconds).
2. Translation APE on the built-in scene at 3,100 frames, seeds 0-2: full iSAM2, fixed-lag, and
   full iSAM2 with object factors at every k-th frame only (keyframes), with time per frame.
3. Peak resident memory of a whole run (`python -m workbench.process synthetic --frontend simulated
   --no-images --no-record --backend max-mixture --backend averaging`, tables on) at 1k and 10k
   frames, fixed-lag (and full iSAM2 at 1k and 3.1k: at 10k it takes most of an hour).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.backend.params import Isam2Params  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.simulated import SimulatorConfig  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

OUT = ROOT / "benchmarks" / "out"


def isam2(**kw) -> Isam2Params:
    """Settings for the iSAM2 back end (max-mixture's): the rest at their defaults."""
    return Isam2Params(**kw)


def run_backend(frames: int, seed: int, params: Isam2Params) -> tuple[float, float, float]:
    """(APE m, median ms/frame over the last 200 frames, mean ms/frame) of max-mixture, run by
    `run(spec)` without outputs (no tables: the back end's own cost)."""
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    res = run(RunSpec(ds, "simulated", SimulatorConfig(seed=0), backends=("max-mixture",), isam2=params, seed=0, output=OutputSpec.none()))
    slam = res.backends["max-mixture"]
    ape = res.summary.backends["max-mixture"].ape_translation_rmse_m
    return ape, 1000 * float(np.median(slam.seconds[-200:])), 1000 * float(np.mean(slam.seconds))


def peak_rss_mb(frames: int, smoother: str, lag: float) -> float:
    """Peak resident memory (MB) of one whole run in a fresh process."""
    code = (
        "import resource, sys; from workbench.process import main; rc = main(sys.argv[1:]); "
        "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)"
    )
    args = [
        "synthetic",
        "--frames",
        str(frames),
        "--frontend",
        "simulated",
        "--no-images",
        "--no-record",
        "--no-plots",
        "--backend",
        "max-mixture",
        "--backend",
        "averaging",
        "--smoother",
        smoother,
        "--lag",
        str(lag),
        "--out",
        str(OUT / "runs"),
        "--name",
        f"mem-{smoother}-{frames}",
    ]
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-2000:])
    return int(next(ln.split()[1] for ln in p.stdout.splitlines() if ln.startswith("PEAK"))) / 1024  # ru_maxrss: KB on Linux


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--lag", type=float, default=3.0, help="fixed-lag window, seconds (the built-in scene runs at 10 fps)")
    ap.add_argument("--skip", nargs="*", default=[], choices=["scaling", "ape", "memory"])
    a = ap.parse_args()
    short, long, ape_frames, seeds = (300, 1000, 600, [0]) if a.quick else (1000, 10000, 3100, [0, 1, 2])
    print(f"machine: {machine()}; {time.strftime('%Y-%m-%d')}")
    res: dict = {"lag_seconds": a.lag}
    fl = isam2(smoother="fixed-lag", lag=a.lag)
    if "scaling" not in a.skip:
        res["scaling"] = {}
        for name, p in (("fixed-lag", fl), ("isam2", isam2())):
            t = {n: run_backend(n, 0, p)[1] for n in (short, long)}
            res["scaling"][name] = t
            print(
                f"{name:<10} back-end ms/frame (median of the last 200): {t[short]:.2f} at {short} frames, {t[long]:.2f} at {long}: ratio {t[long] / t[short]:.2f}"
            )
    if "ape" not in a.skip:
        variants = {
            "isam2": isam2(),
            "fixed-lag": fl,
            "isam2 keyframes/3": isam2(keyframe_every=3),
            "fixed-lag keyframes/3": isam2(smoother="fixed-lag", lag=a.lag, keyframe_every=3),
            # GTSAM's own defaults: relinearise variables moved > 0.1, at every 10th update only
            "isam2 relinearise 0.1 / 10": isam2(relinearize_threshold=0.1, relinearize_skip=10),
        }
        res["ape"] = {}
        for name, p in variants.items():
            runs = [run_backend(ape_frames, s, p) for s in seeds]
            res["ape"][name] = {"ape": [r[0] for r in runs], "ms_mean": [r[2] for r in runs]}
        base = np.median(res["ape"]["isam2"]["ape"])
        for name, r in res["ape"].items():
            print(
                f"{name:<22} APE median {np.median(r['ape']):.4f} m ({', '.join(f'{x:.4f}' for x in r['ape'])}), {np.median(r['ape']) / base:.2f}x full iSAM2; "
                f"mean {np.median(r['ms_mean']):.2f} ms/frame ({ape_frames} frames)"
            )
    if "memory" not in a.skip:
        res["memory_mb"] = {}
        for smoother, (n1, n2) in (("fixed-lag", (short, long)), ("isam2", (short, ape_frames))):
            m = {n: peak_rss_mb(n, smoother, a.lag) for n in (n1, n2)}
            res["memory_mb"][smoother] = m
            print(f"peak RSS of a whole run ({smoother}): {m[n1]:.0f} MB at {n1} frames, {m[n2]:.0f} MB at {n2}: ratio {m[n2] / m[n1]:.2f}")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "long_runs.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
