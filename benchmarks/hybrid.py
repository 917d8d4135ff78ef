"""Hybrid inference vs max-mixture on the built-in scene (ambiguity simulator, same hypotheses).

    .venv/bin/python benchmarks/hybrid.py [--frames 300] [--seeds 0 1 2] [--leaves 1 5 20]

Per seed, one run with max-mixture, hybrid and oracle side by side: translation APE, mean time
per frame, and where the two chose different modes, split into look-alikes (the two chosen
hypotheses within 0.1 object diameters ADD-S of each other: a symmetric object's equivalent
poses) and real disagreements, with which of the two was nearer the truth (ADD). Then, on the
first seed, hybrid with other leaf counts (pruning). Writes benchmarks/out/hybrid.json.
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
from workbench.backend.params import HybridParams  # noqa: E402
from workbench.core.metrics import add_error, adds_error  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

OUT = ROOT / "benchmarks" / "out"


def one(seed: int, frames: int, leaves: int, backends=("max-mixture", "hybrid", "oracle")):
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    return ds, run(
        RunSpec(
            ds,
            "simulated",
            backends=backends,
            backend_options={"hybrid": HybridParams(leaves=leaves)},
            seed=seed,
            output=OutputSpec.quiet(OUT / "runs", f"hybrid-s{seed}", tables=False),
        )
    )


def disagreements(ds, res) -> dict:
    mm, hy = res.backends["max-mixture"], res.backends["hybrid"]
    by_key = {(r.frame, r.object): (r, a) for r, a in zip(mm.records, mm.final_active())}
    gt = {f.index: f.gt_object_poses for f in ds}
    out = {"observations": 0, "differ": 0, "look_alike": 0, "real": 0, "hybrid_nearer": 0, "max_mixture_nearer": 0}
    for r, a_h in zip(hy.records, hy.final_active()):
        if (r.frame, r.object) not in by_key:
            continue
        _, a_m = by_key[r.frame, r.object]
        out["observations"] += 1
        if a_h == a_m or a_h is None or a_m is None:
            continue
        out["differ"] += 1
        n = r.mixture.n_hypotheses
        if a_h >= n or a_m >= n:  # one of them took the null component
            out["real"] += 1
            continue
        model = ds.models[r.object]
        P = [z.matrix() for z in r.mixture.measurements]  # the hypotheses (and the null component)
        if adds_error(P[a_h], P[a_m], model.points) < 0.1 * model.diameter:
            out["look_alike"] += 1
            continue
        out["real"] += 1
        T = gt[r.frame][r.object]
        e_h, e_m = add_error(P[a_h], T, model.points), add_error(P[a_m], T, model.points)
        out["hybrid_nearer" if e_h < e_m else "max_mixture_nearer"] += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--leaves", type=int, nargs="+", default=[1, 5, 20], help="pruning sweep on the first seed")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    print(f"machine: {machine()}; {args.frames} frames, ambiguity simulator (default settings), leaves {HybridParams.leaves}")
    rows = {}
    for s in args.seeds:
        ds, res = one(s, args.frames, HybridParams.leaves)
        b = res.summary.backends
        row = {n: {"ape_m": b[n].ape_translation_rmse_m, "ms_per_frame": 1000 * float(np.mean(res.backends[n].seconds))} for n in b}
        row["modes"] = disagreements(ds, res)
        rows[s] = row
        d = row["modes"]
        print(
            f"seed {s}: APE max-mixture {row['max-mixture']['ape_m']:.4f}, hybrid {row['hybrid']['ape_m']:.4f}, oracle {row['oracle']['ape_m']:.4f} m; "
            f"ms/frame max-mixture {row['max-mixture']['ms_per_frame']:.1f}, hybrid {row['hybrid']['ms_per_frame']:.1f} "
            f"({row['hybrid']['ms_per_frame'] / row['max-mixture']['ms_per_frame']:.1f}x); modes differ on {d['differ']}/{d['observations']}: "
            f"{d['look_alike']} look-alikes, {d['real']} real (hybrid nearer the truth {d['hybrid_nearer']}, max-mixture {d['max_mixture_nearer']})",
            flush=True,
        )
    ratio = [r["hybrid"]["ape_m"] / r["max-mixture"]["ape_m"] for r in rows.values()]
    tratio = [r["hybrid"]["ms_per_frame"] / r["max-mixture"]["ms_per_frame"] for r in rows.values()]
    med_h = float(np.median([r["hybrid"]["ape_m"] for r in rows.values()]))
    med_m = float(np.median([r["max-mixture"]["ape_m"] for r in rows.values()]))
    print(
        f"median APE hybrid {med_h:.4f} vs max-mixture {med_m:.4f} m (target: hybrid <= max-mixture); "
        f"hybrid/max-mixture APE per seed {', '.join(f'{x:.2f}' for x in ratio)}; time ratio median {np.median(tratio):.1f}x (target <= 10x)"
    )
    sweep = {}
    s0 = args.seeds[0]
    for k in args.leaves:
        _, res = one(s0, args.frames, k, ("max-mixture", "hybrid"))
        b = res.summary.backends
        sweep[k] = {
            "ape_m": b["hybrid"].ape_translation_rmse_m,
            "ms_per_frame": 1000 * float(np.mean(res.backends["hybrid"].seconds)),
            "max_mixture_ms_per_frame": 1000 * float(np.mean(res.backends["max-mixture"].seconds)),
        }
        print(
            f"seed {s0}, leaves {k}: hybrid APE {sweep[k]['ape_m']:.4f} m, {sweep[k]['ms_per_frame']:.1f} ms/frame "
            f"(max-mixture {sweep[k]['max_mixture_ms_per_frame']:.1f} in the same run)",
            flush=True,
        )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "hybrid.json").write_text(
        json.dumps(
            {
                "machine": machine(),
                "frames": args.frames,
                "per_seed": rows,
                "leaves_sweep": sweep,
                "median_ape": {"hybrid": med_h, "max-mixture": med_m},
                "time_ratio": tratio,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
