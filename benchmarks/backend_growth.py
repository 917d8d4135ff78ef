"""Back ends that do not grow with the map (issue: the paper's length in 3 min): per-frame back-end
time at frame 300 and at frame 3,000, APE, and the component choices, before and after.

    .venv/bin/python benchmarks/backend_growth.py [--frames 3100] [--seeds 0,1,2] [--all-backends]

"before": max-mixture as a Python CustomFactor that re-selects whenever iSAM2 relinearises it, on
full iSAM2 (`--max-mixture-factor custom --smoother isam2`, the defaults until 2026-12-20).
"after": the defaults, the active component as a C++ between-factor swapped when a re-check at the
estimate finds another ahead, and `--smoother auto` (fixed-lag beyond 1,000 frames). Also "swap on
full iSAM2", to tell the two changes apart. Built-in scene without images, simulated front end,
no outputs (the back ends' own cost); the two runs of each seed side by side. Times are medians over
frames 250-349 and 2,950-3,049 of `Backend.seconds` (each step's update, and the re-check where it
decides swaps); wall is the whole run's.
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
from workbench.backend import default_backends  # noqa: E402
from workbench.backend.params import Isam2Params, MaxMixtureParams  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.simulated import SimulatorConfig  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

VARIANTS = {
    "before (custom, full iSAM2)": (MaxMixtureParams(factor="custom"), Isam2Params(smoother="isam2")),
    "swap, full iSAM2": (MaxMixtureParams(factor="swap"), Isam2Params(smoother="isam2")),
    "after (swap, auto)": (MaxMixtureParams(), Isam2Params()),
}


def one_run(frames: int, seed: int, mm: MaxMixtureParams, isam2: Isam2Params, backends: tuple[str, ...]) -> dict:
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    t0 = time.perf_counter()
    opts = {"max-mixture": mm} if "max-mixture" in backends else {}
    res = run(
        RunSpec(ds, "simulated", SimulatorConfig(seed=0), backends=backends, backend_options=opts, isam2=isam2, seed=0, output=OutputSpec.none())
    )
    wall = time.perf_counter() - t0
    out = {"wall": wall, "smoother": res.summary.smoother.kind}
    for name, slam in res.backends.items():
        ms = 1000 * np.asarray(slam.seconds)
        early, late = float(np.median(ms[250:350])), float(np.median(ms[2950:3050] if len(ms) >= 3050 else ms[-100:]))
        out[name] = {
            "ape": res.summary.backends[name].ape_translation_rmse_m,
            "early": early,
            "late": late,
            "mean": float(ms.mean()),
            # a fixed-lag run without outputs keeps no archive of retired observations to re-check
            "final": slam.final_active() if name == "max-mixture" and not slam.solver.marginalises else None,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3100)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--all-backends", action="store_true", help="the six default back ends (else max-mixture alone)")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    print(f"machine: {machine()}")
    backends = default_backends() if args.all_backends else ("max-mixture",)
    rows: dict[str, list[dict]] = {k: [] for k in VARIANTS}
    for seed in map(int, args.seeds.split(",")):
        for label, (mm, isam2) in VARIANTS.items():
            r = one_run(args.frames, seed, mm, isam2, backends)
            rows[label].append(r)
            for name in backends:
                b = r[name]
                print(
                    f"seed {seed} {label:<28} {name:<12} APE {b['ape']:.4f} m  ms/frame @300 {b['early']:6.2f}  @3000 {b['late']:6.2f}  "
                    f"(x{b['late'] / b['early']:.2f})  mean {b['mean']:6.2f}  [{r['smoother']}, wall {r['wall']:.0f} s]",
                    flush=True,
                )
        before, swap, after = (rows[k][-1]["max-mixture"] for k in VARIANTS)
        agree = np.mean(np.array(before["final"]) == np.array(swap["final"])) if len(before["final"]) == len(swap["final"]) else float("nan")
        print(
            f"seed {seed}: APE swap / before {swap['ape'] / before['ape']:.3f}, after / before {after['ape'] / before['ape']:.3f}; "
            f"final choices of swap and before the same for {100 * agree:.1f} % of observations"
        )
    for label, rs in rows.items():
        apes = [r["max-mixture"]["ape"] for r in rs]
        growth = [r["max-mixture"]["late"] / r["max-mixture"]["early"] for r in rs]
        print(
            f"{label:<28} max-mixture: APE median {np.median(apes):.4f} m; @3000 / @300 median x{np.median(growth):.2f}; "
            f"wall median {np.median([r['wall'] for r in rs]):.0f} s"
        )


if __name__ == "__main__":
    main()
