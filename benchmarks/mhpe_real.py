"""MHPE on the real YCB-Video frames of ../shared: best-of-N ADD / ADD-S AUC (PoseCNN protocol),
how well the learned weights are calibrated, and the front end's speed on a real frame.

    .venv/bin/python benchmarks/mhpe_real.py [--weights W] [--videos 0000 0002 0050] [--icp]

Each video runs through `python -m workbench.process ROOT --video V --weights W` (boxes from
`-box.txt`, real depth; max-mixture on the video's ORB-SLAM3 odometry, no recording); the runs'
tables are pooled and scored by `workbench.analysis.evaluate` at PoseCNN's 0.1 m. ADD is scored for every
class, ADD-S for every class, and ADD(-S) with ADD-S for the classes the PoseCNN protocol treats
as symmetric (workbench.core.objects.POSECNN_SYMMETRIC: 024_bowl, 036_wood_block, 051_large_clamp,
052_extra_large_clamp, 061_foam_brick). Outputs go to benchmarks/out/mhpe_real/ (not in git).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "ycbv"
OUT = ROOT / "benchmarks" / "out" / "mhpe_real"


def run_video(video: str, weights: Path | None, icp: bool, out: Path, extra: tuple[str, ...] = ()) -> Path:
    name = f"{video}{'-icp' if icp else ''}"
    cmd = [
        sys.executable,
        "-m",
        "workbench.process",
        str(DATA),
        "--video",
        video,
        "--odometry",
        str(DATA / "trajectories/orbslam3_odometry" / f"{video}.txt"),
        "--backend",
        "max-mixture",
        "--no-record",
        "--no-plots",
        "--out",
        str(out),
        "--name",
        name,
    ]
    if weights is not None:
        cmd += ["--weights", str(weights)]
    if icp:
        cmd.append("--icp")
    cmd += list(extra)
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return out / name


def pooled(folders: list[Path], dest: Path) -> Path:
    """One run folder holding every video's hypotheses and annotations (frames renumbered apart)."""
    dest.mkdir(parents=True, exist_ok=True)
    hyp, ann = [], []
    for k, f in enumerate(folders):
        off = pl.lit(10_000 * k, dtype=pl.Int64)
        hyp.append(pl.read_parquet(f / "hypotheses.parquet").with_columns((pl.col("frame").cast(pl.Int64) + off).alias("frame")))
        ann.append(pl.read_parquet(f / "annotations.parquet").with_columns((pl.col("frame").cast(pl.Int64) + off).alias("frame")))
    pl.concat(hyp, how="diagonal_relaxed").write_parquet(dest / "hypotheses.parquet")
    pl.concat(ann, how="diagonal_relaxed").write_parquet(dest / "annotations.parquet")
    first = json.loads((folders[0] / "summary.json").read_text())  # the weights file's fitted combinations: the same for every video
    (dest / "summary.json").write_text(json.dumps({"frontend_model": first.get("frontend_model", {})}))
    return dest


def frontend_speed(weights: Path | None, video: str = "0050", frame: int = 0, repeats: int = 15) -> dict:
    """Median time of the front end on one real 640x480 frame with all its boxes, per engine
    (eager fp32, eager bf16 where the CPU has it, ONNX Runtime), at 2 and at 1 torch threads."""
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.frontends.mhpe.frontend import SHIPPED_YCBV_WEIGHTS, MHPEFrontend, cpu_has_bf16

    ds = YcbvDataset(DATA, video)
    f = next(x for x in ds if x.index == frame)
    out = {"objects": len(f.detections), "frame": f.source}
    import torch

    threads = torch.get_num_threads()
    for n in sorted({threads, 1}, reverse=True):
        torch.set_num_threads(n)
        for mode in ("eager-fp32", "eager-bf16", "onnxruntime"):
            if mode == "eager-bf16" and not cpu_has_bf16():
                continue
            fe = MHPEFrontend(weights or SHIPPED_YCBV_WEIGHTS, ds.intrinsics, engine=mode)
            fe(f)  # warm-up (and the export, once)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fe(f)
                times.append(time.perf_counter() - t0)
            out[f"{mode}_threads{n}_ms"] = round(1000 * float(np.median(times)), 1)
            out[f"{mode}_threads{n}_fps"] = round(1.0 / float(np.median(times)), 1)
    torch.set_num_threads(threads)
    return out


def main() -> int:
    from workbench.analysis.evaluate import calibration, evaluate
    from workbench.analysis.scores import print_by_score
    from workbench.datasets.user_objects import load_model_set
    from workbench.evaluate import print_calibration

    _, models = load_model_set(DATA)

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", type=Path, help="default: the shipped YCB-Video model")
    ap.add_argument("--videos", nargs="+", default=["0000", "0002", "0050"])
    ap.add_argument("--icp", action="store_true", help="also score the hypotheses refined by ICP on the real depth")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--no-speed", action="store_true", help="skip the front end's timing")
    a = ap.parse_args()
    print(machine())
    report = {"machine": machine(), "weights": str(a.weights or "shipped"), "videos": a.videos}
    for icp in (False, True) if a.icp else (False,):
        runs = [run_video(v, a.weights, icp, a.out) for v in a.videos]
        key = "icp" if icp else "network"
        r = evaluate(pooled(runs, a.out / f"pooled-{key}"), threshold=0.1)
        report[key] = {
            "add_auc": r["add_auc"],
            "adds_auc": r["adds_auc"],
            "add_s_auc": r["add_s_auc"],
            "objects": r["objects"],
            "first_branch_add_auc": r["first_branch"]["add_auc"]["All"],
            "branch_wins": r["branch_wins"],
            "symmetric_classes_for_add_s": r["symmetric_classes_for_add_s"],
            "per_video": {v: evaluate(f, threshold=0.1)["add_auc"]["All"] for v, f in zip(a.videos, runs)},
        }
        per_video = {v: evaluate(f, threshold=0.1)["calibration"].get("by_score", {}) for v, f in zip(a.videos, runs)}
        report[key]["by_score_per_video"] = per_video
        pool = a.out / f"pooled-{key}"
        r["calibration"] = calibration(pl.read_parquet(pool / "hypotheses.parquet"), pl.read_parquet(pool / "annotations.parquet"), 0.1, models)
        report[key]["calibration"] = r["calibration"]
        print(f"\n{key}: {r['objects']} objects on {len(a.videos)} videos, best of {r['n_hypotheses']} (threshold 0.1 m)")
        print(f"{'class':<24}{'ADD':>8}{'ADD-S':>8}{'ADD(-S)':>9}")
        for c in r["add_auc"]:
            print(f"{c:<24}{r['add_auc'][c]:>8.1f}{r['adds_auc'][c]:>8.1f}{r['add_s_auc'][c]:>9.1f}")
        r["calibration"]["by_score"] = evaluate(pool, threshold=0.1)["calibration"].get("by_score", {})
        report[key]["calibration"] = r["calibration"]
        print_calibration(r["calibration"])
        for v, table in per_video.items():
            print(f"video {v}:")
            print_by_score(table)
        print("reliability of the weights (bin: hypotheses, mean weight, how often the best):")
        for row in r["calibration"]["weights"]["table"]:
            print(f"  {row['bin']}: {row['count']:>5}  {row['mean_weight']:.3f}  {100 * row['best_rate']:.1f} %")
        cal_t = r["calibration"]["top_weight_auc"]
        print(f"{'class':<24}{'top ADD':>9}{'best ADD':>9}{'top ADD(-S)':>12}{'best ADD(-S)':>13}")
        for c in cal_t["add"]:
            print(f"{c:<24}{cal_t['add'][c]:>9.1f}{cal_t['best_of_n_add'][c]:>9.1f}{cal_t['add_s'][c]:>12.1f}{cal_t['best_of_n_add_s'][c]:>13.1f}")
    if not a.no_speed:
        report["speed"] = frontend_speed(a.weights)
        print("front end on a real frame:", report["speed"])
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {a.out / 'report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
