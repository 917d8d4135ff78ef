"""SLAM on a network's hypotheses along real camera paths: semi-real YCB-Video sequences rendered
from the meshes (workbench.datasets.semireal with render=True: the real camera trajectory of a
video, its real ORB-SLAM3 odometry, five YCB-Video objects placed where the camera looks), the
shipped YCB-Video MHPE as the front end, every back end side by side on the same hypotheses.

    .venv/bin/python benchmarks/mhpe_semireal.py [--videos 0050 0052 0053] [--frames N] [--weights W]

Prints each video's translation APE per back end and the ratios of max-mixture to averaging,
random and oracle (the targets: <= 0.6, <= 0.5, <= 1.2). Runs go to benchmarks/out/mhpe_semireal/.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "ycbv"
OUT = ROOT / "benchmarks" / "out" / "mhpe_semireal"
KEY = "ape_translation_rmse_m"


def main() -> int:
    from workbench.datasets.semireal import SemiRealDataset
    from workbench.frontends.mhpe.frontend import SHIPPED_YCBV_WEIGHTS
    from workbench.frontends.mhpe.options import MhpeOptions
    from workbench.pipeline import run
    from workbench.spec import OutputSpec, RunSpec

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", nargs="+", default=["0050", "0052", "0053"])
    ap.add_argument("--frames", type=int, help="first N frames of each video (default: all)")
    ap.add_argument("--weights", type=Path, default=SHIPPED_YCBV_WEIGHTS)
    a = ap.parse_args()
    print(machine())
    report = {"machine": machine(), "weights": str(a.weights), "videos": {}}
    for v in a.videos:
        tr = DATA / "trajectories"
        ds = SemiRealDataset(tr / "ground_truth" / f"{v}.txt", tr / "orbslam3_odometry" / f"{v}.txt", DATA / "models", frames=a.frames, render=True)
        res = run(RunSpec(ds, "mhpe", MhpeOptions(a.weights), output=OutputSpec(OUT, v, record=False, plots=False)))
        ape = {b: m[KEY] for b, m in res.summary["backends"].items()}
        mm = ape["max-mixture"]
        ratios = {k: mm / ape[k] for k in ("averaging", "random", "oracle") if k in ape}
        report["videos"][v] = {"frames": len(ds), "ape_m": ape, "ratios": ratios}
        print(f"{v} ({len(ds)} frames): " + ", ".join(f"{b} {x:.4f}" for b, x in ape.items()) + " | max-mixture / " + ", ".join(f"{k} {r:.2f}" for k, r in ratios.items()))
    rr = [r["ratios"] for r in report["videos"].values()]
    report["median_ratios"] = {k: float(np.median([r[k] for r in rr])) for k in rr[0]}
    print("median ratios:", {k: round(x, 3) for k, x in report["median_ratios"].items()})
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "report.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
