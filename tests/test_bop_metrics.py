"""BOP 2019 MSSD / MSPD and their average recall (workbench.core.bop_metrics), and their place in evaluate."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from workbench.analysis.tables import pose_row
from workbench.core.bop_metrics import average_recall, mspd, mspd_recall, mssd, mssd_recall, symmetry_transformations
from workbench.core.geometry import make_pose, rotation_about
from workbench.core.records import POSE_COLUMNS, Symmetry

Z = (0.0, 0.0, 1.0)
FLIP_Z = ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # 180 deg about z
K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
I3 = np.eye(3)


def Rz(angle: float) -> np.ndarray:
    return rotation_about(np.array(Z), angle)


def reference_errors(R_est, t_est, R_gt, t_gt, K, points, syms) -> tuple[float, float]:
    """The toolkit's loops, written out: per symmetry, the largest point / pixel distance; the smallest of those."""

    def proj(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    est = points @ R_est.T + t_est
    e3, e2 = [], []
    for S in syms:
        gt = points @ (R_gt @ S[:3, :3]).T + (R_gt @ S[:3, 3] + t_gt)
        e3.append(max(np.linalg.norm(a - b) for a, b in zip(est, gt)))
        e2.append(max(np.linalg.norm(a - b) for a, b in zip(proj(est), proj(gt))))
    return min(e3), min(e2)


# --- the errors ----------------------------------------------------------------------------


def test_asymmetric_object_max_point_and_pixel_distance():
    pts = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.0]])
    syms = symmetry_transformations(Symmetry(), diameter=0.3)
    assert len(syms) == 1 and np.array_equal(syms[0], np.eye(4))
    t_gt = np.array([0.0, 0.0, 1.0])
    R_est, t_est = Rz(np.pi / 2), np.array([0.01, 0.0, 2.0])  # Rz(90) (x, y, z) = (-y, x, z)
    # estimate: (0.01, 0.1, 2), (-0.19, 0, 2), (0.01, 0, 2); truth: (0.1, 0, 1), (0, 0.2, 1), (0, 0, 1)
    # distances^2: 0.0081 + 0.01 + 1 = 1.0181, 0.0361 + 0.04 + 1 = 1.0761, 0.0001 + 1: the largest is the 2nd
    assert mssd(R_est, t_est, I3, t_gt, pts, syms) == pytest.approx(np.sqrt(1.0761), abs=1e-12)
    # pixels (f 100, c 50): estimate (50.5, 55), (40.5, 50), (50.5, 50); truth (60, 50), (50, 70), (50, 50)
    # distances^2: 9.5^2 + 5^2 = 115.25, 9.5^2 + 20^2 = 490.25, 0.25
    assert mspd(R_est, t_est, I3, t_gt, K, pts, syms) == pytest.approx(np.sqrt(490.25), abs=1e-9)
    # the translation as a column vector, as the toolkit passes it
    assert mssd(R_est, t_est.reshape(3, 1), I3, t_gt.reshape(3, 1), pts, syms) == pytest.approx(np.sqrt(1.0761), abs=1e-12)


def test_discrete_flip():
    pts = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.05, 0.03], [0.0, -0.05, 0.03]])
    sym = Symmetry(discrete=(FLIP_Z,))
    syms = symmetry_transformations(sym, diameter=0.2)
    assert len(syms) == 2 and np.array_equal(syms[0], np.eye(4))  # identity + the flip
    t = np.array([0.0, 0.0, 1.0])
    # the flipped pose is the same object: no error
    assert mssd(Rz(np.pi), t, I3, t, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert mspd(Rz(np.pi), t, I3, t, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    # turned 150 deg: 30 deg from the flip; a point at radius r from the axis moves 2 r sin(15 deg),
    # the farthest (r = 0.1, depth 1) by 0.2 sin(15 deg) m = 20 sin(15 deg) px at f = 100;
    # the nearer ones (r = 0.05, depth 1.03) by 10 sin(15 deg) / 1.03 px
    assert mssd(Rz(np.radians(150)), t, I3, t, pts, syms) == pytest.approx(0.2 * np.sin(np.radians(15)), abs=1e-12)
    assert mspd(Rz(np.radians(150)), t, I3, t, K, pts, syms) == pytest.approx(20 * np.sin(np.radians(15)), abs=1e-9)
    # without the symmetry the same pose is 150 deg off: 0.2 sin(75 deg)
    assert mssd(Rz(np.radians(150)), t, I3, t, pts, [np.eye(4)]) == pytest.approx(0.2 * np.sin(np.radians(75)), abs=1e-12)


def test_discrete_symmetry_with_an_offset():
    # x -> flip(x) + (0, 0, 0.1): a part whose frame is not at its centre of symmetry
    pts = np.array([[0.1, 0.0, 0.05], [-0.1, 0.0, 0.05], [0.0, 0.0, 0.0]])
    sym = Symmetry(discrete=(FLIP_Z,), discrete_offsets=((0.0, 0.0, 0.1),))
    syms = symmetry_transformations(sym, diameter=0.2)
    assert np.allclose(syms[1][:3, 3], [0, 0, 0.1])
    R_gt, t_gt = Rz(0.4), np.array([0.1, -0.2, 1.5])
    # the estimate that is the truth composed with the symmetry: R_gt S_R, R_gt S_t + t_gt
    R_est, t_est = R_gt @ np.array(FLIP_Z), R_gt @ np.array([0.0, 0.0, 0.1]) + t_gt
    assert mssd(R_est, t_est, R_gt, t_gt, pts, syms) == pytest.approx(0.0, abs=1e-12)
    # with the rotation alone every point is 0.1 m off along the axis
    assert mssd(R_est, R_gt @ np.zeros(3) + t_gt, R_gt, t_gt, pts, syms) == pytest.approx(0.1, abs=1e-12)


def test_continuous_axis_discretisation_and_the_feature_rule():
    pts = np.array([[0.05, 0.0, 0.0], [0.0, 0.03, 0.1], [0.0, 0.0, 0.2]])  # farthest from the axis: r = 0.05
    axis = Symmetry(axis=Z)
    syms = symmetry_transformations(axis, diameter=0.25)
    # the toolkit's count: ceil(pi / max_sym_disc_step) = ceil(314.16) = 315 steps of 2 pi / 315
    assert len(syms) == 315 and np.array_equal(syms[0], np.eye(4))
    assert len(symmetry_transformations(axis, diameter=0.25, max_sym_disc_step=0.05)) == 63  # ceil(62.83)
    t = np.array([0.0, 0.0, 1.0])
    # a turn of 45 steps (2 pi / 7) is one of the discretised symmetries: no error
    assert mssd(Rz(2 * np.pi / 7), t, I3, t, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert mspd(Rz(2 * np.pi / 7), t, I3, t, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    # half a step (pi / 315) between two of them: the farthest point is 2 r sin(pi / 630) off
    assert mssd(Rz(np.pi / 315), t, I3, t, pts, syms) == pytest.approx(0.1 * np.sin(np.pi / 630), abs=1e-12)
    # with a discrete flip about x as well: 2 x 315, every discrete one composed with every step
    both = symmetry_transformations(Symmetry(axis=Z, discrete=(((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),)), diameter=0.25)
    assert len(both) == 630 and np.allclose(both[315][:3, :3], np.diag([1.0, -1.0, -1.0]))
    # the feature (the mug's handle) breaks the axis: only the identity is left, and the same
    # 2 pi / 7 turn costs the farthest point 2 r sin(pi / 7)
    mug = Symmetry(axis=Z, feature=(1.0, 0.0, 0.0))
    assert len(symmetry_transformations(mug, diameter=0.25)) == 1
    assert mssd(Rz(2 * np.pi / 7), t, I3, t, pts, symmetry_transformations(mug, 0.25)) == pytest.approx(0.1 * np.sin(np.pi / 7), abs=1e-12)
    # discrete symmetries of an object with a feature still count
    assert len(symmetry_transformations(Symmetry(axis=Z, feature=(1.0, 0.0, 0.0), discrete=(FLIP_Z,)), 0.25)) == 2


def test_bad_diameter_is_refused():
    with pytest.raises(ValueError, match="diameter"):
        symmetry_transformations(Symmetry(axis=Z), diameter=0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_brute_force_on_random_poses(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.1, 0.1, (400, 3))  # enough points for the pruned search to matter
    sym = Symmetry(axis=Z, discrete=(((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),))
    syms = symmetry_transformations(sym, 0.35, max_sym_disc_step=0.05)
    R_gt = rotation_about(rng.normal(size=3), rng.uniform(0, np.pi))
    t_gt = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.05, 3)
    for _ in range(3):
        R_est = rotation_about(rng.normal(size=3), rng.uniform(0, 0.5)) @ R_gt
        t_est = t_gt + rng.normal(0, 0.02, 3)
        e3, e2 = reference_errors(R_est, t_est, R_gt, t_gt, K, pts, syms)
        assert mssd(R_est, t_est, R_gt, t_gt, pts, syms) == pytest.approx(e3, abs=1e-12)
        assert mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) == pytest.approx(e2, abs=1e-9)


# --- recall --------------------------------------------------------------------------------


def test_average_recall_hand_made():
    # thresholds 1 and 2: at 1 only 0.5 passes (1/3), at 2 also 1.5 (2/3); the miss never: mean 0.5
    assert average_recall([0.5, 1.5, np.inf], [1.0, 2.0]) == pytest.approx(0.5)
    assert average_recall([1.0], [1.0]) == 0.0  # strictly below the threshold
    assert np.isnan(average_recall([], [1.0]))


def test_mssd_and_mspd_recall_at_the_bop_2019_thresholds():
    # diameter 1: thresholds 0.05 .. 0.50; 0.07 passes 0.10 .. 0.50 (9 of 10), 0.26 passes
    # 0.30 .. 0.50 (5), a miss (NaN) and 0.6 none: 14 of 40
    assert mssd_recall([0.07, 0.26, np.nan, 0.6], 1.0) == pytest.approx(14 / 40)
    # per-pair diameters: the second object (0.5) has thresholds 0.025 .. 0.25, 0.26 passes none: 9 of 20
    assert mssd_recall([0.07, 0.26], [1.0, 0.5]) == pytest.approx(9 / 20)
    # 1280 px wide: r = 2, thresholds 10 .. 100; 12 passes 20 .. 100 (9), 95 passes 100 (1): 10 of 20
    assert mspd_recall([12.0, 95.0], 1280) == pytest.approx(10 / 20)
    # 640 px: thresholds 5 .. 50; 12 passes 15 .. 50 (8), 95 none: 8 of 20
    assert mspd_recall([12.0, 95.0], 640) == pytest.approx(8 / 20)
    assert mspd_recall([12.0, 95.0], [640, 1280]) == pytest.approx((8 + 1) / 20)


# --- evaluate ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    return SyntheticDataset(SyntheticConfig(frames=2, seed=0, render=False))


def _write_run(folder, scene, seed: int = 0) -> None:
    """A run folder of the built-in scene (2 frames) with hand-made hypotheses:
    frame 0: box #0 the truth flipped about its x (a symmetry: 0 error), #1 3 m to the side (fails everywhere);
             mug #0 turned 180 deg about its axis (the handle: fails), #1 the truth;
             can #0 turned 90 deg about its axis (~0 error), #1 3 m to the side;
    frame 1: box annotated but missed."""
    from workbench.core.metrics import add_error

    f0 = scene.frame(0)
    side = make_pose(t=[3.0, 0.0, 0.0])  # in the camera: 3 m along x, ~100+ px at these depths
    gt = f0.gt_object_poses
    hyps = {  # turns are about the object's own axes (the mug's and the can's axis is z)
        "box": [gt["box"] @ make_pose(rotation_about(np.array([1.0, 0.0, 0.0]), np.pi)), side @ gt["box"]],
        "mug": [gt["mug"] @ make_pose(Rz(np.pi)), gt["mug"]],
        "can": [gt["can"] @ make_pose(Rz(np.pi / 2)), side @ gt["can"]],
    }
    rows = []
    for obj, Ts in hyps.items():
        for j, T in enumerate(Ts):
            add = add_error(T, gt[obj], scene.models[obj].points)
            rows.append(
                {
                    "frame": 0,
                    "object": obj,
                    "hypothesis": j,
                    **dict(zip(POSE_COLUMNS, pose_row(T))),
                    "add_m": add,
                    "adds_m": add,
                }
            )
    pl.DataFrame(rows).write_parquet(folder / "hypotheses.parquet")
    pl.DataFrame({"frame": [0, 0, 0, 1], "object": ["box", "mug", "can", "box"], "has_hypotheses": [True, True, True, False]}).write_parquet(
        folder / "annotations.parquet"
    )
    summary = {"dataset": "synthetic", "frames": 2, "seed": seed, "object_scale": 5.0, "skipped_frames": {"count": 0, "reasons": []}}
    (folder / "summary.json").write_text(json.dumps(summary))


def test_evaluate_reports_mssd_and_mspd_recall(tmp_path, scene):
    from workbench.analysis.evaluate import evaluate

    _write_run(tmp_path, scene)
    r = evaluate(tmp_path)
    assert r["bop"]["unavailable"] is None
    assert r["bop"]["symmetries"] == {"bowl": 315, "box": 4, "can": 315, "clamp": 2, "mug": 1}
    # best of each set: box frame 0 passes every threshold (the flip), box frame 1 is a miss: 1/2;
    # mug: its truth (#1) passes; can: the 90 deg turn passes (78.75 steps of 2 pi / 315: a quarter
    # step off the nearest discretised symmetry, 0.17 m x 0.005 rad = 0.85 mm at its rim). All: 3 of 4
    for key in ("mssd_recall", "mspd_recall"):
        assert r[key] == pytest.approx({"box": 0.5, "can": 1.0, "mug": 1.0, "All": 0.75}), key
    # the first branch: the mug turned 180 deg about its axis: the handle point (0.45 m from the
    # axis) moves 0.9 m > 0.5 x the mug's diameter, so it fails every MSSD threshold
    f = r["first_branch"]
    assert f["mssd_recall"] == pytest.approx({"box": 0.5, "can": 1.0, "mug": 0.0, "All": 0.5})
    # 3 m to the side is > 50 px at every depth of the scene: branch 1 passes only for the mug
    assert r["per_branch"]["1"]["mssd_recall"] == pytest.approx({"box": 0.0, "can": 0.0, "mug": 1.0, "All": 0.25})
    assert r["per_branch"]["1"]["mspd_recall"] == pytest.approx({"box": 0.0, "can": 0.0, "mug": 1.0, "All": 0.25})
    # the existing keys are still there
    assert {"add_auc", "adds_auc", "add_s_auc", "threshold_m", "branch_wins"} <= set(r)


def test_mug_first_branch_mspd_against_brute_force(tmp_path, scene):
    from workbench.analysis.evaluate import evaluate

    _write_run(tmp_path, scene)
    r = evaluate(tmp_path)
    gt = scene.frame(0).gt_object_poses["mug"]
    est = gt @ make_pose(Rz(np.pi))
    m = scene.models["mug"]
    _, e2 = reference_errors(est[:3, :3], est[:3, 3], gt[:3, :3], gt[:3, 3], scene.intrinsics.K, m.points, [np.eye(4)])
    assert r["first_branch"]["mspd_recall"]["mug"] == pytest.approx(np.mean(e2 < np.arange(1, 11) * 5.0))


def test_evaluate_without_the_runs_ground_truth(tmp_path, scene, capsys):
    from workbench.analysis.evaluate import evaluate
    from workbench.evaluate import main

    _write_run(tmp_path, scene, seed=1)  # summary says seed 1: another layout than the poses' (seed 0)
    r = evaluate(tmp_path)
    assert r["mssd_recall"] is None and r["first_branch"]["mspd_recall"] is None
    assert "not the run's dataset" in r["bop"]["unavailable"] and "summary.json" in r["bop"]["unavailable"]
    assert r["add_auc"]["All"] > 0  # ADD / ADD-S do not need it
    with pytest.raises(ValueError, match="not the run's dataset"):
        evaluate(tmp_path, dataset="synthetic")  # asked for: an error
    assert main([str(tmp_path), "--dataset", "synthetic"]) == 2
    assert "error:" in capsys.readouterr().err
    (tmp_path / "summary.json").unlink()
    r = evaluate(tmp_path)
    assert "summary.json is missing" in r["bop"]["unavailable"]


def test_evaluate_command_line_writes_the_recall(tmp_path, scene, capsys):
    from workbench.evaluate import main

    _write_run(tmp_path, scene)
    assert main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "MSSD best" in out and "BOP 2019 average recall" in out
    ev = json.loads((tmp_path / "evaluation.json").read_text())
    assert ev["mssd_recall"]["All"] == pytest.approx(0.75) and ev["first_branch"]["mssd_recall"]["mug"] == 0.0


@pytest.mark.parametrize(
    "video, symmetries", [("0000", {"025_mug": 1, "009_gelatin_box": 4}), ("0050", {"005_tomato_soup_can": 315, "003_cracker_box": 4})]
)
def test_evaluate_on_real_ycbv_frames(tmp_path, ycbv_root, video, symmetries):
    from workbench.analysis.evaluate import evaluate
    from workbench.core.metrics import add_error
    from workbench.datasets.ycbv import YcbvDataset

    ds = YcbvDataset(ycbv_root, video, frames=2, load_images=False)
    rows, ann = [], []
    for frame in ds:
        for obj, T in frame.gt_object_poses.items():
            ann.append({"frame": frame.index, "object": obj, "has_hypotheses": True})
            for j, E in enumerate([T, make_pose(t=[0.3, 0.0, 0.0]) @ T]):  # the truth; 0.3 m aside: > 0.5 x any diameter, ~300 px at ~1 m
                add = add_error(E, T, ds.models[obj].points)
                rows.append(
                    {
                        "frame": frame.index,
                        "object": obj,
                        "hypothesis": j,
                        **dict(zip(POSE_COLUMNS, pose_row(E))),
                        "add_m": add,
                        "adds_m": add,
                    }
                )
    pl.DataFrame(rows).write_parquet(tmp_path / "hypotheses.parquet")
    pl.DataFrame(ann).write_parquet(tmp_path / "annotations.parquet")
    (tmp_path / "summary.json").write_text(json.dumps({"dataset": f"ycbv/{video}", "frames": 2, "seed": 0, "skipped_frames": {"count": 0}}))
    r = evaluate(tmp_path)
    assert "give its root with --dataset" in r["bop"]["unavailable"]
    r = evaluate(tmp_path, dataset=str(ycbv_root))
    assert r["mssd_recall"]["All"] == 1.0 and r["mspd_recall"]["All"] == 1.0
    assert r["per_branch"]["1"]["mssd_recall"]["All"] == 0.0
    assert symmetries.items() <= r["bop"]["symmetries"].items()  # the mug's handle breaks its axis


def test_evaluate_a_bop_run_finds_scene_and_split_in_the_name(tmp_path):
    from workbench.analysis.evaluate import evaluate
    from workbench.core.metrics import add_error
    from workbench.datasets import open_dataset
    from workbench.datasets.bop.export import write_bop_dataset
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    root = tmp_path / "scene"
    write_bop_dataset(SyntheticDataset(SyntheticConfig(frames=2)), root, scene=3, split="val")
    ds = open_dataset(str(root), scene=3, split="val", images=False)
    rows, ann = [], []
    for frame in ds:
        for d in frame.detections:
            T = frame.gt_object_poses[d.object]
            ann.append({"frame": frame.index, "object": d.object, "has_hypotheses": True})
            rows.append(
                {
                    "frame": frame.index,
                    "object": d.object,
                    "hypothesis": 0,
                    **dict(zip(POSE_COLUMNS, pose_row(T))),
                    "add_m": add_error(T, T, ds.models[d.object].points),
                    "adds_m": 0.0,
                }
            )
    run = tmp_path / "run"
    run.mkdir()
    pl.DataFrame(rows).write_parquet(run / "hypotheses.parquet")
    pl.DataFrame(ann).write_parquet(run / "annotations.parquet")
    (run / "summary.json").write_text(json.dumps({"dataset": ds.name, "frames": 2, "seed": 0, "skipped_frames": {"count": 0}}))
    assert ds.name.endswith("/val/000003")
    r = evaluate(run, dataset=str(root))
    assert r["mssd_recall"]["All"] == 1.0 and r["mspd_recall"]["All"] == 1.0  # every object at its true pose
