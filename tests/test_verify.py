"""The appearance check's choices (issue 40 item 4): the look-alike twin chosen by the print, the
weight combination with the appearance score, and a weights file's fitted combinations."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.core.objects import load_models
from workbench.core.uncertainty import appearance_feature, combine_weights, fit_weight_combination
from workbench.verify.appearance import choose_twins, coloured_surface, twin_transforms


def test_on_real_frames_a_box_turned_to_its_twin_is_turned_back_by_its_print(ycbv_root):
    """Video 0050's cracker box at its true pose and at each of its three 180° twins, scored with
    their twins: the twin chosen for each brings it back to the truth (measured: every frame of
    every 4th), and the margin of the choice is above the default margin."""
    from workbench.datasets.ycbv import YcbvDataset

    models = load_models(ycbv_root / "models", ["003_cracker_box"])
    m = models["003_cracker_box"]
    surf, twins = coloured_surface(m, 1000), twin_transforms(m)
    assert len(twins) == 4
    ds = YcbvDataset(ycbv_root, "0050")
    right, margins = [], []
    for f in list(ds)[::4]:
        T = f.gt_object_poses["003_cracker_box"]
        poses = np.stack([T @ S for S in twins])  # the truth and its three twins
        got = choose_twins(surf, poses, twins, f.rgb, f.depth, ds.intrinsics, margin=0.05)
        right += [np.allclose(P, T, atol=1e-6) for P in got.poses]
        margins += got.margins.tolist()
    assert np.mean(right) >= 0.9, np.mean(right)
    assert np.nanmedian(margins) > 0.05, np.nanmedian(margins)


def test_a_twin_below_the_margin_leaves_the_hypothesis_as_it_was(ycbv_root):
    """With an infinite margin nothing is swapped, and the scores are those of the poses as given."""
    from workbench.datasets.ycbv import YcbvDataset

    m = load_models(ycbv_root / "models", ["003_cracker_box"])["003_cracker_box"]
    surf, twins = coloured_surface(m, 1000), twin_transforms(m)
    ds = YcbvDataset(ycbv_root, "0050")
    f = next(iter(ds))
    poses = np.stack([f.gt_object_poses["003_cracker_box"] @ S for S in twins])
    got = choose_twins(surf, poses, twins, f.rgb, f.depth, ds.intrinsics, margin=np.inf)
    assert (got.twin == 0).all() and np.allclose(got.poses, poses)
    assert got.scores[0] > got.scores[1:].max()


def test_an_appearance_score_that_is_nan_moves_no_weight():
    net = np.array([[0.5, 0.3, 0.2]])
    depth = np.array([[[0.8, 0.1, 0.1], [0.5, 0.2, 0.3], [0.2, 0.1, 0.7]]])
    coef = {"network": 1.0, "agree": 2.0, "violate": 1.0, "appearance": 3.0}
    plain = combine_weights(net, depth, coef)
    assert np.allclose(combine_weights(net, depth, coef, np.full((1, 3), np.nan)), plain)
    # one NaN among scores counts as the set's mean
    assert np.allclose(appearance_feature(np.array([[0.2, np.nan, 0.6]])), [[0.2, 0.4, 0.6]])
    w = combine_weights(net, depth, coef, np.array([[0.0, 0.9, 0.0]]))
    assert w[0, 1] > plain[0, 1] and np.isclose(w.sum(), 1.0)


def test_the_fit_recovers_an_appearance_coefficient_from_which_hypothesis_was_best():
    """Sets where the best hypothesis is drawn from softmax(log w + 4 a): the fit finds ~4 for the
    appearance score and ~1 for the network's log weight (within the sampling noise of 4,000 sets)."""
    rng = np.random.default_rng(0)
    S, N = 4000, 5
    net = rng.dirichlet(np.ones(N), size=S)
    app = rng.uniform(-0.2, 0.8, (S, N))
    app[rng.random((S, N)) < 0.1] = np.nan
    p = combine_weights(net, None, {"network": 1.0, "appearance": 4.0}, app)
    best = np.array([rng.choice(N, p=row) for row in p])
    coef = fit_weight_combination(net, None, best, appearance=app)
    assert coef["appearance"] == pytest.approx(4.0, abs=0.5) and coef["network"] == pytest.approx(1.0, abs=0.15)


def test_a_weights_file_keeps_its_appearance_combination_only_whole():
    from workbench.frontends.mhpe.model import calibration_of

    base = {"weights": {"network": 1.0, "agree": 2.0, "violate": 1.0}, "weights_without_depth": {"network": 1.1}}
    app = {"weights_with_appearance": {"network": 0.9, "agree": 2.0, "violate": 1.0, "appearance": 3.0}}
    app["weights_appearance_without_depth"] = {"network": 1.0, "appearance": 3.5}
    assert calibration_of({"calibration": base}) == base  # files before issue 40
    whole = calibration_of({"calibration": {**base, **app, "twin_margin": 0.15}})
    assert whole is not None and whole["twin_margin"] == 0.15 and whole["weights_with_appearance"]["appearance"] == 3.0
    assert calibration_of({"calibration": {**base, **app}}) is None  # without its margin
    assert calibration_of({"calibration": {**base, "twin_margin": 0.15}}) is None  # a margin without the combination
    broken = {**base, **app, "twin_margin": 0.15, "weights_appearance_without_depth": {"network": 1.0, "appearance": float("nan")}}
    assert calibration_of({"calibration": broken}) is None


def test_a_chosen_twin_carries_its_covariance_into_its_own_frame(ycbv_root):
    """The stage swaps a pose for its twin T S: the covariance is Ad(S^-1) C Ad(S^-1)^T, so the
    same perturbation of the object in the camera frame has the same likelihood."""
    from gtsam import Pose3

    from workbench.core.records import CameraIntrinsics, Frame, PoseHypotheses
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.verify.stage import AppearanceStage

    models = load_models(ycbv_root / "models", ["003_cracker_box"])
    twins = twin_transforms(models["003_cracker_box"])
    ds = YcbvDataset(ycbv_root, "0050")
    f = next(iter(ds))
    T = f.gt_object_poses["003_cracker_box"]
    C = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    h = PoseHypotheses("003_cracker_box", np.stack([T @ twins[1]]), None, C[None].copy())
    frame = Frame(index=0, rgb=f.rgb, depth=f.depth)
    K: CameraIntrinsics = ds.intrinsics
    AppearanceStage(models)(frame, [h], K)
    assert h.twins is not None and h.twins[0] == 1 and np.allclose(h.poses[0], T @ twins[1] @ twins[1], atol=1e-9)
    # a small perturbation xi at the old pose is Ad(S^-1) xi at the new one: the same Mahalanobis distance
    xi = np.array([0.02, -0.01, 0.03, 0.004, 0.001, -0.002])
    moved = Pose3(np.linalg.inv(twins[1])).AdjointMap() @ xi
    assert xi @ np.linalg.solve(C, xi) == pytest.approx(moved @ np.linalg.solve(h.covariances[0], moved), rel=1e-9)
