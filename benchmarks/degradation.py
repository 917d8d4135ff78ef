"""How each back end degrades as the front end gets worse (the ambiguity simulator on the built-in scene).

    .venv/bin/python benchmarks/degradation.py                       # report: seeds 0 1 2, 300 frames
    .venv/bin/python benchmarks/degradation.py --tune --seeds 10 11  # grid over the null component

Two sweeps of the inclusion rate (P(a near-truth hypothesis is among the N)) from 1.0 to 0.1: one
with the simulator's default wrong hypotheses (30 % spurious, the rest symmetric look-alikes), one
"harsh" with every wrong hypothesis spurious and spurious ones 4x further off (2 object diameters,
90 deg; an untrained network's output looks like this). Per condition and seed, two runs on the same hypotheses
(the simulator is seeded): every back end without the null component, and max-mixture / hybrid
with it ("+null"). Prints translation APE per back end (median over seeds), the ratio of
max-mixture+null to odometry alone, and writes benchmarks/out/degradation.json and
benchmarks/degradation.png.

--tune evaluates a grid of null weights and widths (sigma scale) on the given seeds, max-mixture
only, and prints the worst ratio to odometry over the inclusion rates for each setting.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.backend.maxmix import NullHypothesis  # noqa: E402
from workbench.backend.params import MaxMixtureParams  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.simulated import SimulatorConfig  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
INCLUSION = (1.0, 0.9, 0.7, 0.5, 0.3, 0.1)
PROFILES = {
    "default": {},
    "harsh": {"spurious_fraction": 1.0, "spurious_translation_rel": 2.0, "spurious_rotation_deg": 90.0},
}
TUNE_RATES = (0.9, 0.5, 0.1)
PLAIN = ("max-mixture", "hybrid", "averaging", "random", "oracle", "odometry")
WITH_NULL = ("max-mixture", "hybrid")


def ape(seed: int, frames: int, sim: SimulatorConfig, backends, null: NullHypothesis | None) -> dict[str, float]:
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    own = {b: MaxMixtureParams(null_hypothesis=True) for b in backends if b == "max-mixture"} if null is not None else {}
    res = run(
        RunSpec(
            ds,
            "simulated",
            sim,
            backends=tuple(backends),
            backend_options=own,
            seed=seed,
            output=OutputSpec.quiet(OUT / "runs", f"degradation-s{seed}", tables=False),
        )
    )
    out = {b: m.ape_translation_rmse_m for b, m in res.summary.backends.items()}
    out |= {f"{b} s/frame": m.seconds_per_frame for b, m in res.summary.backends.items()}
    return out


def condition(seed: int, frames: int, sim: SimulatorConfig, null: NullHypothesis, hybrid: bool) -> dict[str, float]:
    plain = [b for b in PLAIN if hybrid or b != "hybrid"]
    row = ape(seed, frames, sim, plain, None)
    for b, v in ape(seed, frames, sim, [b for b in WITH_NULL if hybrid or b != "hybrid"], null).items():
        row[b.replace(" s/frame", "+null s/frame") if "s/frame" in b else f"{b}+null"] = v
    return row


def median_over_seeds(rows: list[dict]) -> dict[str, float]:
    return {k: float(np.median([r[k] for r in rows])) for k in rows[0]}


def sim_config(profile: str, rate: float, seed: int) -> SimulatorConfig:
    return SimulatorConfig(inclusion_rate=rate, seed=seed, **PROFILES[profile])


def tune(args) -> None:
    weights = (0.005, 0.02, 0.1)
    scales = (30.0, 100.0, 300.0)
    print(
        f"machine: {machine()}; tuning the null component on seeds {args.seeds}, {args.frames} frames, max-mixture only, "
        f"inclusion rates {TUNE_RATES} x profiles {list(PROFILES)}"
    )
    conds = [(p, r, s) for p in PROFILES for r in TUNE_RATES for s in args.seeds]
    base = {c: ape(c[2], args.frames, sim_config(*c), ("odometry", "averaging"), None) for c in conds}
    results = []
    for w in weights:
        for sc in scales:
            worst, at_default = 0.0, []
            for c in conds:
                mm = ape(c[2], args.frames, sim_config(*c), ("max-mixture",), NullHypothesis(w, sc))["max-mixture"]
                worst = max(worst, mm / base[c]["odometry"])
                if c[0] == "default" and c[1] == 0.9:
                    at_default.append(mm / base[c]["averaging"])
            results.append({"weight": w, "sigma_scale": sc, "worst_vs_odometry": worst, "vs_averaging_at_0.9": float(np.median(at_default))})
            print(
                f"  weight {w:<6} sigma_scale {sc:<6} worst max-mixture+null / odometry {worst:.3f}; / averaging at 0.9: {np.median(at_default):.3f}",
                flush=True,
            )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "degradation_tuning.json").write_text(
        json.dumps({"machine": machine(), "seeds": args.seeds, "frames": args.frames, "grid": results}, indent=2)
    )


def plot(path: Path, sweeps: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from workbench.analysis.plots import color

    fig, axes = plt.subplots(1, len(sweeps), figsize=(6 * len(sweeps), 4.5), sharey=True, squeeze=False)
    axes = axes[0]
    for ax, (key, sweep) in zip(axes, sweeps.items()):
        label = f"inclusion rate ({key} wrong hypotheses)"
        xs = [float(x) for x in sweep]
        for b in sweep[next(iter(sweep))]:
            if "s/frame" in b:
                continue
            ys = [sweep[x][b] for x in sweep]
            ax.plot(xs, ys, marker="o", label=b, color=color(b.replace("+null", "")), linestyle="--" if "+null" in b else "-")
        ax.set_xlabel(label)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.invert_xaxis()
    axes[0].set_ylabel("camera translation APE (m, median over seeds)")
    axes[1].legend(fontsize=8)
    fig.suptitle("Degradation under a worse front end (built-in scene, ambiguity simulator)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(args) -> None:
    null = NullHypothesis()
    print(f"machine: {machine()}; seeds {args.seeds}, {args.frames} frames; null component weight {null.weight}, sigma scale {null.sigma_scale}")
    sweeps: dict[str, dict] = {p: {} for p in args.profiles}
    per_seed: dict[str, dict] = {p: {} for p in args.profiles}
    conditions = [(p, r) for p in args.profiles for r in args.inclusion]
    t0 = time.perf_counter()
    for k, (key, x) in enumerate(conditions):
        rows = [condition(s, args.frames, sim_config(key, x, s), null, not args.no_hybrid) for s in args.seeds]
        sweeps[key][str(x)] = median_over_seeds(rows)
        per_seed[key][str(x)] = rows
        m = sweeps[key][str(x)]
        worst = max(r["max-mixture+null"] / r["odometry"] for r in rows)
        el = time.perf_counter() - t0
        print(
            f"{key}, inclusion {x}: "
            + ", ".join(f"{b} {v:.3f}" for b, v in m.items() if "s/frame" not in b)
            + f"; max-mixture+null / odometry worst seed {worst:.2f}  [{k + 1}/{len(conditions)}, {el:.0f} s, ~{el / (k + 1) * (len(conditions) - k - 1):.0f} s left]",
            flush=True,
        )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "degradation.json").write_text(
        json.dumps(
            {
                "machine": machine(),
                "seeds": args.seeds,
                "frames": args.frames,
                "null": {"weight": null.weight, "sigma_scale": null.sigma_scale},
                "median": sweeps,
                "per_seed": per_seed,
            },
            indent=2,
        )
    )
    plot(ROOT / "benchmarks" / "degradation.png", sweeps)
    names = [b for b in next(iter(next(iter(sweeps.values())).values())) if "s/frame" not in b]
    print("\n| condition | " + " | ".join(names) + " | mm+null / odometry (worst seed) |")
    print("|---" * (len(names) + 2) + "|")
    for key, sweep in sweeps.items():
        for x, m in sweep.items():
            worst = max(r["max-mixture+null"] / r["odometry"] for r in per_seed[key][x])
            print(f"| {key}, {x} | " + " | ".join(f"{m[b]:.3f}" for b in names) + f" | {worst:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--inclusion", type=float, nargs="+", default=list(INCLUSION))
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    ap.add_argument("--no-hybrid", action="store_true", help="leave out the hybrid back end (the slowest)")
    ap.add_argument("--tune", action="store_true")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    logging.getLogger("workbench").setLevel(logging.ERROR)
    tune(args) if args.tune else report(args)


if __name__ == "__main__":
    main()
