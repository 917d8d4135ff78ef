import numpy as np
import pytest

from workbench.core.geometry import inv, transform_points
from workbench.core.records import Frame
from workbench.datasets.tum import read_tum
from workbench.datasets.ycbv import YcbvDataset


def test_intrinsics_depth_and_poses_on_real_frames(ycbv_root):
    ds = YcbvDataset(ycbv_root, "0050")
    K = ds.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((1066.778, 1067.487, 312.9869, 241.3109))
    assert ds.factor_depth == 10000
    assert len(ds) == 20
    frames = [f for f in ds]
    assert all(isinstance(f, Frame) for f in frames)
    f = frames[0]
    import cv2

    raw = cv2.imread(str(ycbv_root / "data/0050/000001-depth.png"), cv2.IMREAD_UNCHANGED)
    assert np.allclose(f.depth, raw / 10000.0)
    assert 0.3 < np.median(f.depth[f.depth > 0]) < 3.0  # metres, a table-top scene
    assert [d.object for d in f.detections] == ["003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle", "011_banana", "035_power_drill"]


def test_camera_pose_is_inverse_of_extrinsics_and_matches_trajectory(ycbv_root):
    import scipy.io

    traj = ycbv_root / "trajectories/ground_truth/0050.txt"
    ds = YcbvDataset(ycbv_root, "0050", trajectory=traj)
    _, poses = read_tum(traj)
    assert len(ds) == len(poses) == 1916
    frames = {f.index: f for f in ds if f.index in (0, 9, 19)}
    for k, f in frames.items():
        rt = scipy.io.loadmat(str(ycbv_root / f"data/0050/{k + 1:06d}-meta.mat"))["rotation_translation_matrix"]
        assert np.allclose(f.gt_camera_pose, inv(np.vstack([rt, [0, 0, 0, 1]])), atol=1e-9)
        assert np.allclose(f.gt_camera_pose, poses[k], atol=1e-5)


def test_projected_model_points_land_on_own_label(ycbv_root):
    for video in ("0000", "0002", "0050"):
        ds = YcbvDataset(ycbv_root, video, frames=3)
        for f in ds:
            fracs = []
            for name, T_co in f.gt_object_poses.items():
                pc = transform_points(T_co, ds.models[name].points)
                uv = np.rint(ds.intrinsics.project(pc)).astype(int)
                ok = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
                fracs.append(np.mean(f.label[uv[ok, 1], uv[ok, 0]] == ds.classes.index(name) + 1))
            assert min(fracs) > 0.5 and np.median(fracs) > 0.75, (video, f.index, fracs)


def test_objects_static_in_world(ycbv_root):
    ds = YcbvDataset(ycbv_root, "0050")
    for f in ds:
        for name, T_co in f.gt_object_poses.items():
            T_wo = f.gt_camera_pose @ T_co
            assert np.linalg.norm(T_wo[:3, 3] - ds.gt_landmarks[name][:3, 3]) < 2e-3


def test_full_video_with_odometry(ycbv_root):
    tr = ycbv_root / "trajectories"
    ds = YcbvDataset(ycbv_root, "0050", trajectory=tr / "ground_truth/0050.txt", odometry=tr / "orbslam3_odometry/0050.txt", load_images=False)
    assert ds.has_odometry and len(ds) == 1916
    frames = list(ds)
    assert np.allclose(frames[0].odometry_pose, np.eye(4), atol=1e-6)
    # frames beyond the 20 annotated ones still carry ground truth and in-view objects
    late = frames[1000]
    assert late.rgb is None and late.gt_camera_pose is not None and len(late.detections) >= 3
