"""ADD / ADD-S of all hypotheses at once (metrics.hypothesis_errors, pykdtree's exact search) against
the definitions and against scipy's cKDTree (today's before it), on random poses and symmetric models."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from workbench.core.geometry import make_pose
from workbench.core.metrics import add_error, adds_error, hypothesis_errors, nearest_tree
from workbench.core.objects import builtin_model


def _brute_force(T_est, T_gt, points):
    """The definitions, written out: ADD the mean distance of corresponding points; ADD-S the mean
    over the true points of the distance to the closest estimated point (all pairs)."""
    est = points @ T_est[:3, :3].T + T_est[:3, 3]
    gt = points @ T_gt[:3, :3].T + T_gt[:3, 3]
    add = np.linalg.norm(est - gt, axis=1).mean()
    d = np.linalg.norm(gt[:, None, :] - est[None, :, :], axis=2)
    return add, d.min(axis=1).mean()


@pytest.mark.parametrize("name", ["can", "box", "bowl", "clamp", "mug"])
def test_all_hypotheses_at_once_equal_the_definitions(name):
    rng = np.random.default_rng(7)
    m = builtin_model(name)
    pts = m.points[::3]  # the definitions cost M^2 per hypothesis
    T_gt = make_pose(Rotation.random(random_state=1).as_matrix(), rng.normal(0, 0.3, 3) + [0, 0, 1.0])
    poses = [make_pose(Rotation.random(random_state=int(s)).as_matrix(), T_gt[:3, 3] + rng.normal(0, 0.05, 3)) for s in rng.integers(0, 1e6, 4)]
    for S in m.symmetry.discrete_rotations()[:1]:  # a symmetric pose: ADD-S near zero, ADD not
        poses.append(T_gt @ make_pose(S))
    poses.append(T_gt)
    add, adds = hypothesis_errors(np.stack(poses), T_gt, pts, nearest_tree(pts))
    add_ck, adds_ck = hypothesis_errors(np.stack(poses), T_gt, pts, cKDTree(pts))
    assert np.abs(add - add_ck).max() <= 1e-9 and np.abs(adds - adds_ck).max() <= 1e-9  # the same values as with cKDTree
    for j, T in enumerate(poses):
        ref_add, ref_adds = _brute_force(T, T_gt, pts)
        assert abs(add[j] - ref_add) < 1e-9 and abs(adds[j] - ref_adds) < 1e-9
        assert abs(add[j] - add_error(T, T_gt, pts)) < 1e-12 and abs(adds[j] - adds_error(T, T_gt, pts)) < 1e-12
    assert add[-1] == pytest.approx(0, abs=1e-12) and adds[-1] == pytest.approx(0, abs=1e-12)
    if m.symmetry.discrete:
        assert adds[-2] < 0.05 * m.diameter < add[-2]
