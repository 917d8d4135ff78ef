"""Robot recordings (workbench.datasets.bag, bag_writer, frontends.bag): the built-in scene written
as a ROS 2 MCAP bag and a ROS 1 bag reads back as the same frames, runs as the built-in scene runs,
and every bad input is a one-line error naming the file or a counted skip."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from incli import call

from workbench.core.records import Frame, SkippedFrame
from workbench.datasets import BagOptions, DatasetError, DatasetOptions, open_dataset
from workbench.datasets.bag_writer import CAMERA_FRAME, TOPICS, _image_messages, _Out, write_bag, write_models
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig

FRAMES = 12
SIGMAS = (0.0025, 0.01)  # the built-in scene's odometry noise: hypot(0.002, 0.0015) rad, 0.01 m


@pytest.fixture(scope="module")
def scene():
    ds = SyntheticDataset(SyntheticConfig(frames=FRAMES))
    return ds, list(ds)


@pytest.fixture(scope="module")
def bags(scene, tmp_path_factory):
    """The scene as an MCAP ROS 2 bag, a ROS 1 bag and a .db3 ROS 2 bag, with the simulator's
    hypotheses as a Detection3DArray topic, and the models folder."""
    ds, frames = scene
    root = tmp_path_factory.mktemp("bags")
    write_models(ds.models, root / "models")
    sim = SimulatedFrontend(ds.models, SimulatorConfig(seed=0))
    out = {"models": root / "models"}
    for fmt, name in (("mcap", "synthetic"), ("rosbag1", "synthetic.bag"), ("sqlite3", "synthetic-db3")):
        out[fmt] = write_bag(root / name, frames, ds.intrinsics, fmt, landmarks=ds.gt_landmarks, hypotheses=sim)
    return out


def _open(path, models, **kw):
    own = BagOptions(models=models, groundtruth_frame=kw.pop("groundtruth_frame", "camera_gt"), odometry_sigmas=SIGMAS, **kw)
    return open_dataset(str(path), format_options=own)


def test_mcap_rosbag1_and_db3_read_back_the_same_frames(scene, bags):
    ref, ref_frames = scene
    mcap = bags["mcap"]
    for path in (mcap, mcap / "synthetic.mcap", bags["rosbag1"], bags["sqlite3"]):
        ds = _open(path, bags["models"])
        frames = list(ds)
        assert len(ds) == len(frames) == FRAMES and all(isinstance(f, Frame) for f in frames), path
        assert ds.intrinsics == ref.intrinsics and ds.has_odometry and ds.odometry_source == "bag topic /odom"
        assert sorted(ds.classes) == sorted(ref.classes) and ds.default_frontend == "bag-hypotheses"
        assert frames[0].warnings == []  # every colour message paired, nothing damaged
        for a, f in zip(ref_frames, frames):
            assert f.timestamp == a.timestamp and f.image_id == round(a.timestamp * 1e9)  # the stamp, in s and in integer ns
            assert np.array_equal(f.rgb, a.rgb) and f.rgb.flags.writeable
            assert np.array_equal(f.depth, a.depth)  # 32FC1 metres: exact
            assert np.allclose(f.odometry_pose, a.odometry_pose, atol=1e-12)
            assert np.allclose(f.gt_camera_pose, a.gt_camera_pose, atol=1e-12)
            assert set(f.gt_object_poses) == set(a.gt_object_poses)
            assert all(np.allclose(f.gt_object_poses[n], T, atol=1e-9) for n, T in a.gt_object_poses.items())
            assert [(d.object, d.box) for d in f.detections] == [(d.object, d.box) for d in a.detections]
        assert all(np.allclose(ds.gt_landmarks[n], T, atol=1e-12) for n, T in ref.gt_landmarks.items())


def test_without_ground_truth_the_frames_have_none(bags):
    ds = _open(bags["mcap"], bags["models"], groundtruth_frame=None)
    frames = list(ds)
    assert len(frames) == FRAMES and all(f.gt_camera_pose is None and f.gt_object_poses == {} for f in frames) and ds.gt_landmarks == {}
    assert all(f.odometry_pose is not None and f.rgb is not None for f in frames)
    # no images asked for: the same frames without reading them
    lean = open_dataset(str(bags["rosbag1"]), DatasetOptions(images=False), format_options=BagOptions(models=bags["models"]))
    assert [f.image_id for f in lean] == [f.image_id for f in frames] and all(f.rgb is None and f.depth is None for f in lean)


@pytest.mark.parametrize(
    "color, depth, bound_m",
    [
        ("bgr8", "16UC1", 0.0005),
        ("png", "16UC1; compressedDepth png", 0.0005),
        ("jpeg", "32FC1; compressedDepth png", None),
    ],
)
def test_other_encodings_read_back_within_their_bounds(scene, tmp_path, color, depth, bound_m):
    ref, frames = scene
    path = write_bag(tmp_path / "b", frames[:3], ref.intrinsics, "mcap", color=color, depth=depth)
    back = list(_open(path, None, groundtruth_frame=None))
    assert len(back) == 3
    for a, f in zip(frames, back):
        if color == "jpeg":
            assert np.abs(f.rgb.astype(int) - a.rgb).mean() < 3.0
        else:
            assert np.array_equal(f.rgb, a.rgb)
        err = np.abs(f.depth - a.depth)
        if bound_m is not None:  # millimetres: rounded to the nearest (and float32's rounding of metres)
            assert np.all(err <= bound_m + 2e-7 * a.depth + 1e-9)
        else:  # compressed_depth_image_transport's inverse depth: a step of d^2 / A (A = 100 * 101), 0 beyond 10 m
            near = (a.depth > 0) & (a.depth < 9.9)
            assert np.all(err[near] <= a.depth[near] ** 2 / 10100 * 1.01 + 1e-6) and np.all(f.depth[a.depth >= 10] == 0)


def test_distortion_is_undistorted_images_and_boxes_alike(scene, tmp_path):
    ref, frames = scene
    D = np.array([0.05, -0.02, 0.001, 0.0005, 0.0])
    path = write_bag(tmp_path / "d", frames[:2], ref.intrinsics, "rosbag1", distortion=("plumb_bob", D))
    back = list(_open(path, None, groundtruth_frame=None))
    K = ref.intrinsics.K
    maps = cv2.initUndistortRectifyMap(K, D, None, K, (640, 480), cv2.CV_16SC2)
    assert np.array_equal(back[0].rgb, cv2.remap(frames[0].rgb, *maps, cv2.INTER_LINEAR))
    assert np.array_equal(back[0].depth, cv2.remap(frames[0].depth, *maps, cv2.INTER_NEAREST))
    assert path.name == "d.bag"
    ds = _open(path, None, groundtruth_frame=None)
    from workbench.datasets.bag import Undistort

    want = Undistort(K, D, (640, 480))
    assert ds.undistort is not None and np.allclose(ds.undistort.maps[0], want.maps[0])
    box = frames[0].detections[0].box
    moved = want.box(box)  # the bounds of the box's outline, undistorted
    outline = np.array([[box[0], box[1]], [box[2], box[1]], [box[0], box[3]], [box[2], box[3]]], dtype=np.float64).reshape(-1, 1, 2)
    corners = cv2.undistortPoints(outline, K, D, P=K).reshape(-1, 2)
    assert moved != box and np.all(np.abs(np.array(moved) - np.r_[corners.min(0), corners.max(0)]) < 3.0)
    fish = write_bag(tmp_path / "f", frames[:2], ref.intrinsics, "mcap", distortion=("equidistant", D[:4]))
    with pytest.raises(DatasetError, match="distortion model 'equidistant' with 4 coefficients: cannot undistort it"):
        _open(fish, None)


def _run(dataset, frontend, **kw):
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    return run(RunSpec(dataset, frontend, backends=kw.pop("backends", ("max-mixture",)), seed=0, output=kw.pop("output", OutputSpec.none()), **kw))


def test_a_bag_runs_as_the_built_in_scene_runs(scene, bags):
    from workbench.run.spec import DatasetSpec, RunSpec, resolve

    ref, ref_frames = scene
    base = _run(ref, "simulated")
    bag = DatasetSpec(str(bags["mcap"]), format_options=BagOptions(models=bags["models"], groundtruth_frame="camera_gt", odometry_sigmas=SIGMAS))
    assert resolve(RunSpec(bag)).frontend == "bag-hypotheses"  # the bag's own hypotheses by default
    for frontend in ("simulated", None):  # the simulator on the bag's ground truth; the bag's Detection3DArray (the simulator's, written)
        res = _run(bag, frontend)
        assert res.summary.frames == base.summary.frames == FRAMES
        assert sorted(res.backends["max-mixture"].landmarks()) == sorted(base.backends["max-mixture"].landmarks())
        ape, ape0 = (
            res.summary.backends["max-mixture"].ape_translation_rmse_m,
            base.summary.backends["max-mixture"].ape_translation_rmse_m,
        )
        assert 0 < ape <= 1.05 * ape0 and ape0 <= 1.05 * ape, (frontend, ape, ape0)
    assert res.summary.frontend == "bag-hypotheses" and res.summary.hypotheses_file["rows"] > 0
    assert {k: v for k, v in res.summary.hypotheses_file.items() if k != "rows"} == dict.fromkeys(
        ("dropped_nan", "dropped_zero_norm", "dropped_unknown_object", "dropped_second_instance", "normalised", "weights_floored"), 0
    )
    # the same hypotheses, object by object: the simulator on the bag's frames, and the bag's own topic
    ds = _open(bags["rosbag1"], bags["models"])
    sim, sim_bag = SimulatedFrontend(ref.models, SimulatorConfig(seed=0)), SimulatedFrontend(ds.models, SimulatorConfig(seed=0))
    from workbench.frontends.bag import make_bag_frontend

    own = make_bag_frontend(ds)
    for a, f in zip(ref_frames, ds):
        want = {h.object: h for h in sim(a)}
        for got in (sim_bag(f), own(f)):
            assert {h.object for h in got} == set(want)
            for h in got:
                assert np.allclose(h.poses, want[h.object].poses, atol=1e-6) and np.allclose(h.weights_or_equal(), want[h.object].weights_or_equal())


def test_file_and_bop_front_ends_key_by_the_stamp(bags, tmp_path):
    from workbench.frontends.builtins import BopResultsOptions, FileOptions
    from workbench.run.spec import DatasetSpec, OutputSpec

    bag = DatasetSpec(str(bags["rosbag1"]), format_options=BagOptions(models=bags["models"], groundtruth_frame="camera_gt", odometry_sigmas=SIGMAS))
    first = _run(bag, "bag-hypotheses", output=OutputSpec.quiet(tmp_path, "own"))
    import polars as pl

    ids = pl.read_parquet(first.folder / "hypotheses.parquet")["image_id"].unique().sort().to_list()
    assert ids[:3] == [0, 100_000_000, 200_000_000]  # the bag's stamps in ns
    ape = first.summary.backends["max-mixture"].ape_translation_rmse_m
    for fe, opts in (("file", FileOptions(first.folder / "hypotheses.parquet")), ("bop", BopResultsOptions(first.folder / "bop_results.csv"))):
        again = _run(bag, fe, frontend_options=opts)
        assert again.summary.backends["max-mixture"].ape_translation_rmse_m == pytest.approx(ape, rel=1e-6), fe


def test_mhpe_runs_on_a_bag_with_boxes_and_models(bags):
    from workbench.frontends.mhpe.options import SHIPPED_WEIGHTS, MhpeOptions
    from workbench.run.spec import DatasetSpec

    bag = DatasetSpec(
        str(bags["mcap"]),
        options=DatasetOptions(frames=3),
        format_options=BagOptions(models=bags["models"], groundtruth_frame="camera_gt", odometry_sigmas=SIGMAS),
    )
    res = _run(bag, "mhpe", frontend_options=MhpeOptions(SHIPPED_WEIGHTS, engine="eager-fp32"))
    assert res.summary.frames == 3 and res.summary.frontend == "mhpe"
    obs = list(res.backends["max-mixture"].observations())
    assert len(obs) >= 9 and {o.mixture.n_hypotheses for o in obs} == {5}  # every box of the three frames: five hypotheses
    assert res.summary.backends["max-mixture"].ape_translation_rmse_m < 0.1


def test_the_command_line_lists_topics_and_runs(bags, tmp_path):
    from workbench import generate, process

    listing = call(process.main, bags["mcap"], "--list-topics")
    assert listing.returncode == 0, listing.stderr
    lines = listing.stdout.splitlines()
    assert lines[0] == f"{bags['mcap']}: 8 topics" and lines[1].split() == ["topic", "type", "messages", "read", "as", "encoding"]
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[2:]}
    assert rows["/camera/color/image_raw"] == ["sensor_msgs/Image", "12", "colour", "rgb8", "640x480"]
    assert rows["/camera/aligned_depth_to_color/image_raw"] == ["sensor_msgs/Image", "12", "depth", "32FC1", "640x480"]
    assert rows["/hypotheses"] == ["vision_msgs/Detection3DArray", "12", "hypotheses"] and rows["/tf_static"] == ["tf2_msgs/TFMessage", "1", "tf"]
    # generate writes what the README says, and process runs it with the command generate prints
    p = call(generate.main, "synthetic", "--format", "rosbag1", "--frames", 3, "--out", tmp_path / "gen")
    assert p.returncode == 0, p.stderr
    command = p.stdout.split("read it with: ")[1].rstrip(")\n").split()[3:]
    assert command[:1] == [str(tmp_path / "gen" / "synthetic.bag")] and (tmp_path / "gen" / "models" / "mug" / "points.xyz").is_file()
    run = call(
        process.main, *command, "--frontend", "simulated", "--backend", "max-mixture", "--no-record", "--no-plots", "--out", tmp_path, "--name", "r"
    )
    assert run.returncode == 0, run.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["frames"] == 3 and s["dataset"] == "bag/synthetic" and s["odometry_source"] == "bag topic /odom"
    wrong = call(process.main, "synthetic", "--color-topic", "/x")
    assert wrong.returncode == 2 and "--color-topic is for --format bag" in wrong.stderr


def test_a_bag_without_ground_truth_runs_and_says_what_it_skipped(bags, tmp_path):
    """A robot's own bag: no --groundtruth-frame. process runs its own hypotheses through the default
    back ends (the oracle left out), writes every output that needs no truth, and says what is
    absent; failures and evaluate work on the run with what they can compute."""
    from workbench import evaluate, failures, process
    from workbench.datasets.tum import read_tum

    args = [bags["mcap"], "--models", bags["models"], "--odometry-sigmas", "0.0025,0.01", "--out", tmp_path, "--no-plots"]
    blind = call(process.main, *args, "--name", "blind")
    assert blind.returncode == 0, blind.stderr
    assert (
        "back end oracle: left out" in blind.stdout
        and "absent: APE t (m), APE R (deg), RPE t (m): bag/synthetic has no ground-truth camera poses" in blind.stdout
    )
    s = json.loads((tmp_path / "blind" / "summary.json").read_text())
    assert s["frontend"] == "bag-hypotheses" and s["frames"] == FRAMES and "oracle" not in s["backends"]
    assert s["ground_truth"]["camera_frames"] == 0 and all(m["ape_translation_rmse_m"] is None for m in s["backends"].values())
    assert (tmp_path / "blind" / "recording.rrd").stat().st_size > 10_000
    truth = call(process.main, *args, "--groundtruth-frame", "camera_gt", "--name", "truth")
    assert truth.returncode == 0, truth.stderr
    _, gt = read_tum(tmp_path / "truth" / "trajectories" / "ground_truth.tum")
    _, a = read_tum(tmp_path / "truth" / "trajectories" / "max-mixture.tum")
    _, b = read_tum(tmp_path / "blind" / "trajectories" / "max-mixture.tum")
    assert np.abs(np.linalg.inv(gt[0]) @ a - b).max() < 1e-4  # the same estimate, in the first camera's frame
    f = call(failures.main, tmp_path / "blind")
    assert f.returncode == 0 and "missed: absent" in f.stdout and "switched: " in f.stdout and "off_map: " in f.stdout, f.stderr
    e = call(evaluate.main, tmp_path / "blind")
    assert e.returncode == 0 and "no accuracy scores" in e.stdout, e.stderr


# --- bad input ------------------------------------------------------------------------------------


def _write(path, frames, K, fmt="mcap", extra=(), received=None):
    """A bag of `frames`' colour / depth / camera info / odometry, plus `extra` (topic, frame -> [(type, msg)] builder);
    `received(frame)`: the bag's time of its messages (default: their header stamp)."""
    from workbench.datasets.bag_writer import _camera_info, _odometry, stamp_ns

    out = _Out(path, fmt)
    try:
        for f in frames:
            t = stamp_ns(f)
            bag_t = t if received is None else received(f)
            out.write(TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo", bag_t, _camera_info(out, t, K))
            for topic, msgtype, msg in _image_messages(out, t, f, "rgb8", "32FC1"):
                out.write(topic, msgtype, bag_t, msg)
            if f.odometry_pose is not None:
                out.write(TOPICS["odometry"], "nav_msgs/msg/Odometry", bag_t, _odometry(out, t, f.odometry_pose))
            for topic, build in extra:
                for msgtype, msg in build(out, t, f):
                    out.write(topic, msgtype, bag_t, msg)
    finally:
        out.close()
    return path


def _image(out, t, rgb=None, depth=None, encoding=None):
    h, w = (rgb if rgb is not None else depth).shape[:2]
    px = rgb if rgb is not None else depth
    enc = encoding or ("rgb8" if rgb is not None else "32FC1")
    return [
        (
            "sensor_msgs/msg/Image",
            out.make(
                "sensor_msgs/msg/Image",
                header=out.header(t, CAMERA_FRAME),
                height=h,
                width=w,
                encoding=enc,
                is_bigendian=0,
                step=px.nbytes // h,
                data=np.ascontiguousarray(px).reshape(-1).view(np.uint8),
            ),
        )
    ]


def test_bad_bags_are_one_line_errors_naming_the_file(scene, tmp_path):
    ref, frames = scene
    K, few = ref.intrinsics, frames[:3]
    no_images = [dataclasses.replace(f, rgb=None, depth=None) for f in few]
    cases = {
        "no image topic": (_write(tmp_path / "a", no_images, K), "no colour image"),
        "two colour topics": (
            _write(tmp_path / "b", few, K, extra=[("/camera2/image", lambda o, t, f: _image(o, t, rgb=f.rgb))]),
            "2 colour image .* topics: /camera/color/image_raw .*; /camera2/image .*: choose one with --color-topic",
        ),
        "mismatched sizes": (
            _write(
                tmp_path / "c",
                [dataclasses.replace(f, depth=None) for f in few],
                K,
                extra=[("/depth", lambda o, t, f: _image(o, t, depth=frames[f.index].depth[::2, ::2].copy()))],
            ),
            "mismatched colour and depth sizes",
        ),
        "unreadable depth": (
            _write(
                tmp_path / "d",
                [dataclasses.replace(f, depth=None) for f in few],
                K,
                extra=[("/depth", lambda o, t, f: _image(o, t, depth=(frames[f.index].depth * 1000).astype(np.int16), encoding="16SC1"))],
            ),
            None,
        ),
    }
    for what, (path, message) in cases.items():
        if message is None:
            continue
        with pytest.raises(DatasetError, match=message) as err:
            _open(path, None)
        assert str(path) in str(err.value) and "\n" not in str(err.value), what
    with pytest.raises(DatasetError, match="--depth-topic /depth: a depth encoding it cannot read \\(16SC1\\)"):
        _open(cases["unreadable depth"][0], None, depth_topic="/depth")
    lone = _open(cases["unreadable depth"][0], None, groundtruth_frame=None)  # not named: no depth, said so
    assert next(iter(lone)).depth is None and "no depth topic" in lone.warnings[0] and "16SC1" in lone.warnings[0]
    with pytest.raises(DatasetError, match="--groundtruth-frame nope: no such tf child frame"):
        _open(cases["two colour topics"][0], None, groundtruth_frame="nope", color_topic="/camera2/image")
    for name, data in (
        ("empty.mcap", b""),
        ("empty.bag", b""),
        ("junk.bag", b"#ROSBAG V2.0\n" + b"\x00" * 50),
        ("junk.mcap", b"\x89MCAP0\r\n" + b"\x01" * 40),
    ):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(DatasetError, match=name):
            _open(tmp_path / name, None)


def test_truncated_bags_and_backwards_stamps_are_counted_skips(scene, tmp_path):
    ref, frames = scene
    stamps = [0.0, 0.1, 0.2, 0.15, 0.3, 0.4]  # the fourth goes backwards
    shifted = [dataclasses.replace(f, timestamp=s) for f, s in zip(frames, stamps)]
    ds = _open(
        _write(tmp_path / "back.bag", shifted, ref.intrinsics, "rosbag1", received=lambda f: f.index * 100_000_000), None, groundtruth_frame=None
    )
    items = list(ds)
    assert [type(i).__name__ for i in items] == ["Frame"] * 3 + ["SkippedFrame"] + ["Frame"] * 2
    assert "stamps going backwards" in items[3].reason and items[3].index == 3
    # depth that misses its colour by more than the tolerance: those frames are left out, counted
    late = _write(
        tmp_path / "late",
        [dataclasses.replace(f, depth=None) for f in frames[:6]],
        ref.intrinsics,
        extra=[("/depth", lambda o, t, f: _image(o, t + (50_000_000 if f.index % 2 else 0), depth=frames[f.index].depth))],
    )
    ds = _open(late, None, groundtruth_frame=None)
    assert (
        len(ds) == 3
        and "3 of 6 colour messages (/camera/color/image_raw) and 3 of 6 depth messages (/depth) have no partner within --sync-tolerance 0.02 s"
        in next(iter(ds)).warnings[0]
    )
    assert len(_open(late, None, groundtruth_frame=None, sync_tolerance=0.06)) == 6
    # cut off: what can be read is read (the rest counted) or the file is refused by name; never another exception
    whole = (write_bag(tmp_path / "whole.bag", frames[:6], ref.intrinsics, "rosbag1")).read_bytes()
    for cut in (len(whole) // 3, len(whole) // 2, len(whole) - 100):
        p = tmp_path / f"cut{cut}.bag"
        p.write_bytes(whole[:cut])
        try:
            got = list(_open(p, None, groundtruth_frame=None))
        except DatasetError as exc:
            assert p.name in str(exc)
        else:
            assert all(isinstance(i, (Frame, SkippedFrame)) for i in got)


def test_a_bags_frames_are_on_a_timestamp_timeline_of_their_stamps(scene, bags, tmp_path):
    """A bag's frames carry wall-clock stamps: the recording puts them on a `timestamp` timeline
    (shown as dates) beside `frame`, where the built-in scene, whose stamps count from zero, has none."""
    import dataclasses

    import polars as pl
    from rerun.chunk import RrdReader

    from workbench.core import entities as E
    from workbench.run.pipeline import run
    from workbench.run.spec import DatasetSpec, OutputSpec, RunSpec

    ref, frames = scene
    epoch = [dataclasses.replace(f, timestamp=1_766_000_000.0 + f.timestamp) for f in frames]  # a robot's clock: seconds since 1970
    path = write_bag(tmp_path / "epoch", epoch, ref.intrinsics, "mcap", landmarks=ref.gt_landmarks)
    bag = DatasetSpec(str(path), format_options=BagOptions(models=bags["models"], groundtruth_frame="camera_gt", odometry_sigmas=SIGMAS))
    stamps = [f.timestamp for f in _open(path, bags["models"])]
    assert min(stamps) > 1e9
    res = run(RunSpec(bag, "simulated", backends=("max-mixture",), output=OutputSpec(tmp_path, "t", plots=False, progress=False)))
    store = RrdReader(str(res.folder / "recording.rrd")).stream().collect()
    errs = pl.from_arrow(store.reader(index="timestamp", contents=E.query(E.errors("camera_translation_m", "max-mixture"))).to_arrow_table())
    got = errs["timestamp"].cast(pl.Int64).to_numpy() / 1e9  # nanoseconds since the epoch
    assert len(got) == len(stamps) and np.allclose(np.sort(got), np.sort(stamps), atol=1e-6)
    built_in = run(
        RunSpec(
            SyntheticDataset(SyntheticConfig(frames=3)),
            "simulated",
            backends=("max-mixture",),
            output=OutputSpec(tmp_path, "s", plots=False, progress=False),
        )
    )
    with pytest.raises(Exception):
        RrdReader(str(built_in.folder / "recording.rrd")).stream().collect().reader(index="timestamp", contents="/**").to_arrow_table()
