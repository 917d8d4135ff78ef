"""ICP refinement on the real YCB-Video frames: best-hypothesis ADD before and after.

    .venv/bin/python benchmarks/icp.py

All 60 real frames of ../shared/data/ycbv (videos 0000, 0002, 0050), simulated hypotheses (N = 5),
each refined against the real depth inside the object's label mask. Prints mean ADD and ADD /
ADD-S AUC (PoseCNN protocol, 10 cm) of the best hypothesis, before and after.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.core.metrics import add_error, adds_error, auc  # noqa: E402
from workbench.core.records import Frame  # noqa: E402
from workbench.datasets.ycbv import YcbvDataset  # noqa: E402
from workbench.frontends.simulated import SimulatedFrontend  # noqa: E402
from workbench.run.refine import refine_hypotheses  # noqa: E402

SHARED = Path(os.environ.get("WORKBENCH_SHARED", ROOT.parent / "shared")) / "data" / "ycbv"


def main() -> None:
    if not (SHARED / "data").is_dir():
        sys.exit(f"no real YCB-Video frames at {SHARED}")
    print(f"machine: {machine()}")
    add_b, add_a, adds_b, adds_a, secs = [], [], [], [], []
    for video in sorted(p.name for p in (SHARED / "data").iterdir()):
        ds = YcbvDataset(SHARED, video)
        fe = SimulatedFrontend(ds.models)
        for f in ds:
            if not isinstance(f, Frame):
                continue
            for h in fe(f):
                gt, pts = f.gt_object_poses[h.object], ds.models[h.object].points
                t0 = time.perf_counter()
                r, _ = refine_hypotheses(f, h, ds.models[h.object], ds.intrinsics, ds.classes.index(h.object) + 1)
                secs.append((time.perf_counter() - t0) / h.n)
                add_b.append(min(add_error(T, gt, pts) for T in h.poses))
                add_a.append(min(add_error(T, gt, pts) for T in r.poses))
                adds_b.append(min(adds_error(T, gt, pts) for T in h.poses))
                adds_a.append(min(adds_error(T, gt, pts) for T in r.poses))
    n = len(add_b)
    print(f"{n} objects in 60 real frames, best of 5 simulated hypotheses")
    print(f"mean ADD   {1000 * np.mean(add_b):.1f} mm -> {1000 * np.mean(add_a):.1f} mm with ICP")
    print(f"ADD AUC    {auc(add_b):.1f} -> {auc(add_a):.1f}")
    print(f"ADD-S AUC  {auc(adds_b):.1f} -> {auc(adds_a):.1f}")
    print(
        f"improved for {np.mean(np.array(add_a) < np.array(add_b)) * 100:.0f} % of objects; ICP {1000 * np.median(secs):.1f} ms per hypothesis (median)"
    )


if __name__ == "__main__":
    main()
