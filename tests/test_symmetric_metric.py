"""landmark_chordal_sym_mean: the chordal distance up to the object's symmetries."""

import numpy as np
import pytest

from workbench.core.geometry import chordal_distance, exp_so3, make_pose, rotation_about, symmetric_chordal_distance
from workbench.core.metrics import landmark_summary, symmetric_landmark_error
from workbench.core.objects import BUILTIN_SYMMETRIES, builtin_model

R0 = exp_so3([0.3, -0.5, 0.9])


@pytest.mark.parametrize("flip", [0, 1, 2])
def test_box_flipped_by_its_symmetry_is_not_wrong(flip):
    sym = BUILTIN_SYMMETRIES["box"]
    R_est = R0 @ sym.discrete_rotations()[flip]
    assert chordal_distance(R_est, R0) == pytest.approx(np.sqrt(8.0))  # 180 deg: the paper's metric says maximally wrong
    assert symmetric_landmark_error(make_pose(R_est, [0, 0, 0]), make_pose(R0, [0, 0, 0]), sym) < 1e-6


@pytest.mark.parametrize("angle", [0.3, 1.7, np.pi, 4.0])
def test_can_turned_about_its_axis_is_not_wrong(angle):
    sym = BUILTIN_SYMMETRIES["can"]
    R_est = R0 @ rotation_about(np.array(sym.axis), angle)
    assert chordal_distance(R_est, R0) > 0.4
    assert symmetric_landmark_error(make_pose(R_est, [0, 0, 0]), make_pose(R0, [0, 0, 0]), sym) < 1e-7


def test_can_tilted_off_its_axis_keeps_the_tilt():
    # a tilt of 0.4 rad about x plus any turn about z: the error is the tilt's chordal distance
    sym = BUILTIN_SYMMETRIES["can"]
    tilt = rotation_about(np.array([1.0, 0, 0]), 0.4)
    R_est = R0 @ tilt @ rotation_about(np.array([0, 0, 1.0]), 2.2)
    got = symmetric_landmark_error(make_pose(R_est, [0, 0, 0]), make_pose(R0, [0, 0, 0]), sym)
    # brute force over the axis angle
    brute = min(chordal_distance(R_est, R0 @ rotation_about(np.array([0, 0, 1.0]), t)) for t in np.linspace(0, 2 * np.pi, 20001))
    assert got == pytest.approx(brute, abs=1e-6)
    assert got == pytest.approx(chordal_distance(tilt, np.eye(3)), abs=1e-3)


@pytest.mark.parametrize("seed", range(5))
def test_asymmetric_object_equals_the_chordal_distance(seed):
    rng = np.random.default_rng(seed)
    R_est = exp_so3(rng.normal(size=3))
    # the mug's axis is broken by its handle: it is not a symmetry, the metric is the paper's
    mug = BUILTIN_SYMMETRIES["mug"]
    assert symmetric_landmark_error(make_pose(R_est, [0, 0, 0]), make_pose(R0, [0, 0, 0]), mug) == pytest.approx(
        chordal_distance(R_est, R0), abs=1e-9
    )
    assert symmetric_chordal_distance(R_est, R0) == pytest.approx(chordal_distance(R_est, R0), abs=1e-9)


def test_discrete_and_continuous_together_match_brute_force():
    # a plain cylinder: turn about z, and a flip about x
    flip = rotation_about(np.array([1.0, 0, 0]), np.pi)
    rng = np.random.default_rng(3)
    for _ in range(5):
        R_est = exp_so3(rng.normal(size=3))
        got = symmetric_chordal_distance(R_est, R0, [flip], (0, 0, 1))
        brute = min(
            chordal_distance(R_est, R0 @ D @ rotation_about(np.array([0, 0, 1.0]), t))
            for D in (np.eye(3), flip)
            for t in np.linspace(0, 2 * np.pi, 4001)
        )
        assert got == pytest.approx(brute, abs=1e-5)
        assert got <= chordal_distance(R_est, R0) + 1e-12


def test_summary_reports_both_metrics():
    models = {n: builtin_model(n) for n in ("box", "mug")}
    gt = {"box": make_pose(R0, [1, 0, 0]), "mug": make_pose(R0, [0, 1, 0])}
    flip = BUILTIN_SYMMETRIES["box"].discrete_rotations()[0]
    est = {"box": make_pose(R0 @ flip, [1, 0, 0]), "mug": make_pose(R0 @ exp_so3([0, 0, 0.5]), [0, 1, 0])}
    s = landmark_summary(est, gt, models)
    mug_err = chordal_distance(est["mug"][:3, :3], R0)
    assert s["landmark_chordal_mean"] == pytest.approx((np.sqrt(8.0) + mug_err) / 2)
    assert s["landmark_chordal_sym_mean"] == pytest.approx(mug_err / 2)
    assert landmark_summary(est, gt)["landmark_chordal_sym_mean"] is None  # no models: not guessed
