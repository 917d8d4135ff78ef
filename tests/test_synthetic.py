import numpy as np
from scipy.spatial import cKDTree

from workbench.core.geometry import inv, transform_points
from workbench.core.metrics import per_frame_camera_errors
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.datasets.tum import relative_motions


def test_same_seed_same_sequence():
    a = SyntheticDataset(SyntheticConfig(frames=6, seed=7))
    b = SyntheticDataset(SyntheticConfig(frames=6, seed=7))
    c = SyntheticDataset(SyntheticConfig(frames=6, seed=8))
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth)
        assert np.array_equal(fa.odometry_pose, fb.odometry_pose)
        assert [d.box for d in fa.detections] == [d.box for d in fb.detections]
    assert not np.allclose(a.odometry_poses, c.odometry_poses)
    assert not np.allclose(a.gt_landmarks["mug"], c.gt_landmarks["mug"])


def test_a_labels_box_is_the_box_of_its_pixels():
    from workbench.datasets.base import label_box

    rng = np.random.default_rng(0)
    label = np.zeros((48, 64), dtype=np.uint16)
    for v, (y, x, h, w) in enumerate([(3, 5, 10, 7), (20, 0, 28, 9), (0, 50, 1, 14)], start=1):
        label[y : y + h, x : x + w] = v
    label[rng.integers(0, 48, 30), rng.integers(0, 64, 30)] = 4  # scattered pixels
    for v in range(1, 6):
        ys, xs = np.nonzero(label == v)
        want = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)) if len(xs) else None
        assert label_box(label, v) == want, v
    assert label_box(label, 5) is None


def test_scene_layout_two_loops_and_occluder(small_scene):
    ds = small_scene
    assert len(ds.models) == 5 and set(ds.models) == {"mug", "can", "box", "bowl", "clamp"}
    r = np.linalg.norm(ds.camera_poses[:, :2, 3], axis=1)
    assert abs(r[0] - ds.cfg.inner_radius) < 0.1 and abs(r[-1] - ds.cfg.outer_radius) < 0.1
    # two loops about the scene: the camera's bearing turns one way through nearly 4 pi
    turned = np.unwrap(np.arctan2(ds.camera_poses[:, 1, 3], ds.camera_poses[:, 0, 3]))
    steps = np.diff(turned)
    assert (np.all(steps > 0) or np.all(steps < 0)) and 3.5 * np.pi < abs(turned[-1] - turned[0]) <= 4 * np.pi
    # the cuboid hides some object from some viewpoints
    vis = np.array([[ds.visibility(n, T) for n in ds.models] for T in ds.camera_poses])
    assert (vis < 0.3).any() and (vis > 0.9).any()


def test_rendered_mask_matches_projected_model(small_scene):
    ds = small_scene
    checked = 0
    for k in range(0, len(ds), 5):
        f = ds.frame(k)
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        for i, name in enumerate(ds.models):
            det = f.detection(name)
            if det is None or det.visibility < 0.99:
                continue
            T_co = f.gt_object_poses[name]
            pc = transform_points(T_co, ds.models[name].points)
            uv = np.rint(ds.intrinsics.project(pc)).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
            hit = f.label[uv[ok, 1], uv[ok, 0]] == i + 1
            assert hit.mean() > 0.9, f"{name} frame {k}: only {hit.mean():.2f} of its points on its mask"
            # the rendered depth inside the mask, back-projected and moved into the object
            # frame, lies on the model's surface
            v, u = np.nonzero(f.label == i + 1)
            z = f.depth[v, u]
            K = ds.intrinsics
            pts_c = np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], axis=1)
            pts_o = transform_points(inv(T_co), pts_c)
            dist, _ = cKDTree(ds.models[name].points).query(pts_o)
            diam = ds.models[name].diameter
            assert np.median(dist) < 0.02 * diam and np.percentile(dist, 95) < 0.05 * diam, name
            checked += 1
    assert checked >= 5


def test_odometry_drifts_and_is_noisy(small_scene):
    ds = small_scene
    anchored = ds.camera_poses[0] @ ds.odometry_poses
    rot, trans = per_frame_camera_errors(anchored, ds.camera_poses)
    assert rot[0] < 1e-9 and trans[-1] > 5 * trans[3]  # error grows along the run
    rel_gt = relative_motions(ds.camera_poses)
    rel_od = relative_motions(ds.odometry_poses)
    err = np.linalg.norm((np.einsum("nij,njk->nik", inv(rel_gt), rel_od))[:, :3, 3], axis=1)
    assert 0.2 * ds.cfg.odometry_translation_sigma < np.median(err) < 5 * ds.cfg.odometry_translation_sigma


def test_scene_with_real_ycb_models(ycbv_root):
    ds = SyntheticDataset(SyntheticConfig(frames=3, models_dir=ycbv_root / "models"))
    assert set(ds.models) == {"025_mug", "005_tomato_soup_can", "003_cracker_box", "024_bowl", "051_large_clamp"}
    f = ds.frame(0)
    assert f.detections and (f.label > 0).sum() > 500


def test_rendering_then_importing_torchvision_does_not_crash():
    import subprocess
    import sys

    code = "from workbench.datasets.synthetic import *; d = SyntheticDataset(SyntheticConfig(frames=2)); d.frame(0); import torchvision; print('ok')"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "ok" in p.stdout, (p.returncode, p.stderr[-500:])
