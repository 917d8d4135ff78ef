"""Bounded back-end cost: the fixed-lag smoother marginalises old cameras but keeps the landmarks, so
an object seen again long after its first view still gets its factor (issue: whole datasets)."""

import numpy as np
import pytest

from workbench.backend.slam import FixedLagSolver, SlamParams, X
from workbench.backend.strategies import make_backend
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend
from workbench.metrics import trajectory_metrics

FRAMES = 240
LAG = 1.0  # seconds: 10 frames of the built-in scene (10 fps)


def _run(smoother: str):
    ds = SyntheticDataset(SyntheticConfig(frames=FRAMES, seed=4, render=False))
    fe = SimulatedFrontend(ds.models)
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), SlamParams(smoother=smoother, lag=LAG))
    for f in ds:
        slam.step(f, fe(f), ds.camera_poses[0])
    slam.finish()
    ape = trajectory_metrics(np.arange(FRAMES) / ds.cfg.fps, slam.cameras(), ds.camera_poses[:FRAMES])["ape_translation_rmse_m"]
    return ds, slam, ape


@pytest.fixture(scope="module")
def runs():
    return _run("fixed-lag"), _run("isam2")


def test_landmarks_stay_usable_after_their_first_view_leaves_the_window(runs):
    (ds, slam, ape), _ = runs
    assert isinstance(slam.solver, FixedLagSolver) and not slam.faults, slam.faults
    fps = ds.cfg.fps
    late = 0
    for obj in slam.landmark_keys:
        frames = [r.frame for r in slam.records if r.object == obj]
        late += sum(f > frames[0] + 3 * LAG * fps for f in frames)  # observed again well after the first view was marginalised
    assert late > 100
    # old cameras left the window, the landmarks did not; the window stays about lag x rate
    window = slam.solver.smoother.calculateEstimate()
    assert X(0) not in set(window.keys()) and all(k in set(window.keys()) for k in slam.landmark_keys.values())
    assert window.size() <= LAG * fps + len(slam.landmark_keys) + 3
    assert len(slam.cameras()) == FRAMES  # marginalised cameras keep their last estimate
    gt = ds.gt_landmarks
    err = [np.linalg.norm(T[:3, 3] - gt[n][:3, 3]) for n, T in slam.landmarks().items()]
    assert max(err) < 0.1, err  # measured 0.006-0.019 m


def test_fixed_lag_accuracy_near_full_smoothing(runs):
    (_, _, ape_fl), (_, _, ape_full) = runs
    assert ape_fl < 1.5 * ape_full + 0.01, (ape_fl, ape_full)
