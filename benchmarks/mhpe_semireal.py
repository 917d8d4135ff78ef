"""SLAM on a network's hypotheses along real camera paths: the semi-real run of the command line
(`process YCBV_ROOT --video V --trajectory T --odometry O --render-objects`: a video's real camera
trajectory and its real ORB-SLAM3 odometry, five YCB-Video objects rendered where the camera looks,
the shipped YCB-Video MHPE as the front end), every back end side by side on the same hypotheses;
then again with the odometry's increments degraded (noise of `--degrade` x its own per-frame error
against the ground truth added, as a cheaper robot would have, and --odometry-sigmas set to match).

    .venv/bin/python benchmarks/mhpe_semireal.py [--videos 0050 0052 0053] [--frames 400] [--weights W] [--observation-noise fixed]

Prints each run's translation APE per back end and the ratios of max-mixture to the odometry alone,
averaging and oracle (issue 31's targets: real odometry <= 1.0 x the odometry; degraded <= 0.5 x the
odometry, <= 0.6 x averaging, <= 1.2 x oracle). Runs go to benchmarks/out/mhpe_semireal/.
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


def increment_error(gt: np.ndarray, odo: np.ndarray) -> tuple[float, float]:
    """The odometry's per-frame error against the truth: RMS per axis, rotation (rad) and translation (m)."""
    from workbench.core.geometry import inv, log_so3

    E = [inv(inv(gt[i]) @ gt[i + 1]) @ (inv(odo[i]) @ odo[i + 1]) for i in range(min(len(gt), len(odo)) - 1)]
    r = np.array([log_so3(e[:3, :3]) for e in E])
    t = np.array([e[:3, 3] for e in E])
    return float(np.sqrt((r**2).mean())), float(np.sqrt((t**2).mean()))


def degraded(odo: np.ndarray, sigmas: tuple[float, float], seed: int) -> np.ndarray:
    """The odometry with Gaussian noise of `sigmas` (rad, m per axis) added to every increment."""
    from workbench.core.geometry import exp_so3, inv, make_pose

    rng = np.random.default_rng(seed)
    out = [odo[0]]
    for i in range(len(odo) - 1):
        step = inv(odo[i]) @ odo[i + 1]
        noise = make_pose(exp_so3(rng.normal(0, sigmas[0], 3)), rng.normal(0, sigmas[1], 3))
        out.append(out[-1] @ step @ noise)
    return np.stack(out)


def run_one(
    video: str, odometry: Path, frames: int, weights: Path | None, noise: str, sigmas: tuple[float, float] | None, name: str, view_change: float
) -> dict:
    from workbench.run.cli import build_parser, spec_from_args
    from workbench.run.pipeline import run

    argv = [
        str(DATA),
        "--video",
        video,
        "--trajectory",
        str(DATA / "trajectories/ground_truth" / f"{video}.txt"),
        "--odometry",
        str(odometry),
        "--render-objects",
        "--frames",
        str(frames),
        "--observation-noise",
        noise,
        "--view-change",
        str(view_change),
        "--no-record",
        "--no-plots",
        "--out",
        str(OUT),
        "--name",
        name,
    ]
    for b in ("max-mixture", "averaging", "random", "single", "oracle", "odometry"):
        argv += ["--backend", b]
    if weights is not None:
        argv += ["--weights", str(weights)]
    if sigmas is not None:
        argv += ["--odometry-sigmas", f"{sigmas[0]},{sigmas[1]}"]
    spec = spec_from_args(build_parser().parse_args(argv))
    res = run(spec)
    ape = {b: getattr(m, KEY) for b, m in res.summary.backends.items()}
    mm = ape["max-mixture"]
    return {"ape_m": ape, "ratios": {k: mm / ape[k] for k in ("odometry", "averaging", "random", "oracle") if k in ape}}


def main() -> int:
    from workbench.datasets.tum import read_tum, write_tum

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", nargs="+", default=["0050", "0052", "0053"])
    ap.add_argument("--frames", type=int, default=400, help="first N frames of each video (default 400)")
    ap.add_argument("--weights", type=Path, help="default: the shipped YCB-Video model")
    ap.add_argument("--observation-noise", default="learned", choices=("learned", "fixed"))
    ap.add_argument("--degrade", type=float, default=5.0, help="degraded odometry: noise of this x its own per-frame error (default 5)")
    ap.add_argument("--real-only", action="store_true", help="skip the degraded-odometry runs")
    ap.add_argument("--view-change", type=float, default=5.0, help="process --view-change DEG (default 5)")
    a = ap.parse_args()
    print(machine())
    report = {
        "machine": machine(),
        "weights": str(a.weights or "shipped"),
        "observation_noise": a.observation_noise,
        "frames": a.frames,
        "view_change_deg": a.view_change,
        "runs": {},
    }
    OUT.mkdir(parents=True, exist_ok=True)
    tr = DATA / "trajectories"
    for v in a.videos:
        stamps, gt = read_tum(tr / "ground_truth" / f"{v}.txt")
        _, odo = read_tum(tr / "orbslam3_odometry" / f"{v}.txt")
        own = increment_error(gt[: a.frames], odo[: a.frames])
        variants = [("real", tr / "orbslam3_odometry" / f"{v}.txt", None)]
        if not a.real_only:
            add = (a.degrade * own[0], a.degrade * own[1])
            path = OUT / f"{v}-odometry-x{a.degrade:g}.txt"
            write_tum(path, stamps[: len(odo)], degraded(odo, add, seed=int(v)))
            variants.append((f"degraded x{a.degrade:g}", path, (float(np.hypot(own[0], add[0])), float(np.hypot(own[1], add[1])))))
        for label, path, sig in variants:
            name = f"{v}-{label.split()[0]}-{a.observation_noise}-vc{a.view_change:g}"
            r = run_one(v, path, a.frames, a.weights, a.observation_noise, sig, name, a.view_change)
            r.update(own_error=own, odometry_sigmas=sig)
            report["runs"][f"{v} {label}"] = r
            print(
                f"{v} {label} ({a.frames} frames, odometry's own error {own[0] * 1e3:.2f} mrad / {own[1] * 1e3:.2f} mm): "
                + ", ".join(f"{b} {x:.4f}" for b, x in r["ape_m"].items())
                + " | max-mixture / "
                + ", ".join(f"{k} {x:.2f}" for k, x in r["ratios"].items()),
                flush=True,
            )
    (OUT / f"report-{a.observation_noise}.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {OUT / f'report-{a.observation_noise}.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
