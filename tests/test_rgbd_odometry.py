"""RGB-D odometry (workbench.datasets.odometry): drift on the real frames, Open3D's conventions on the
built-in scene, failures counted and bridged, the covariance's layout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from workbench.core.geometry import inv
from workbench.core.metrics import per_frame_camera_errors
from workbench.core.records import Frame, SkippedFrame
from workbench.datasets.odometry import RgbdOdometry, RgbdOdometryParams, with_rgbd_odometry

# Drift bounds on YCB-Video frames 1-20, anchored at the first frame (benchmarks/rgbd_odometry.py,
# default params, 2026-12-15): measured APE translation RMSE 2.8 / 4.7 / 2.2 mm and mean rotation
# error 0.17 / 0.20 / 0.20 deg for 0000 / 0002 / 0050; the bounds are ~2.5x that.
DRIFT_BOUNDS = {"0000": (7e-3, 0.45), "0002": (12e-3, 0.5), "0050": (6e-3, 0.5)}  # metres, degrees

# The built-in scene (objects x5, a far camera): depth to ~20 m, steps at 1,200 frames ~5 cm and
# 0.6 deg, so a wider depth range and depth gap than YCB-Video's defaults.
SCENE_PARAMS = RgbdOdometryParams(depth_max=12.0, depth_diff_max=0.1)


class FrameList:
    def __init__(self, frames: list, intrinsics):
        self.frames, self.intrinsics, self.name = frames, intrinsics, "frames"

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)


@pytest.fixture(scope="module")
def scene():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    return SyntheticDataset(SyntheticConfig(frames=1200))


@pytest.fixture(scope="module")
def scene_frames(scene) -> list[Frame]:
    return [scene.frame(k) for k in range(9)]


def true_motion(a: Frame, b: Frame) -> np.ndarray:
    return inv(a.gt_camera_pose) @ b.gt_camera_pose


@pytest.mark.slow
@pytest.mark.parametrize("video", sorted(DRIFT_BOUNDS))
def test_drift_on_real_frames_within_bounds(ycbv_root, video):
    from workbench.datasets.ycbv import YcbvDataset

    ds = with_rgbd_odometry(YcbvDataset(ycbv_root, video))
    frames = [f for f in ds if isinstance(f, Frame)]
    assert len(frames) == 20 and ds.failed_steps == 0 and ds.steps == 19
    assert ds.name == f"ycbv/{video}" and ds.has_odometry and ds.odometry_source == "rgbd-open3d"
    gt = np.array([f.gt_camera_pose for f in frames])
    est = gt[0] @ np.array([f.odometry_pose for f in frames])
    rot_deg, trans_m = per_frame_camera_errors(est, gt)
    t_bound, r_bound = DRIFT_BOUNDS[video]
    assert np.sqrt(np.mean(trans_m**2)) < t_bound
    assert rot_deg.mean() < r_bound
    assert frames[0].odometry_covariance is None and all(f.odometry_covariance.shape == (6, 6) for f in frames[1:])


def test_relative_motion_is_previous_to_current(scene, scene_frames):
    a, b = scene_frames[0], scene_frames[1]
    rel = RgbdOdometry(scene.intrinsics, SCENE_PARAMS).relative(a, b)
    true = true_motion(a, b)
    assert rel.ok, rel.failure
    assert np.linalg.norm(true[:3, 3]) > 0.04  # a motion the two directions tell apart
    assert np.linalg.norm(rel.T[:3, 3] - true[:3, 3]) < 0.01
    assert np.linalg.norm(inv(rel.T)[:3, 3] - true[:3, 3]) > 0.08
    rot_deg, _ = per_frame_camera_errors(rel.T[None], true[None])
    assert rot_deg[0] < 0.3


def test_chained_odometry_follows_the_scene(scene, scene_frames):
    ds = with_rgbd_odometry(FrameList(scene_frames[:4], scene.intrinsics), SCENE_PARAMS)
    frames = list(ds)
    assert ds.failed_steps == 0
    for f in frames:
        true = true_motion(frames[0], f)
        assert np.linalg.norm(f.odometry_pose[:3, 3] - true[:3, 3]) < 0.02


def test_failures_are_counted_and_bridged(scene, scene_frames):
    f = scene_frames
    no_depth = dataclasses.replace(f[2], depth=np.zeros_like(f[2].depth))
    black = dataclasses.replace(f[4], rgb=np.zeros_like(f[4].rgb))  # depth fine, no intensity
    skipped = SkippedFrame(6, "frame 6", "unreadable")
    stream = [f[0], f[1], no_depth, f[3], black, f[5], skipped, f[6]]
    ds = with_rgbd_odometry(FrameList(stream, scene.intrinsics), SCENE_PARAMS)
    out = list(ds)
    assert out[6] is skipped
    assert [x.index for x in ds.failures] == [2, 4]
    assert "depth" in ds.failures[0].reason and "black" in ds.failures[1].reason
    assert ds.steps == 6 and ds.bridged == 2  # frames 3 and 5 matched to 1 and 3
    wide = SCENE_PARAMS.fallback_covariance()
    for x in (out[2], out[3], out[4], out[5]):  # a failed step, or one from a failed frame
        assert np.array_equal(x.odometry_covariance, wide)
    assert np.all(np.diag(out[7].odometry_covariance) < 1e-3)  # measured again
    for x in (out[1], out[3], out[5], out[7]):  # the chain goes on past the failures
        assert np.linalg.norm(x.odometry_pose[:3, 3] - true_motion(f[0], x)[:3, 3]) < 0.03
    assert ds.odometry_summary()["odometry_failed_steps"] == 2
    list(ds)  # counters restart with each pass
    assert ds.failed_steps == 2


def test_covariance_is_spd_in_gtsam_order_and_frame(scene, scene_frames):
    # A long step (0.4 m, from a guess) so that the previous and current camera frames differ.
    a, b = scene_frames[0], scene_frames[8]
    true = true_motion(a, b)
    params = dataclasses.replace(SCENE_PARAMS, max_translation=1.0)
    rel = RgbdOdometry(scene.intrinsics, params).relative(a, b, init=true)
    assert rel.ok, rel.failure
    cov = rel.covariance
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    info = params.point_sigma**2 * np.linalg.inv(cov)  # Open3D's information
    # Point-to-point: the translation block is (1 + #matches) I, so it must sit in rows 3-5; the
    # rotation block (sums of squared coordinates) is not isotropic.
    n = info[3, 3] - 1.0
    assert n > 0.3 * a.depth.size and n == pytest.approx(rel.correspondences, abs=1)
    assert np.allclose(info[3:, 3:], (n + 1) * np.eye(3), rtol=1e-6, atol=1e-6 * n)
    assert np.ptp(np.diag(info)[:3]) > 0.1 * n
    # The cross block is sum [-p]x over matched points p: their centroid. It is the current
    # camera's (gtsam's Between error frame), not the previous camera's (10 cm apart here; Open3D's
    # depth smoothing, not replicated, moves it ~2 cm in z).
    centroid = np.array([info[2, 4], info[0, 5], info[1, 3]]) / n
    cur, prev = matched_points(a, b, rel.T, scene.intrinsics, params)
    assert np.linalg.norm(centroid - cur.mean(0)) < 0.03
    assert np.linalg.norm(centroid - prev.mean(0)) > 0.08


def matched_points(a: Frame, b: Frame, T_ab: np.ndarray, K, params: RgbdOdometryParams) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's correspondences at the result (without its depth smoothing): each valid pixel of
    `a` moved into `b`, kept where b's depth agrees; the points in b's and in a's camera."""

    def back_project(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ok = (depth >= params.depth_min) & (depth <= params.depth_max)
        v, u = np.nonzero(ok)
        z = depth[v, u].astype(np.float64)
        return np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], 1), ok

    pa, _ = back_project(a.depth)
    pb_all, ok_b = back_project(b.depth)
    index_b = np.full(b.depth.shape, -1)
    index_b[ok_b] = np.arange(len(pb_all))
    q = pa @ inv(T_ab)[:3, :3].T + inv(T_ab)[:3, 3]  # a's points in b's camera
    u = np.floor(K.fx * q[:, 0] / q[:, 2] + K.cx + 0.5).astype(int)
    v = np.floor(K.fy * q[:, 1] / q[:, 2] + K.cy + 0.5).astype(int)
    inside = (q[:, 2] > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    j = np.full(len(q), -1)
    j[inside] = index_b[v[inside], u[inside]]
    keep = j >= 0
    keep[keep] = np.abs(pb_all[j[keep], 2] - q[keep, 2]) <= params.depth_diff_max
    return pb_all[j[keep]], pa[keep]


def test_bad_frames_give_a_failure_not_an_exception(scene, scene_frames):
    a, b = scene_frames[0], scene_frames[1]
    odo = RgbdOdometry(scene.intrinsics, SCENE_PARAMS)
    for bad in (
        dataclasses.replace(b, depth=np.zeros_like(b.depth)),
        dataclasses.replace(b, rgb=None),
        dataclasses.replace(b, depth=np.full_like(b.depth, np.nan)),
        # Half the pixels valid, but Open3D's 3x3 smoothing spreads the holes: it "succeeds" with no information.
        dataclasses.replace(b, depth=np.where(np.indices(b.depth.shape).sum(0) % 2 == 0, 0.0, b.depth).astype(np.float32)),
    ):
        rel = odo.relative(a, bad)
        assert not rel.ok and rel.T is None and rel.covariance is None and rel.failure


def test_a_video_without_odometry_runs_the_back_ends_on_rgbd_odometry(ycbv_root, tmp_path):
    import json
    import subprocess
    import sys

    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "workbench.process",
            str(ycbv_root),
            "--video",
            "0050",
            "--frames",
            "8",
            "--frontend",
            "simulated",
            "--backend",
            "max-mixture",
            "--backend",
            "odometry",
            "--no-record",
            "--no-plots",
            "--out",
            str(tmp_path),
            "--name",
            "r",
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    assert "RGB-D odometry" in p.stdout
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["odometry_source"] == "rgbd-open3d" and s["odometry"]["odometry_steps"] == 7 and s["odometry"]["odometry_failed_steps"] == 0
    assert s["backends"]["odometry"]["ape_translation_rmse_m"] < 0.01  # measured drift over 20 frames: 2.2 mm


def test_the_back_end_weighs_odometry_by_its_covariance():
    from workbench.backend.strategies import make_backend
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.simulated import SimulatedFrontend

    ds = SyntheticDataset(SyntheticConfig(frames=40, seed=2, render=False))
    fe = SimulatedFrontend(ds.models)
    out = {}
    for name, sigma in (("tight", 1e-6), ("loose", 1.0)):
        slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas())
        for f in ds:
            f.odometry_covariance = np.eye(6) * sigma**2  # the built-in odometry drifts: trusting it tightly keeps its drift
            slam.step(f, fe(f), ds.camera_poses[0])
        slam.finish()
        odo = np.stack([np.linalg.inv(ds.odometry_poses[0]) @ T for T in ds.odometry_poses[:40]])
        out[name] = np.abs(np.linalg.inv(ds.camera_poses[0]) @ slam.cameras()[-1] - odo[-1]).max()
    assert out["tight"] < 1e-4 and out["loose"] > 0.1, out  # tight: the estimate is the odometry itself (measured 4e-6 vs 0.46)
