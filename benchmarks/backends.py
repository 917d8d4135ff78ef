"""Back-end benchmark: every back end's metrics on the built-in scene (several seeds) and on the
semi-real videos; max-mixture vs plain Gaussian factor time per frame; per-frame time at 1k vs 10k.

    .venv/bin/python benchmarks/backends.py                 # full: 3,100 frames x 5 seeds, 12 videos, 10k scaling
    .venv/bin/python benchmarks/backends.py --quick         # a few minutes, for a smoke check

Prints its tables and writes benchmarks/out/backends.json. Ratios come from back ends run side by
side in one process on the same hypotheses.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from workbench.backend import default_backends  # noqa: E402
from workbench.core.summary import METRICS  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

SHARED = Path(os.environ.get("WORKBENCH_SHARED", ROOT.parent / "shared")) / "data" / "ycbv"
VIDEOS = ["0048", "0050", "0051", "0052", "0053", "0054", "0055", "0056", "0057", "0058", "0059"]
OUT = ROOT / "benchmarks" / "out"


def machine() -> str:
    cpu = "unknown CPU"
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}; CPU flags: {cpu_flags()}"


def cpu_flags() -> str:
    """The flags that decide the fast paths (bf16 autocast, AMX) on this CPU."""
    try:
        flags = set(open("/proc/cpuinfo").read().split())
    except OSError:
        return "unknown"
    have = [f for f in ("amx_bf16", "amx_int8", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx2") if f in flags]
    return ", ".join(have) or "none of amx / avx512 / avx2"


def run_all(ds, name: str, seed: int, backends=None) -> dict:
    res = run(RunSpec(ds, "simulated", backends=tuple(backends or default_backends()), seed=seed, output=OutputSpec.quiet(OUT / "runs", name)))
    out = {b: m.values() for b, m in res.summary.backends.items()}
    for b, slam in res.backends.items():
        out[b]["median_seconds_per_frame"] = float(np.median(slam.seconds))
    return out


def table(title: str, rows: dict[str, dict]) -> str:
    keys = list(METRICS)
    lines = [f"\n{title}", f"{'back end':<12}" + "".join(f"{k[:22]:>24}" for k in keys)]
    for b, m in rows.items():
        lines.append(f"{b:<12}" + "".join(f"{m[k]:>24.4f}" if m.get(k) is not None else f"{'-':>24}" for k in keys))
    return "\n".join(lines)


def median_rows(per_seed: list[dict]) -> dict:
    out = {}
    for b in per_seed[0]:
        out[b] = {k: (float(np.median([r[b][k] for r in per_seed])) if per_seed[0][b].get(k) is not None else None) for k in per_seed[0][b]}
    return out


def ratios(rows: dict) -> dict:
    mm = rows["max-mixture"]["ape_translation_rmse_m"]
    return {f"max-mixture/{b}": mm / rows[b]["ape_translation_rmse_m"] for b in ("random", "averaging", "oracle", "single") if b in rows}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3100)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--videos", default=",".join(VIDEOS))
    ap.add_argument("--scaling", default="1000,10000", help="per-frame time measured around these frame counts, one run")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.WARNING)
    if args.quick:
        args.frames, args.seeds, args.videos, args.scaling = 600, 2, "0050", "300,1000"
    report: dict = {"machine": machine(), "frames": args.frames, "seeds": args.seeds}
    print(f"machine: {report['machine']}")

    # 1. built-in scene, several seeds
    per_seed = []
    for seed in range(args.seeds):
        t = time.perf_counter()
        ds = SyntheticDataset(SyntheticConfig(frames=args.frames, seed=seed, render=False))
        rows = run_all(ds, f"synthetic-{seed}", seed)
        per_seed.append(rows)
        print(f"synthetic seed {seed}: {time.perf_counter() - t:.0f} s; " + ", ".join(f"{k} {v:.2f}" for k, v in ratios(rows).items()))
    med = median_rows(per_seed)
    report["synthetic_median"] = med
    report["synthetic_ratios_per_seed"] = [ratios(r) for r in per_seed]
    report["synthetic_ratios_median"] = {
        k: float(np.median([r[k] for r in report["synthetic_ratios_per_seed"]])) for k in report["synthetic_ratios_per_seed"][0]
    }
    print(table(f"built-in scene, {args.frames} frames, median over {args.seeds} seeds", med))
    print("APE ratios (median over seeds):", {k: round(v, 3) for k, v in report["synthetic_ratios_median"].items()})
    tr = [r["max-mixture"]["median_seconds_per_frame"] / r["single"]["median_seconds_per_frame"] for r in per_seed]
    report["time_ratio_maxmix_vs_gaussian"] = {"per_seed": tr, "median": float(np.median(tr))}
    print(
        f"back-end time per frame, max-mixture / plain Gaussian (single), same runs: median {np.median(tr):.2f} ({', '.join(f'{x:.2f}' for x in tr)})"
    )

    # 2. semi-real videos: real trajectories and ORB-SLAM3 odometry, objects placed where the camera looks
    if (SHARED / "trajectories").is_dir():
        from workbench.datasets.semireal import SemiRealDataset
        from workbench.datasets.ycbv import YcbvDataset

        report["semireal"] = {}
        for v in [x for x in args.videos.split(",") if x]:
            gtf = SHARED / f"trajectories/ground_truth/{v}.txt"
            if not gtf.is_file():
                print(f"semi-real {v}: no trajectory in ../shared, skipped")
                continue
            t = time.perf_counter()
            ds = SemiRealDataset(gtf, SHARED / f"trajectories/orbslam3_odometry/{v}.txt", SHARED / "models")
            rows = run_all(ds, f"semireal-{v}", 0)
            report["semireal"][v] = {"frames": len(ds), "metrics": rows, "ratios": ratios(rows)}
            print(f"semi-real {v} ({len(ds)} frames, {time.perf_counter() - t:.0f} s): " + ", ".join(f"{k} {x:.2f}" for k, x in ratios(rows).items()))
        if report["semireal"]:
            rr = [r["ratios"] for r in report["semireal"].values()]
            report["semireal_ratios_median"] = {k: float(np.median([r[k] for r in rr])) for k in rr[0]}
            print(table("semi-real videos, median over videos", median_rows([r["metrics"] for r in report["semireal"].values()])))
            print("APE ratios (median over videos):", {k: round(v, 3) for k, v in report["semireal_ratios_median"].items()})
        if "0050" in args.videos and (SHARED / "data/0050").is_dir():
            ds = YcbvDataset(
                SHARED,
                "0050",
                trajectory=SHARED / "trajectories/ground_truth/0050.txt",
                odometry=SHARED / "trajectories/orbslam3_odometry/0050.txt",
                load_images=False,
            )
            rows = run_all(ds, "ycbv-0050", 0)
            report["ycbv_0050_annotated_objects"] = {"metrics": rows, "ratios": ratios(rows)}
            print(table("YCB-Video 0050, objects at their annotated poses, 1,916 frames", rows))
    else:
        print(f"semi-real videos skipped: no {SHARED / 'trajectories'}")

    # 3. per-frame time at 1k vs 10k frames, one run
    a, b = (int(x) for x in args.scaling.split(","))
    t = time.perf_counter()
    ds = SyntheticDataset(SyntheticConfig(frames=b, seed=0, render=False))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture", "single"), output=OutputSpec.quiet(OUT / "runs", "scaling")))
    sc = {}
    w = max(50, a // 10)
    for name, slam in res.backends.items():
        s = np.array(slam.seconds)
        sc[name] = {f"median_s_at_{a}": float(np.median(s[a - w : a])), f"median_s_at_{b}": float(np.median(s[b - w : b]))}
        sc[name]["ratio"] = sc[name][f"median_s_at_{b}"] / sc[name][f"median_s_at_{a}"]
        print(
            f"{name}: per-frame time {1000 * sc[name][f'median_s_at_{a}']:.2f} ms at {a} frames, {1000 * sc[name][f'median_s_at_{b}']:.2f} ms at {b}: ratio {sc[name]['ratio']:.2f}"
        )
    report["scaling"] = sc
    print(f"scaling run: {time.perf_counter() - t:.0f} s")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "backends.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {OUT / 'backends.json'}")


if __name__ == "__main__":
    main()
