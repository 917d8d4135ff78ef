"""Hybrid inference vs max-mixture on the built-in scene (ambiguity simulator, same hypotheses).

    .venv/bin/python benchmarks/hybrid.py [--frames 300] [--seeds 0 1 2 5] [--more 20 21 ...]
        [--window K] [--gate D2] [--before] [--leaves 1 5 20] [--windows 0 3 5 10] [--gates 0 12.6 22.46]

Per seed, one run with max-mixture, hybrid and oracle side by side: translation APE, mean time
per frame, and where the two chose different modes, split into look-alikes (the two chosen
hypotheses within 0.1 object diameters ADD-S of each other: a symmetric object's equivalent
poses) and real disagreements, with which of the two was nearer the truth (ADD). `--before` adds,
per seed, the hybrid as it was before issue 41 (window 0, no re-open gate: every frame's modes
committed for good). `--more` seeds are scored the same way (the APE ratio only). Then, on the
first seed, hybrid with other leaf counts, windows and gates. Writes benchmarks/out/hybrid.json.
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


def one(seed: int, frames: int, leaves: int, backends=("max-mixture", "hybrid", "oracle"), frontend: str = "simulated", **hybrid):
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=frontend != "simulated"))
    return ds, run(
        RunSpec(
            ds,
            frontend,
            backends=backends,
            backend_options={"hybrid": HybridParams(leaves=leaves, **hybrid)},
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


def _ms(res, name: str) -> float:
    return 1000 * float(np.mean(res.backends[name].seconds))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 5])
    ap.add_argument("--more", type=int, nargs="*", default=[], help="more seeds: the APE ratio only")
    ap.add_argument("--window", type=int, default=HybridParams.window)
    ap.add_argument("--gate", type=float, default=HybridParams.reopen_gate)
    ap.add_argument("--before", action="store_true", help="also the hybrid before issue 41 (window 0, no gate), per seed")
    ap.add_argument("--leaves", type=int, nargs="*", default=[], help="pruning sweep on the first seed")
    ap.add_argument("--windows", type=int, nargs="*", default=[], help="window sweep on the first seed")
    ap.add_argument("--gates", type=float, nargs="*", default=[], help="gate sweep on the first seed")
    ap.add_argument("--mhpe-seeds", type=int, nargs="*", default=[], help="also these seeds with the shipped MHPE as front end (held-out seed 17)")
    ap.add_argument("--mhpe-frames", type=int, default=400)
    ap.add_argument(
        "--growth", type=int, default=0, metavar="FRAMES", help="also the hybrid alone over FRAMES frames: ms a frame at 300 and at 3,000"
    )
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    own = {"window": args.window, "reopen_gate": args.gate}
    print(f"machine: {machine()}; {args.frames} frames, ambiguity simulator (default settings), leaves {HybridParams.leaves}, {own}")
    rows = {}
    for s in args.seeds:
        ds, res = one(s, args.frames, HybridParams.leaves, **own)
        b = res.summary.backends
        row = {n: {"ape_m": b[n].ape_translation_rmse_m, "ms_per_frame": _ms(res, n)} for n in b}
        row["modes"] = disagreements(ds, res)
        row["reopened"] = res.backends["hybrid"].reopened
        if args.before:
            _, old = one(s, args.frames, HybridParams.leaves, ("max-mixture", "hybrid"), window=0, reopen_gate=0.0, relinearize_every=10)
            row["hybrid_before"] = {"ape_m": old.summary.backends["hybrid"].ape_translation_rmse_m, "ms_per_frame": _ms(old, "hybrid")}
        rows[s] = row
        d = row["modes"]
        before = f", before {row['hybrid_before']['ape_m'] / row['max-mixture']['ape_m']:.2f}x" if args.before else ""
        print(
            f"seed {s}: APE max-mixture {row['max-mixture']['ape_m']:.4f}, hybrid {row['hybrid']['ape_m']:.4f} "
            f"({row['hybrid']['ape_m'] / row['max-mixture']['ape_m']:.2f}x{before}), oracle {row['oracle']['ape_m']:.4f} m; "
            f"ms/frame max-mixture {row['max-mixture']['ms_per_frame']:.1f}, hybrid {row['hybrid']['ms_per_frame']:.1f} "
            f"({row['hybrid']['ms_per_frame'] / row['max-mixture']['ms_per_frame']:.1f}x); re-opened {row['reopened']}; modes differ on {d['differ']}/{d['observations']}: "
            f"{d['look_alike']} look-alikes, {d['real']} real (hybrid nearer the truth {d['hybrid_nearer']}, max-mixture {d['max_mixture_nearer']})",
            flush=True,
        )
    ratio = [r["hybrid"]["ape_m"] / r["max-mixture"]["ape_m"] for r in rows.values()]
    tratio = [r["hybrid"]["ms_per_frame"] / r["max-mixture"]["ms_per_frame"] for r in rows.values()]
    head = [rows[s]["hybrid"]["ape_m"] / rows[s]["max-mixture"]["ape_m"] for s in args.seeds[:3]]
    print(
        f"hybrid/max-mixture APE per seed {', '.join(f'{x:.2f}' for x in ratio)}; median of the first three {np.median(head):.2f} "
        f"(target <= 1.0; every seed <= 1.05); time ratio median {np.median(tratio):.1f}x (target <= 10x)"
    )
    more = {}
    for s in args.more:
        _, res = one(s, args.frames, HybridParams.leaves, ("max-mixture", "hybrid"), **own)
        b = res.summary.backends
        more[s] = {n: {"ape_m": b[n].ape_translation_rmse_m, "ms_per_frame": _ms(res, n)} for n in b}
        before = ""
        if args.before:
            _, old = one(s, args.frames, HybridParams.leaves, ("hybrid",), window=0, reopen_gate=0.0, relinearize_every=10)
            more[s]["hybrid_before"] = {"ape_m": old.summary.backends["hybrid"].ape_translation_rmse_m}
            before = f", before {more[s]['hybrid_before']['ape_m'] / b['max-mixture'].ape_translation_rmse_m:.2f}"
        print(
            f"seed {s}: hybrid / max-mixture APE {b['hybrid'].ape_translation_rmse_m / b['max-mixture'].ape_translation_rmse_m:.2f}{before}",
            flush=True,
        )
    mhpe = {}
    for s in args.mhpe_seeds:
        ds, res = one(s, args.mhpe_frames, HybridParams.leaves, frontend="mhpe", **own)
        b = res.summary.backends
        mhpe[s] = {n: {"ape_m": b[n].ape_translation_rmse_m, "ms_per_frame": _ms(res, n)} for n in b} | {"modes": disagreements(ds, res)}
        d, a = mhpe[s]["modes"], {n: b[n].ape_translation_rmse_m for n in b}
        print(
            f"MHPE seed {s} ({args.mhpe_frames} frames): APE max-mixture {a['max-mixture']:.4f}, hybrid {a['hybrid']:.4f}, oracle {a['oracle']:.4f} m; "
            f"max-mixture / oracle {a['max-mixture'] / a['oracle']:.2f} (target <= 1.05), hybrid / max-mixture {a['hybrid'] / a['max-mixture']:.2f}; "
            f"modes differ on {d['differ']}/{d['observations']}: {d['look_alike']} look-alikes, {d['real']} real "
            f"(hybrid nearer {d['hybrid_nearer']}, max-mixture {d['max_mixture_nearer']})",
            flush=True,
        )
    growth = {}
    if args.growth:
        _, res = one(args.seeds[0], args.growth, HybridParams.leaves, ("hybrid",), **own)
        sec = np.asarray(res.backends["hybrid"].seconds) * 1000
        at300, at3000 = float(np.median(sec[250:350])), float(np.median(sec[2950:3050]))
        growth = {"ms_at_300": at300, "ms_at_3000": at3000, "ratio": at3000 / at300, "mean_ms": float(sec.mean())}
        print(
            f"hybrid alone, seed {args.seeds[0]}, {args.growth} frames: {at300:.1f} ms a frame at frame 300, {at3000:.1f} at 3,000 "
            f"({at3000 / at300:.2f}x; target <= 1.5x), mean {sec.mean():.1f} ms",
            flush=True,
        )
    sweep = {}
    s0 = args.seeds[0]
    variants = [("leaves", k, {"leaves": k}) for k in args.leaves]
    variants += [("window", k, {"window": k}) for k in args.windows] + [("gate", g, {"reopen_gate": g}) for g in args.gates]
    for what, k, change in variants:
        kw = own | {k2: v for k2, v in change.items() if k2 != "leaves"}
        _, res = one(s0, args.frames, change.get("leaves", HybridParams.leaves), ("max-mixture", "hybrid"), **kw)
        b = res.summary.backends
        sweep[f"{what}={k}"] = {
            "ape_m": b["hybrid"].ape_translation_rmse_m,
            "ms_per_frame": _ms(res, "hybrid"),
            "max_mixture_ms_per_frame": _ms(res, "max-mixture"),
            "ratio": b["hybrid"].ape_translation_rmse_m / b["max-mixture"].ape_translation_rmse_m,
        }
        v = sweep[f"{what}={k}"]
        print(
            f"seed {s0}, {what} {k}: hybrid APE {v['ape_m']:.4f} m ({v['ratio']:.2f}x max-mixture), {v['ms_per_frame']:.1f} ms/frame "
            f"(max-mixture {v['max_mixture_ms_per_frame']:.1f} in the same run)",
            flush=True,
        )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "hybrid.json").write_text(
        json.dumps(
            {
                "machine": machine(),
                "frames": args.frames,
                "hybrid": own,
                "per_seed": rows,
                "more_seeds": more,
                "mhpe": mhpe,
                "growth": growth,
                "sweep": sweep,
                "time_ratio": tratio,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
