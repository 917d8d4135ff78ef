"""Per-hypothesis ADD-S: `adds_error` (one call per hypothesis, with and without a cached KD-tree)
against `hypothesis_errors` (all N hypotheses of an object in one query), with scipy's cKDTree and
with pykdtree (`metrics.nearest_tree`, what the tables use), on the YCB-Video mug's 2,620 points,
N = 5, random poses; values compared. Median of 7 rounds, every variant in turn.

    .venv/bin/python benchmarks/adds_speed.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402


def main() -> int:
    from workbench.core.geometry import make_pose
    from workbench.core.metrics import adds_error, hypothesis_errors, nearest_tree
    from workbench.core.objects import builtin_model, load_model_folder

    mug = ROOT.parent / "shared/data/ycbv/models/025_mug"
    pts = load_model_folder(mug, load_mesh=False).points if mug.is_dir() else builtin_model("mug").points
    rng = np.random.default_rng(0)
    tree = cKDTree(pts)
    fast = nearest_tree(pts)
    print(machine(), f"| {len(pts)} model points")
    for case, spread in (("hypotheses near the truth (5 deg, 1 cm)", 0.09), ("random rotations (the worst case)", None)):
        sets = []
        for _ in range(40):
            G = make_pose(Rotation.random(random_state=int(rng.integers(1e9))).as_matrix(), [0, 0, 0.8])
            R = [
                Rotation.random(random_state=int(rng.integers(1e9))).as_matrix()
                if spread is None
                else G[:3, :3] @ Rotation.from_rotvec(rng.normal(0, spread, 3)).as_matrix()
                for _ in range(5)
            ]
            sets.append((np.stack([make_pose(r, G[:3, 3] + rng.normal(0, 0.01, 3)) for r in R]), G))
        runs = {
            "adds_error, tree per call": lambda P, G: [adds_error(T, G, pts, cKDTree(pts)) for T in P],
            "adds_error, cached cKDTree": lambda P, G: [adds_error(T, G, pts, tree) for T in P],
            "hypothesis_errors, cKDTree": lambda P, G: hypothesis_errors(P, G, pts, tree)[1],
            "hypothesis_errors, pykdtree": lambda P, G: hypothesis_errors(P, G, pts, fast)[1],
        }
        times = {k: [] for k in runs}
        for _ in range(7):
            for k, f in runs.items():
                t0 = time.perf_counter()
                for P, G in sets:
                    f(P, G)
                times[k].append((time.perf_counter() - t0) / (len(sets) * 5))
        diff = max(np.abs(np.asarray(runs["adds_error, tree per call"](P, G)) - hypothesis_errors(P, G, pts, fast)[1]).max() for P, G in sets)
        print(case)
        base = np.median(times["adds_error, tree per call"])
        for k, v in times.items():
            print(f"  {k:<32} {1e3 * np.median(v):7.3f} ms per hypothesis  ({base / np.median(v):5.1f}x)")
        print(f"  max difference from adds_error: {diff:.1e} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
