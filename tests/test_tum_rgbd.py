"""TUM RGB-D sequences (workbench.datasets.tum_rgbd): associate.py's pairing, the ground truth
interpolated to the frames, the built-in scene written in the layout and read back, runs with and
without objects, and the bad inputs of the README's table."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from incli import call

from workbench.core.geometry import make_pose, rotation_about
from workbench.core.records import SkippedFrame
from workbench.datasets import DatasetError, detect_format
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.datasets.tum import write_tum
from workbench.datasets.tum_rgbd import (
    DEPTH_FACTOR,
    DEPTH_MAX_M,
    FREIBURG_INTRINSICS,
    TumRgbdDataset,
    TumRgbdOptions,
    associate,
    interpolate_poses,
    write_tum_rgbd,
)

BUILTIN_K = (525.0, 525.0, 319.5, 239.5)  # the built-in scene's camera (TUM's "ROS default")


# --- association, as associate.py does it ------------------------------------------------


def _associate_py(first_list, second_list, offset, max_difference):
    """associate.py of the TUM RGB-D tools (Sturm et al.), its `associate` as published (Python 3)."""
    first_keys = list(first_list)
    second_keys = list(second_list)
    potential_matches = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys if abs(a - (b + offset)) < max_difference]
    potential_matches.sort()
    matches = []
    for diff, a, b in potential_matches:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


def _as_stamps(a, b, pairs):
    return [(float(a[i]), float(b[j])) for i, j in pairs]


RGB_30HZ = [0.000, 0.033, 0.067, 0.100, 0.133, 0.167]


@pytest.mark.parametrize(
    "rgb, depth, expected",
    [
        # depth 12 ms after colour, its third frame dropped: colour 2 has nothing within 0.02 s (0.022 away)
        (RGB_30HZ, [0.012, 0.045, 0.112, 0.145, 0.179], [(0, 0), (1, 1), (3, 2), (4, 3), (5, 4)]),
        # unequal rates, colour 30 Hz and depth 20 Hz: each depth image once, the closest colour image first
        (RGB_30HZ, [0.005, 0.055, 0.105, 0.155], [(0, 0), (2, 1), (3, 2), (5, 3)]),
        # two colour images want one depth image: the closer gets it, the other none (nearest-neighbour would pair both)
        ([0.0, 0.015], [0.01], [(1, 0)]),
        # a difference of exactly the tolerance is not a match (associate.py's strict <)
        ([1.0, 2.0], [1.03, 2.0], [(1, 1)]),
    ],
)
def test_association_matches_associate_py_on_hand_made_lists(rgb, depth, expected):
    tol = 0.02 if rgb != [1.0, 2.0] else 0.03
    pairs = associate(np.array(rgb), np.array(depth), tol)
    assert pairs == expected
    assert _as_stamps(rgb, depth, pairs) == _associate_py(rgb, depth, 0.0, tol)


def test_association_matches_associate_py_on_jittered_streams_with_drops_and_an_offset():
    rng = np.random.default_rng(3)
    for trial in range(20):
        rgb = np.sort(1305031100.0 + np.arange(90) / 30.0 + rng.normal(0, 0.004, 90))
        depth = 1305031100.0 + np.arange(0, 90, rng.integers(1, 3)) / rng.choice([30.0, 20.0]) + rng.normal(0, 0.006)
        depth = np.sort(np.delete(depth, rng.choice(len(depth), 5, replace=False)))  # dropped frames
        offset = float(rng.choice([0.0, 0.01]))
        pairs = associate(rgb, depth, 0.02, offset)
        assert _as_stamps(rgb, depth, pairs) == _associate_py(rgb.tolist(), depth.tolist(), offset, 0.02), trial
        assert len({i for i, _ in pairs}) == len({j for _, j in pairs}) == len(pairs)


# --- ground truth at its own rate, interpolated to the frames ----------------------------


def test_ground_truth_is_interpolated_halfway_by_slerp_and_linearly():
    def Rz(deg):
        return rotation_about([0, 0, 1], np.radians(deg))

    stamps = np.array([10.0, 12.0, 20.0])
    poses = np.stack([make_pose(np.eye(3), [0, 0, 0]), make_pose(Rz(90), [2, 4, 0]), make_pose(Rz(90), [2, 4, 0])])
    got = interpolate_poses(stamps, poses, [11.0, 10.5, 12.0, 9.99, 16.0, 20.01], max_gap=5.0)
    np.testing.assert_allclose(got[0], make_pose(Rz(45), [1, 2, 0]), atol=1e-12)  # halfway
    np.testing.assert_allclose(got[1], make_pose(Rz(22.5), [0.5, 1, 0]), atol=1e-12)
    np.testing.assert_array_equal(got[2], poses[1])  # on a sample: that sample
    assert got[3] is None and got[5] is None  # outside the ground truth's span
    assert got[4] is None  # in a gap of 8 s (a motion-capture dropout): not made up


# --- the built-in scene written in the TUM layout and read back ---------------------------


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """`python -m workbench.generate synthetic --format tum` of the 20-frame built-in scene."""
    from workbench.generate import main

    root = tmp_path_factory.mktemp("tum") / "synthetic-tum"
    r = call(main, "synthetic", "--format", "tum", "--out", root, "--frames", 20)
    assert r.returncode == 0, r.stderr
    assert "beyond the 13.1 m a TUM depth PNG holds" in r.stdout and f"--intrinsics {' '.join(f'{v:g}' for v in BUILTIN_K)}" in r.stdout
    return root


def _options(root: Path, **kw) -> TumRgbdOptions:
    return TumRgbdOptions(intrinsics=BUILTIN_K, **kw)


def test_a_sequence_written_from_the_built_in_scene_reads_back_the_same_frames(generated):
    assert detect_format(str(generated)) == "tum-rgbd"
    scene = SyntheticDataset(SyntheticConfig(frames=20))
    tum = TumRgbdDataset(
        generated, _options(generated, models=generated / "models", boxes=generated / "boxes.csv", odometry=generated / "odometry.txt")
    )
    assert len(tum) == 20 and tum.unpaired_rgb == 0 and tum.gt_missing == 0 and tum.intrinsics == scene.intrinsics
    assert sorted(tum.classes) == sorted(scene.classes)
    frames = list(tum)
    assert all(not isinstance(f, SkippedFrame) for f in frames)
    for f in frames:
        g = scene.frame(f.index)
        assert f.image_id == f.index and f.timestamp == pytest.approx(1305031100.0 + g.timestamp, abs=1e-6)
        assert np.array_equal(f.rgb, g.rgb) and f.depth.dtype == np.float32
        near = (g.depth > 0) & (g.depth < DEPTH_MAX_M - 1e-3)
        assert np.abs(f.depth[near] - g.depth[near]).max() <= 1 / DEPTH_FACTOR  # 5000 per metre
        assert np.all(f.depth[g.depth > DEPTH_MAX_M + 1e-3] == 0)  # beyond a uint16 at 5000/m: no reading
        np.testing.assert_allclose(f.gt_camera_pose, g.gt_camera_pose, atol=1e-9)
        np.testing.assert_allclose(f.odometry_pose, scene.odometry_poses[f.index], atol=1e-9)
        assert [d.object for d in f.detections] == [d.object for d in g.detections]
        np.testing.assert_allclose([d.box for d in f.detections], [d.box for d in g.detections], atol=0.005)
        assert f.gt_object_poses == {}
    assert tum.gt_landmarks == {} and tum.has_odometry


def _anchored_ape(gt: np.ndarray, odo: np.ndarray) -> float:
    """APE (translation RMSE) of odometry anchored at the first ground-truth pose, unaligned (as the runs score it)."""
    est = gt[0] @ np.linalg.inv(odo[0]) @ odo
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def test_process_with_models_and_boxes_scores_like_the_built_in_scene(generated, tmp_path):
    """MHPE (the shipped built-in model, chosen by default for these models) on the boxes of the CSV.
    Measured (20 frames, seed 0, fp32 and ONNX Runtime alike): max-mixture APE 0.0242 m on the built-in scene, 0.0245 m on
    its TUM copy with the same odometry sigmas (the copy's depth is 0.2 mm-quantised and cut at
    13.1 m), 0.0178 m with the TUM reader's ORB-SLAM3 sigmas; odometry alone 0.221 m."""
    from workbench.datasets import DatasetOptions
    from workbench.frontends.mhpe.options import MhpeOptions
    from workbench.process import main
    from workbench.run.pipeline import run
    from workbench.run.spec import DatasetSpec, OutputSpec, RunSpec

    args = [
        "--intrinsics",
        *BUILTIN_K,
        "--models",
        generated / "models",
        "--boxes",
        generated / "boxes.csv",
        "--odometry",
        generated / "odometry.txt",
        "--backend",
        "max-mixture",
        "--backend",
        "odometry",
        "--out",
        tmp_path,
        "--name",
        "tum",
        "--no-record",
        "--no-plots",
    ]
    r = call(main, generated, *args)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "tum" / "summary.json").read_text())
    assert s["frames"] == 20 and s["skipped_frames"]["count"] == 0 and s["frontend_model"]["shipped"] and not s["frontend_model"]["skipped_classes"]
    mm, odo = s["backends"]["max-mixture"]["ape_translation_rmse_m"], s["backends"]["odometry"]["ape_translation_rmse_m"]
    scene = SyntheticDataset(SyntheticConfig(frames=20))
    assert odo == pytest.approx(_anchored_ape(scene.camera_poses, scene.odometry_poses), abs=1e-6)
    assert mm < 0.04 and mm < 0.2 * odo  # the objects correct the drift (measured 0.0178 vs 0.221)

    fe, backends = MhpeOptions(), ("max-mixture",)  # the engine this machine runs fastest: fp32, ONNX Runtime (agree to 1e-6 m) or bf16
    builtin = run(RunSpec(DatasetSpec("synthetic", options=DatasetOptions(frames=20)), "mhpe", fe, backends=backends, output=OutputSpec.none()))
    tum = TumRgbdDataset(
        generated, _options(generated, models=generated / "models", boxes=generated / "boxes.csv", odometry=generated / "odometry.txt")
    )
    tum.odometry_noise = scene.odometry_noise  # the same back end as the built-in run's, to compare the readers alone
    copy = run(RunSpec(tum, "mhpe", fe, backends=backends, output=OutputSpec.none()))
    a, b = (x.summary.backends["max-mixture"].ape_translation_rmse_m for x in (builtin, copy))
    assert abs(a - b) < 0.002, (a, b)  # measured 0.0242 vs 0.0245


def test_a_sequence_without_objects_runs_rgbd_odometry_and_is_scored_against_its_ground_truth(tmp_path):
    """30 frames of the 1,200-frame built-in scene (5 cm steps, a 1.53 m path), no --models, no
    --odometry: the run estimates RGB-D odometry from the read-back frames. Measured APE 0.052 m
    (the same odometry on the scene's own float depth: 0.055 m; the scene's drifting odometry
    file: 0.103 m); the bound leaves room for open3d's version-to-version differences."""
    from workbench.run.pipeline import run
    from workbench.run.spec import DatasetSpec, OutputSpec, RunSpec

    root = tmp_path / "rgbd_dataset_built_in"
    scene = SyntheticDataset(SyntheticConfig(frames=1200))
    write_tum_rgbd(scene, root, frames=30)
    res = run(
        RunSpec(DatasetSpec(str(root), format_options=_options(root)), "simulated", backends=("max-mixture", "odometry"), output=OutputSpec.none())
    )
    s = res.summary
    assert s.frames == 30 and s.odometry_source == "rgbd-open3d" and s.odometry["odometry_failed_steps"] == 0
    ape = s.backends["odometry"].ape_translation_rmse_m
    assert 0.0 < ape < 0.08 and s.backends["max-mixture"].ape_translation_rmse_m == pytest.approx(ape, abs=1e-6)  # nothing to correct it

    # ... and with --odometry FILE (one pose per frame, matched by stamp): scored the same way
    res = run(
        RunSpec(
            DatasetSpec(str(root), format_options=_options(root, odometry=root / "odometry.txt")),
            "simulated",
            backends=("odometry",),
            output=OutputSpec.none(),
        )
    )
    assert res.summary.odometry_source == "file"
    expected = _anchored_ape(scene.camera_poses[:30], scene.odometry_poses[:30])
    assert res.summary.backends["odometry"].ape_translation_rmse_m == pytest.approx(expected, abs=1e-6)  # 0.1026


# --- bad input ----------------------------------------------------------------------------

W, H = 64, 48


def _seq(tmp_path: Path, name: str = "rgbd_dataset_freiburg1_xyz", n: int = 5, gt: bool = True) -> Path:
    """A tiny sequence: n colour / depth pairs at 30 Hz (depth 7 ms late), ground truth at 100 Hz over them."""
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb, depth = ["# color images", "# timestamp filename"], ["# depth images"]
    for k in range(n):
        t, td = 1305031102.175304 + k / 30, 1305031102.182304 + k / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), np.full((H, W), 7500, np.uint16))  # 1.5 m
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{td:.6f} depth/{td:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    if gt:
        stamps = 1305031102.1 + np.arange(30) / 100
        write_tum(root / "groundtruth.txt", stamps, np.stack([make_pose(t=[0.1 * s, 0, 0]) for s in range(30)]))
    return root


@pytest.mark.parametrize(
    "name, camera",
    [
        ("rgbd_dataset_freiburg1_xyz", 1),
        ("rgbd_dataset_freiburg2_desk", 2),
        ("rgbd_dataset_freiburg3_long_office_household", 3),
        ("fr2_pioneer_360", 2),
    ],
)
def test_the_folder_name_names_the_freiburg_camera(tmp_path, name, camera):
    ds = TumRgbdDataset(_seq(tmp_path, name))
    K = ds.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == FREIBURG_INTRINSICS[camera] and (K.width, K.height) == (W, H)
    assert ds.models == {} and ds.classes == [] and not ds.has_odometry and ds.name == f"tum-rgbd/{name}"
    K = TumRgbdDataset(_seq(tmp_path / "x", name), TumRgbdOptions(intrinsics=(500, 501, 30, 20))).intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (500, 501, 30, 20)  # --intrinsics wins


def test_the_ground_truth_is_interpolated_to_the_frames_within_its_span_only(tmp_path):
    root = _seq(tmp_path)
    frames = list(TumRgbdDataset(root))
    for f in frames:  # x = 10 * (t - 1305031102.1) m along the 100 Hz ground truth
        assert f.gt_camera_pose[0, 3] == pytest.approx(10 * (f.timestamp - 1305031102.1), abs=1e-5)  # stamps near 1.3e9 s: float64 steps of 2.4e-7 s
    stamps = 1305031102.2 + np.arange(6) / 100  # covers frames 1 and 2 only
    write_tum(root / "groundtruth.txt", stamps, np.stack([make_pose(t=[s, 0, 0]) for s in range(6)]))
    ds = TumRgbdDataset(root)
    frames = list(ds)
    assert ds.gt_missing == 3 and [f.gt_camera_pose is not None for f in frames] == [False, True, True, False, False]
    assert "no ground truth at" in frames[0].warnings[0]


def _edit(path: Path, lineno: int, text: str | None) -> None:
    lines = path.read_text().splitlines()
    if text is None:
        del lines[lineno - 1]
    else:
        lines[lineno - 1] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: _edit(r / "rgb.txt", 4, "1305031102.2 rgb/a.png extra"), r"rgb.txt:4: expected 'timestamp filename', found 3 fields"),
        (lambda r: _edit(r / "depth.txt", 3, "noon depth/a.png"), r"depth.txt:3: the timestamp 'noon' is not a number"),
        (
            lambda r: _edit(r / "rgb.txt", 5, "1305031102.000000 rgb/x.png"),
            r"rgb.txt:5: timestamp 1305031102.000000 is not after line 4's .*stamps must increase",
        ),
        (lambda r: _edit(r / "rgb.txt", 4, "nan rgb/x.png"), r"rgb.txt:4: the timestamp is NaN"),
        (lambda r: (r / "depth.txt").write_text("# nothing\n"), r"depth.txt: lists no images"),
        (lambda r: (r / "groundtruth.txt").write_text("1 2 3\n"), r"groundtruth.txt:1: expected 8 numbers"),
        (
            lambda r: cv2.imwrite(str(min((r / "depth").iterdir())), np.zeros((H // 2, W), np.uint16)),
            r"depth is 64x24, the colour image rgb/.* 64x48: the depth images must be registered to the colour images",
        ),
        (lambda r: (r / "depth.txt").write_text("1.0 depth/a.png\n"), r"no colour image of rgb.txt has a depth image of depth.txt within 0.02 s"),
    ],
)
def test_bad_list_files_stop_the_run_naming_file_and_line(tmp_path, edit, message):
    root = _seq(tmp_path)
    edit(root)
    with pytest.raises(DatasetError, match=message):
        TumRgbdDataset(root)


def test_an_unknown_folder_name_without_intrinsics_says_to_pass_them(tmp_path):
    with pytest.raises(DatasetError, match=r"names no Freiburg camera .* pass --intrinsics FX FY CX CY \(e.g. the ROS default 525 525 319.5 239.5\)"):
        TumRgbdDataset(_seq(tmp_path, "my_kitchen"))


def test_missing_or_wrong_images_are_skipped_frames_naming_the_file(tmp_path):
    root = _seq(tmp_path)
    rgb = sorted((root / "rgb").iterdir())
    depth = sorted((root / "depth").iterdir())
    rgb[2].unlink()
    cv2.imwrite(str(depth[3]), np.zeros((H // 2, W), np.uint16))  # not the first pair: that one sets the image size
    cv2.imwrite(str(depth[4]), np.zeros((H, W), np.uint8))
    frames = list(TumRgbdDataset(root))
    skipped = {f.index: f.reason for f in frames if isinstance(f, SkippedFrame)}
    assert skipped.keys() == {2, 3, 4}
    assert skipped[2] == f"rgb/{rgb[2].name} is missing"
    assert skipped[3].startswith(f"depth/{depth[3].name} is 64x24, expected a 64x48 single-channel image")
    assert "expected a 16-bit depth PNG" in skipped[4]
    assert frames[0].depth[0, 0] == pytest.approx(1.5)  # 7500 / 5000 per metre


def test_odometry_and_objects_options_are_checked(tmp_path):
    root = _seq(tmp_path)
    stamps = [float(ln.split()[0]) for ln in (root / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    write_tum(tmp_path / "odo.txt", np.array(stamps[:2] + stamps[3:]), np.stack([np.eye(4)] * 4))  # none for frame 2
    ds = TumRgbdDataset(root, TumRgbdOptions(odometry=tmp_path / "odo.txt"))
    frames = list(ds)
    assert ds.has_odometry and isinstance(frames[2], SkippedFrame) and "no pose in" in frames[2].reason and "odo.txt" in frames[2].reason
    assert all(f.odometry_pose is not None for f in frames if not isinstance(f, SkippedFrame))
    write_tum(tmp_path / "other.txt", np.arange(4.0), np.stack([np.eye(4)] * 4))
    with pytest.raises(DatasetError, match=r"other.txt: none of its 4 stamps .* must be stamped with the sequence's rgb.txt stamps"):
        TumRgbdDataset(root, TumRgbdOptions(odometry=tmp_path / "other.txt"))
    with pytest.raises(DatasetError, match=r"--boxes .*b.csv: boxes need the objects' models \(--models DIR\)"):
        TumRgbdDataset(root, TumRgbdOptions(boxes=tmp_path / "b.csv"))


def test_the_command_line_takes_the_formats_options(tmp_path):
    from workbench.core.options import SpecError
    from workbench.run.cli import build_parser, spec_from_args

    root = _seq(tmp_path)
    argv = [str(root), "--intrinsics", "517.3", "516.5", "318.6", "255.3", "--odometry", "o.txt", "--sync-tolerance", "0.01", "--models", "m"]
    s = spec_from_args(build_parser().parse_args(argv))
    assert s.dataset.format == "tum-rgbd"
    assert s.dataset.format_options == TumRgbdOptions(
        models=Path("m"), intrinsics=(517.3, 516.5, 318.6, 255.3), odometry=Path("o.txt"), sync_tolerance=0.01
    )
    with pytest.raises(SpecError, match="--intrinsics is for --format tum-rgbd, not this dataset, of format synthetic"):
        spec_from_args(build_parser().parse_args(["synthetic", "--intrinsics", "1", "2", "3", "4"]))
    from workbench.run.spec import validate

    with pytest.raises(SpecError, match="--sync-tolerance 0.0: the stamp tolerance must be above 0"):
        validate(spec_from_args(build_parser().parse_args([str(root), "--sync-tolerance", "0"])))
