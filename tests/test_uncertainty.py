"""What a hypothesis knows of its own uncertainty (workbench.core.uncertainty): its error vector, the
depth check, the weight fit, the calibration figures, and back ends that trust a covariance as
far as it says."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.slam_runs import run_backends
from workbench.core.geometry import exp_so3, log_so3, make_pose, rotation_about
from workbench.core.records import PoseHypotheses, Symmetry
from workbench.core.uncertainty import (
    combine_weights,
    coverage,
    depth_consistency,
    error_vector,
    fit_weight_combination,
    pose_covariance,
    reliability,
)


def test_log_so3_inverts_exp_up_to_pi():
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = rng.normal(size=3)
        w *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(w)
        assert np.allclose(log_so3(exp_so3(w)), w, atol=1e-7)
    near_pi = log_so3(rotation_about(np.array([0.0, 0.0, 1.0]), np.pi))
    assert np.isclose(np.linalg.norm(near_pi), np.pi) and np.allclose(np.abs(near_pi), [0, 0, np.pi])


def test_error_vector_is_the_right_perturbation_and_nearest_symmetric_equivalent():
    rng = np.random.default_rng(1)
    T = make_pose(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    w, dt = np.array([0.05, -0.02, 0.03]), np.array([0.01, 0.0, -0.02])
    gt = make_pose(T[:3, :3] @ exp_so3(w), T[:3, 3] + dt)
    assert np.allclose(error_vector(T, gt), np.concatenate([w, dt]), atol=1e-9)
    # a can turned about its axis is no error at all; a box flipped is none where its metric is ADD-S
    can = Symmetry(axis=(0.0, 0.0, 1.0), adds=True)
    turned = make_pose(T[:3, :3] @ exp_so3(np.array([0, 0, 2.0])), T[:3, 3])
    assert np.allclose(error_vector(T, turned, can)[:3], 0, atol=1e-9)
    flip = make_pose(T[:3, :3] @ rotation_about(np.array([1.0, 0, 0]), np.pi), T[:3, 3])
    box = Symmetry(discrete=(tuple(map(tuple, rotation_about(np.array([1.0, 0, 0]), np.pi))),), adds=True)
    assert np.allclose(error_vector(T, flip, box)[:3], 0, atol=1e-9)
    assert np.linalg.norm(error_vector(T, flip, Symmetry())[:3]) == pytest.approx(np.pi)


def test_pose_covariance_is_gtsams_local_coordinates():
    """Sampling the stated frames (rotation in the object frame, translation in the camera frame)
    and mapping through gtsam's Pose3 local coordinates gives the covariance pose_covariance says."""
    import gtsam

    rng = np.random.default_rng(2)
    T = make_pose(exp_so3(rng.normal(size=3)), np.array([0.1, -0.2, 1.0]))
    sig = np.array([0.02, 0.05, 0.01, 0.004, 0.002, 0.01])
    xs = []
    for _ in range(4000):
        e = rng.normal(size=6) * sig
        S = make_pose(T[:3, :3] @ exp_so3(e[:3]), T[:3, 3] + e[3:])
        xs.append(gtsam.Pose3(T).localCoordinates(gtsam.Pose3(S)))
    emp = np.cov(np.array(xs).T)
    want = pose_covariance(T, sig)
    assert np.allclose(emp, want, atol=0.12 * sig.max() ** 2, rtol=0.15)


@pytest.fixture(scope="module")
def rendered():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    ds = SyntheticDataset(SyntheticConfig(frames=3, seed=4))
    f = next(iter(ds))
    return ds, f


def test_the_true_pose_agrees_with_the_depth_and_a_shifted_one_is_seen_through(rendered):
    ds, f = rendered
    K = (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy)
    checked = 0
    for name, T in f.gt_object_poses.items():
        if f.detection(name) is None or name not in ("mug", "box", "clamp"):
            continue
        m = ds.models[name]
        nearer = T.copy()
        nearer[:3, 3] -= T[:3, 3] / np.linalg.norm(T[:3, 3]) * m.diameter  # a diameter towards the camera: in front of the real surface
        further = T.copy()
        further[:3, 3] += T[:3, 3] / np.linalg.norm(T[:3, 3]) * m.diameter  # behind it: hidden
        flipped = T @ make_pose(rotation_about(np.array([0.0, 1.0, 0.0]), np.pi / 2))
        s = depth_consistency(m.points, np.stack([T, nearer, further, flipped]), f.depth, K, m.diameter)
        assert np.allclose(s.sum(axis=1), 1.0)
        assert s[0, 0] > s[1:, 0].max() + 0.1 and s[0, 2] < 0.1, (
            name,
            s,
        )  # the truth agrees best (the rest of it hidden by nearer objects), violates nothing
        assert s[3, 2] > s[0, 2], (name, s)  # turned by 90 deg: parts of it stand where the camera sees through
        assert s[1, 2] > 0.5, (name, s)  # the nearer one: the camera sees the real surface through it
        assert s[2, 1] > 0.5 and s[2, 2] < 0.2, (name, s)  # the further one is hidden, not a violation
        checked += 1
    assert checked >= 1


def test_weight_fit_learns_what_tells_the_best_apart():
    """Where the network's weights say nothing and the depth agreement tells the best, the fit
    puts its weight on the depth; its log loss beats the network's and calibration holds."""
    rng = np.random.default_rng(5)
    S, N = 3000, 5
    best = rng.integers(N, size=S)
    net = rng.dirichlet(np.ones(N) * 5, size=S)
    depth = np.zeros((S, N, 3))
    depth[..., 0] = rng.uniform(0.2, 0.6, (S, N))
    depth[np.arange(S), best, 0] += rng.uniform(0.0, 0.5, S)  # the best one agrees more, often
    depth[..., 2] = 1 - depth[..., 0]
    coef = fit_weight_combination(net[:2000], depth[:2000], best[:2000])
    assert coef["agree"] > 1.0 and abs(coef["network"]) < 0.5
    w = combine_weights(net[2000:], depth[2000:], coef)
    fit, raw = reliability(w, best[2000:]), reliability(net[2000:], best[2000:])
    assert fit["log_loss"] < raw["log_loss"] - 0.1 and fit["top_is_best"] > raw["top_is_best"] + 0.1
    assert fit["ece"] < 0.05
    assert reliability(np.full((S, N), 1 / N), best)["log_loss"] == pytest.approx(np.log(N))


def test_coverage_of_honest_and_overconfident_sigmas():
    rng = np.random.default_rng(6)
    sig = rng.uniform(0.01, 0.1, (20000, 6))
    e = rng.normal(size=sig.shape) * sig
    honest = coverage(e, sig)
    assert honest["within_1sigma"] == pytest.approx(0.683, abs=0.01) and honest["inside_chi2_95"] == pytest.approx(0.95, abs=0.01)
    tight = coverage(e, sig / 3)
    assert tight["within_1sigma"] < 0.3 and tight["inside_chi2_95"] < 0.1
    masked = np.zeros_like(sig, dtype=bool)
    masked[:, 2] = True  # an axis nothing can fix: left out, 5 degrees of freedom
    e[:, 2] = 100.0
    assert coverage(e, sig, masked)["inside_chi2_95"] == pytest.approx(0.95, abs=0.01)


def _bias_one_object(cov_scale: float | None):
    """Every hypothesis of the box shifted 0.5 m sideways in the camera, with its covariance scaled
    (None: the fixed one)."""

    def mutate(frame, hyps):
        out = []
        for h in hyps:
            if h.object == "box":
                poses = h.poses.copy()
                poses[:, 0, 3] += 0.5
                covs = None
                if cov_scale is not None:
                    covs = np.stack([np.diag([0.2**2] * 3 + [(0.03 * 1.0) ** 2] * 3) * cov_scale for _ in poses])
                h = PoseHypotheses(h.object, poses, h.weights, covs)
            out.append(h)
        return out

    return mutate


def test_a_loose_covariance_moves_the_trajectory_less_than_a_tight_one():
    """The same wrong observations of one object, trusted by their covariance: with a loose one the
    max-mixture trajectory stays nearer the truth than with a tight one (measured, not assumed)."""
    ape = {}
    for label, scale in (("tight", 0.05), ("loose", 400.0)):
        _, _, metrics = run_backends(60, 2, ["max-mixture"], mutate=_bias_one_object(scale))
        ape[label] = metrics["max-mixture"]["ape_translation_rmse_m"]
    _, _, clean = run_backends(60, 2, ["max-mixture"])
    assert ape["loose"] < 0.7 * ape["tight"], ape
    assert ape["loose"] < 3 * clean["max-mixture"]["ape_translation_rmse_m"] + 0.05, (ape, clean)


def test_a_hypotheses_file_brings_its_own_covariances_or_gets_the_fixed_one(tmp_path):
    import polars as pl

    from workbench.frontends.file import read_hypotheses

    good = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003]).ravel().tolist()
    rows = [
        {
            "frame": 0,
            "object": "box",
            "hypothesis": j,
            "qw": 1.0,
            "qx": 0.0,
            "qy": 0.0,
            "qz": 0.0,
            "tx": 0.0,
            "ty": 0.0,
            "tz": 2.0,
            "covariance": good,
        }
        for j in range(2)
    ]
    rows += [
        {**rows[0], "object": "can", "hypothesis": 0},
        {**rows[0], "object": "can", "hypothesis": 1, "covariance": [1.0] * 36},
    ]  # not positive-definite
    path = tmp_path / "h.parquet"
    pl.DataFrame(rows).write_parquet(path)
    by_frame, counts = read_hypotheses(path)
    got = {h.object: h for h in by_frame[0]}
    assert np.allclose(got["box"].covariances, np.array(good).reshape(6, 6)) and got["can"].covariances is None
    assert counts["fixed_covariance"] == 1


def test_the_recording_draws_each_hypothesis_uncertainty_as_the_table_says(tmp_path):
    """The shipped built-in model's covariances: in hypotheses.parquet, and in the recording as each
    hypothesis's 1-sigma ellipsoid whose axes are the covariance's translation block's."""
    import polars as pl
    from rerun.chunk import RrdReader

    from workbench.core import entities as E
    from workbench.core.layout import COVARIANCE_COLUMN
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.mhpe.options import MhpeOptions
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    ds = SyntheticDataset(SyntheticConfig(frames=4, seed=1))
    res = run(
        RunSpec(
            ds, "mhpe", MhpeOptions(engine="eager-fp32"), backends=("max-mixture",), output=OutputSpec(tmp_path, "u", progress=False, plots=False)
        )
    )
    hyp = pl.read_parquet(res.folder / "hypotheses.parquet").filter(pl.col("frame") == 3)
    assert hyp[COVARIANCE_COLUMN].null_count() == 0 and hyp.height >= 10
    store = RrdReader(str(res.folder / "recording.rrd")).stream().collect()
    checked = 0
    for row in hyp.iter_rows(named=True):
        ent = E.uncertainty(f"{E.hypotheses('max-mixture')}/{row['object']}/{row['hypothesis']}")
        t = pl.from_arrow(store.reader(index="frame", contents=E.query(ent)).to_arrow_table()).filter(pl.col("frame") == 3)
        col = next(c for c in t.columns if c.endswith("Ellipsoids3D:half_sizes"))
        half = np.sort(np.asarray(t[col][0][0], dtype=np.float64))
        cov = np.asarray(row[COVARIANCE_COLUMN]).reshape(6, 6)
        assert np.allclose(half, np.sqrt(np.linalg.eigvalsh(cov[3:, 3:])), rtol=1e-4), (row["object"], half)
        checked += 1
    assert checked == hyp.height


def test_view_change_keeps_an_objects_observations_from_new_views_only():
    """--view-change DEG: an object's observation reaches the back end only where the camera's
    view of it turned or moved by DEG since its last one; every object keeps its first view, and a
    still camera adds nothing new."""
    from workbench.backend.params import BackendParams, NoiseParams
    from workbench.backend.strategies import make_backend
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig

    ds = SyntheticDataset(SyntheticConfig(frames=60, seed=2, render=False))
    fe = SimulatedFrontend(ds.models, SimulatorConfig())
    frames = list(ds)
    hyps = [fe(f) for f in frames]
    counts, apes = {}, {}
    for deg in (0.0, 25.0):  # 60 frames of the built-in loop: the camera turns ~12 deg a frame
        b = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), BackendParams(noise=NoiseParams(view_change_deg=deg)))
        for f, h in zip(frames, hyps):
            b.step(f, h, f.gt_camera_pose if f.index == 0 else None)
        b.finish()
        obs = list(b.observations())
        counts[deg] = {o: sum(r.object == o for r in obs) for o in ds.models}
        err = b.cameras()[:, :3, 3] - np.stack([f.gt_camera_pose[:3, 3] for f in frames])
        apes[deg] = float(np.sqrt((err**2).sum(axis=1).mean()))
        if deg:
            assert b.repeated_views == sum(counts[0.0].values()) - sum(counts[deg].values())
    seen = [o for o, n in counts[0.0].items() if n]
    assert all(1 <= counts[25.0][o] < counts[0.0][o] for o in seen), counts
    assert apes[25.0] < 3 * apes[0.0] + 0.05, apes
    # a camera that does not move: after the first view, nothing new
    still = [dataclasses.replace(frames[0], index=k, timestamp=float(k)) for k in range(5)]
    b = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), BackendParams(noise=NoiseParams(view_change_deg=1.0)))
    for f in still:
        b.step(f, hyps[0], f.gt_camera_pose if f.index == 0 else None)
    assert sum(1 for _ in b.observations()) == len(hyps[0])
