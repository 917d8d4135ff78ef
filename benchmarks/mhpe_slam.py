"""The paper's whole system on the built-in scene: the shipped MHPE model as front end, every
back end side by side, learned vs equal hypothesis weights.

    .venv/bin/python benchmarks/mhpe_slam.py [--frames 800] [--seeds 0 1 2]

Per seed: one run with the learned weights (all back ends) and one with --equal-weights (the back
ends that read weights: max-mixture, averaging, single). Prints translation APE per back end, the
ratios the MHPE issue targets (max-mixture vs averaging, random, oracle) and their medians over
seeds; writes benchmarks/out/mhpe_slam.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
WEIGHTED = ("max-mixture", "averaging", "single")


def main() -> None:
    from workbench.backend import default_backends
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS
    from workbench.frontends.mhpe.options import MhpeOptions
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    print(f"machine: {machine()}; front end: the shipped MHPE model; {args.frames} frames")
    report = {"machine": machine(), "frames": args.frames, "seeds": args.seeds, "runs": {}}
    for seed in args.seeds:
        row = {}
        for mode, backends, equal in (("learned", default_backends(), False), ("equal", WEIGHTED, True)):
            ds = SyntheticDataset(SyntheticConfig(frames=args.frames, seed=seed))
            res = run(
                RunSpec(
                    ds,
                    "mhpe",
                    MhpeOptions(SHIPPED_WEIGHTS, equal_weights=equal),
                    backends=tuple(backends),
                    seed=seed,
                    output=OutputSpec.quiet(OUT / "runs", f"mhpe-slam-s{seed}-{mode}"),
                )
            )
            for b, m in res.summary.backends.items():
                row[f"{b}" if mode == "learned" else f"{b} (equal weights)"] = m.ape_translation_rmse_m
        report["runs"][seed] = row
        mm = row["max-mixture"]
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
        print(
            f"  max-mixture / averaging {mm / row['averaging']:.2f}, / random {mm / row['random']:.2f}, / oracle {mm / row['oracle']:.2f}; "
            f"equal weights: max-mixture {row['max-mixture (equal weights)']:.3f} m"
        )
    ratios = {
        "max-mixture / averaging": [r["max-mixture"] / r["averaging"] for r in report["runs"].values()],
        "max-mixture / random": [r["max-mixture"] / r["random"] for r in report["runs"].values()],
        "max-mixture / oracle": [r["max-mixture"] / r["oracle"] for r in report["runs"].values()],
        "max-mixture learned / equal weights": [r["max-mixture"] / r["max-mixture (equal weights)"] for r in report["runs"].values()],
        "averaging learned / equal weights": [r["averaging"] / r["averaging (equal weights)"] for r in report["runs"].values()],
    }
    report["ratios"] = ratios
    print("\nmedian over seeds (translation APE ratios):")
    for k, v in ratios.items():
        print(f"  {k:<38} {np.median(v):.2f}   (per seed {', '.join(f'{x:.2f}' for x in v)})")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "mhpe_slam.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
