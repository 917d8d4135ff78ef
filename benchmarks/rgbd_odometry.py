"""RGB-D odometry (open3d, workbench.datasets.odometry) against ORB-SLAM3's on the real YCB-Video frames.

    .venv/bin/python benchmarks/rgbd_odometry.py [--runs 3]

Frames 000001-000020 of videos 0000, 0002 and 0050 (../shared/data/ycbv). Each odometry is anchored
at the first frame's ground-truth pose (est_k = T_wc_gt[0] @ odo_k; no other alignment), then APE
(translation RMSE, rotation mean) and RPE (1 frame, translation and rotation RMSE) against the
ground truth with evo, and the drift at the last frame. The covariance's calibration: the mean
squared Mahalanobis distance of the frame-to-frame errors (expected 6) and its per-axis share.
Time: registration seconds per frame, mean over the video, median over `--runs` runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.core.geometry import inv  # noqa: E402
from workbench.core.metrics import per_frame_camera_errors, trajectory_metrics  # noqa: E402
from workbench.core.records import Frame  # noqa: E402
from workbench.datasets.odometry import RgbdOdometryParams, with_rgbd_odometry  # noqa: E402
from workbench.datasets.tum import read_tum  # noqa: E402
from workbench.datasets.ycbv import YcbvDataset  # noqa: E402

SHARED = Path(os.environ.get("WORKBENCH_SHARED", ROOT.parent / "shared")) / "data" / "ycbv"
VIDEOS = ("0000", "0002", "0050")
DEFAULT = RgbdOdometryParams()
VARIANTS = {
    "rgbd hybrid": DEFAULT,
    "rgbd hybrid, no guess": replace(DEFAULT, initial_guess="identity"),
    "rgbd color": replace(DEFAULT, jacobian="color"),
}


class FrameList:
    """Frames read once, replayed to each odometry run (the reader's .mat helper is slow)."""

    def __init__(self, ds: YcbvDataset, frames: list[Frame]):
        self.name, self.intrinsics, self.frames = ds.name, ds.intrinsics, frames

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)


def rpe_rotation_rmse_deg(stamps: np.ndarray, est: np.ndarray, gt: np.ndarray) -> float:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    rpe = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
    rpe.process_data((PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps), PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)))
    return float(rpe.get_statistic(metrics.StatisticsType.rmse))


def drift(odo: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    est = gt[0] @ odo  # anchored at the first frame; odo[0] is the identity
    stamps = np.arange(len(gt)) / 10.0
    m = trajectory_metrics(stamps, est, gt)
    r, t = per_frame_camera_errors(est, gt)
    return {
        "ape_t_mm": 1000 * m["ape_translation_rmse_m"],
        "ape_r_deg": m["ape_rotation_mean_deg"],
        "rpe_t_mm": 1000 * m["rpe_translation_rmse_m"],
        "rpe_r_deg": rpe_rotation_rmse_deg(stamps, est, gt),
        "end_t_mm": 1000 * float(t[-1]),
        "end_r_deg": float(r[-1]),
    }


def whitened_errors(frames: list[Frame]) -> np.ndarray:
    """Each step's error Logmap(measured^-1 * true) (gtsam's BetweenFactor error), whitened by its covariance."""
    import gtsam

    out = []
    for a, b in zip(frames[:-1], frames[1:]):
        true = inv(a.gt_camera_pose) @ b.gt_camera_pose
        e = gtsam.Pose3.Logmap(gtsam.Pose3(inv(inv(a.odometry_pose) @ b.odometry_pose) @ true))
        out.append(np.linalg.solve(np.linalg.cholesky(b.odometry_covariance), e))
    return np.array(out)


COLS = ["ape_t_mm", "ape_r_deg", "rpe_t_mm", "rpe_r_deg", "end_t_mm", "end_r_deg", "s_per_frame", "failed"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per variant for the timing (median)")
    args = ap.parse_args()
    if not (SHARED / "data").is_dir():
        sys.exit(f"no real YCB-Video frames at {SHARED}")
    print(f"machine: {machine()}, {date.today()}")
    rows: dict[tuple[str, str], dict[str, float]] = {}
    white: dict[str, list[np.ndarray]] = {v: [] for v in VARIANTS}
    for video in VIDEOS:
        ds = YcbvDataset(SHARED, video)
        frames = [f for f in ds if isinstance(f, Frame)]
        assert len(frames) == 20, f"{video}: {len(frames)} readable frames, expected 20"
        gt = np.array([f.gt_camera_pose for f in frames])
        _, orb = read_tum(SHARED / f"trajectories/orbslam3_odometry/{video}.txt")
        rows[("orbslam3", video)] = drift(orb[: len(frames)], gt) | {"s_per_frame": float("nan"), "failed": 0}
        for name, params in VARIANTS.items():
            secs = []
            for run in range(args.runs):
                wrapped = with_rgbd_odometry(FrameList(ds, frames), params)
                got = list(wrapped)
                secs.append(float(np.mean(wrapped.seconds)))
                if run == 0:  # accuracy of the first run (later runs differ by OpenMP rounding only)
                    odo = np.array([f.odometry_pose for f in got])
                    failed = wrapped.failed_steps
                    white[name].append(whitened_errors(got))
            rows[(name, video)] = drift(odo, gt) | {"s_per_frame": float(np.median(secs)), "failed": failed}
    print(f"\n{'odometry':<24}{'video':>6}" + "".join(f"{c:>12}" for c in COLS))
    for (name, video), m in rows.items():
        print(f"{name:<24}{video:>6}" + "".join(f"{m[c]:>12.3f}" if c != "failed" else f"{m[c]:>12d}" for c in COLS))
    print(
        "\ncovariance calibration (point_sigma %.3g): mean squared Mahalanobis distance per step (expected 6),"
        " per-axis variance of the whitened error (rx ry rz tx ty tz; expected 1 each)" % DEFAULT.point_sigma
    )
    for name, ws in white.items():
        w = np.concatenate(ws)
        d2 = float((w**2).sum(1).mean())
        print(
            f"{name:<24} d2 {d2:6.2f}   per axis {np.round((w**2).mean(0), 2).tolist()}   point_sigma for d2 = 6: {VARIANTS[name].point_sigma * np.sqrt(d2 / 6):.3f}"
        )


if __name__ == "__main__":
    main()
