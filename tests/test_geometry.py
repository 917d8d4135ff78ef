import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.core.geometry import (
    QuaternionError,
    average_poses,
    canonical_quat,
    chordal_distance,
    chordal_mean_rotation,
    inv,
    make_pose,
    matrix_to_quat,
    medoid_index,
    pose_from_quat,
    quat_to_matrix,
    rotation_about,
)


def test_quaternion_matches_gtsam_and_scipy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = Rotation.random(random_state=rng).as_matrix()
        q = matrix_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        g = gtsam.Rot3(R).toQuaternion()  # gtsam's Quaternion: w(), x(), y(), z()
        qg = canonical_quat(np.array([g.w(), g.x(), g.y(), g.z()]))
        assert np.allclose(q, qg, atol=1e-9)
        xyzw = Rotation.from_matrix(R).as_quat()
        assert np.allclose(q, canonical_quat(xyzw[[3, 0, 1, 2]]), atol=1e-9)
        assert np.allclose(quat_to_matrix(q), R, atol=1e-9)
        assert np.allclose(gtsam.Rot3.Quaternion(*q).matrix(), R, atol=1e-9)


def test_w_nonnegative_and_sign_invariant():
    q = np.array([-0.5, 0.5, -0.5, 0.5])
    assert np.allclose(canonical_quat(q), -q)
    assert np.allclose(quat_to_matrix(q), quat_to_matrix(-q))


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 1], [0, 0, 0, 0], [1, 2, 3]])
def test_bad_quaternions_raise(bad):
    with pytest.raises(QuaternionError):
        quat_to_matrix(np.array(bad, dtype=float))


def test_non_unit_quaternion_is_normalised():
    assert np.allclose(quat_to_matrix(np.array([2.0, 0, 0, 0])), np.eye(3))


def test_inverse_and_pose_from_quat():
    T = pose_from_quat(np.array([0.9, 0.1, -0.3, 0.2]), np.array([1.0, -2.0, 0.5]))
    assert np.allclose(inv(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(gtsam.Pose3(T).inverse().matrix(), inv(T), atol=1e-12)


def test_chordal_mean_and_distance():
    R = rotation_about([0, 0, 1], 0.3)
    Rs = np.stack([R @ rotation_about([1, 0, 0], a) for a in (-0.1, 0.1)])
    assert np.allclose(chordal_mean_rotation(Rs), R, atol=1e-12)
    # a 180 degree flip is at the maximal chordal distance 2*sqrt(2)
    assert chordal_distance(np.eye(3), rotation_about([0, 1, 0], np.pi)) == pytest.approx(2 * np.sqrt(2))
    T = average_poses(np.stack([make_pose(R, [0, 0, 0]), make_pose(R, [2, 0, 0])]))
    assert np.allclose(T[:3, 3], [1, 0, 0]) and np.allclose(T[:3, :3], R)


def test_medoid_index_is_the_translation_with_least_summed_distance():
    P = np.stack([make_pose(rotation_about([0, 0, 1], a), t) for a, t in ((0.0, [0, 0, 0]), (3.0, [1, 0, 0]), (1.0, [1, 1, 0]), (2.0, [10, 0, 0]))])
    assert medoid_index(P) == 1  # summed distances 12.41, 11.00, 11.47, 28.06: rotations do not count
    assert medoid_index(P[[3, 2]]) == 0  # a tie: the first
