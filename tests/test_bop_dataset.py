"""The BOP format: real YCB-Video frames and the built-in scene written as BOP datasets (mm) and read
back, symmetries through models_info.json, results CSVs through the BOP front end, bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from incli import call

from workbench.core.geometry import make_pose, rotation_about
from workbench.core.records import CameraIntrinsics, Frame, PoseHypotheses, SkippedFrame
from workbench.datasets.base import DatasetError
from workbench.datasets.bop.dataset import BopDataset, is_bop_root, symmetry_from_info
from workbench.datasets.bop.export import write_bop_dataset
from workbench.datasets.bop.inout import (
    NO_BOX,
    BopCamera,
    BopGt,
    BopGtInfo,
    BopModelInfo,
    load_json,
    read_camera,
    read_model_ply,
    read_models_info,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    save_json,
    write_camera,
    write_model_ply,
    write_models_info,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from workbench.datasets.bop.results import (
    RESULT_COLUMNS,
    RESULTS_HEADER,
    BopResultsError,
    BopResultsStream,
    bop_obj_ids,
    bop_result_rows,
    is_bop_results_file,
    read_bop_results,
    write_bop_results,
)
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.datasets.ycbv import YcbvDataset
from workbench.frontends.bop import BopResultsFrontend

ROOT = Path(__file__).resolve().parents[1]
POSE_TOL = 1e-9  # poses go through JSON as full-precision floats: only mm <-> m rounding
GEN_FRAMES = 4


def _label_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def _frames(ds) -> list[Frame]:
    items = list(ds)
    assert all(isinstance(f, Frame) for f in items), [str(f) for f in items if isinstance(f, SkippedFrame)]
    return items


def _check_frames(src: list[Frame], got: list[Frame], classes: list[str], depth_tol: float) -> None:
    """Poses, intrinsics, depth and masks of the read-back frames against their source."""
    assert [f.image_id for f in got] == [f.image_id for f in src]
    for s, g in zip(src, got):
        K = s.intrinsics
        assert g.intrinsics == K
        assert set(g.gt_object_poses) == set(s.gt_object_poses)
        for name, T in s.gt_object_poses.items():
            assert np.allclose(g.gt_object_poses[name], T, atol=POSE_TOL), (g.source, name)
        assert np.allclose(g.gt_camera_pose, s.gt_camera_pose, atol=POSE_TOL)
        assert g.depth.dtype == np.float32 and g.depth.shape == s.depth.shape
        assert np.array_equal(g.depth > 0, s.depth > 0)
        assert np.abs(g.depth - s.depth).max() <= depth_tol
        for name in s.gt_object_poses:
            mask = s.label == classes.index(name) + 1
            assert np.array_equal(g.mask_visible[name], mask), (g.source, name)
            assert np.array_equal(g.label[mask], s.label[mask])
        for d in g.detections:  # boxes are the visible masks' boxes, visibilities fractions
            assert d.box == _label_box(g.mask_visible[d.object])
            assert 0.0 < d.visibility <= 1.0


# --- (a) real YCB-Video frames as BOP --------------------------------------------------------


def test_real_ycbv_frames_round_trip_through_bop(ycbv_root, tmp_path):
    src_ds = YcbvDataset(ycbv_root, "0050", frames=6)
    report = write_bop_dataset(src_ds, tmp_path, scene=50)
    assert report.images == 6 and not report.skipped and report.odometry is None
    assert is_bop_root(tmp_path)
    ds = BopDataset(tmp_path, 50)
    src, got = _frames(src_ds), _frames(ds)
    assert ds.classes == src_ds.classes  # classes.txt: YCB-Video class i == obj_id i
    assert bop_obj_ids(ds) == bop_obj_ids(src_ds) and ds.obj_ids["002_master_chef_can"] == 1
    assert ds.intrinsics == src_ds.intrinsics
    # YCB-Video's depth is 1/10000 m = 0.1 mm: the writer picks depth_scale 0.1, so depth is exact
    cam = json.loads((tmp_path / "test/000050/scene_camera.json").read_text())
    assert {c["depth_scale"] for c in cam.values()} == {0.1}
    _check_frames(src, got, src_ds.classes, depth_tol=1e-6)
    for s, g in zip(src, got):
        assert [d.object for d in g.detections] == [d.object for d in s.detections]
        for ds_, dg in zip(s.detections, g.detections):  # BOP's box is the visible part's: inside -box.txt's
            (x1, y1, x2, y2), (u1, v1, u2, v2) = ds_.box, dg.box
            assert u1 >= x1 - 3 and v1 >= y1 - 3 and u2 <= x2 + 3 and v2 <= y2 + 3, (g.source, dg.object, ds_.box, dg.box)
    # the files are in mm
    gt = json.loads((tmp_path / "test/000050/scene_gt.json").read_text())
    first = gt[str(src[0].image_id)][0]
    name = ds.obj_names[first["obj_id"]]
    assert np.allclose(first["cam_t_m2c"], src[0].gt_object_poses[name][:3, 3] * 1000)
    assert np.allclose(first["cam_R_m2c"], src[0].gt_object_poses[name][:3, :3].reshape(-1))
    for name, m in ds.models.items():  # the dataset's own models: YCB-Video's meshes, written with their print
        sm = src_ds.models[name]
        raw = trimesh.load(tmp_path / "models" / f"obj_{ds.obj_ids[name]:06d}.ply", process=False)
        assert sm.mesh is not None and m.mesh is not None
        assert np.allclose(np.asarray(raw.vertices), np.asarray(sm.mesh.vertices) * 1000, atol=1e-3)
        assert (m.appearance is not None) == (sm.appearance is not None), name
        assert m.diameter == pytest.approx(sm.diameter, rel=0.02) and m.symmetry == sm.symmetry
    assert set(ds.gt_landmarks) == set(src_ds.gt_landmarks)
    for name, T in src_ds.gt_landmarks.items():
        assert np.allclose(ds.gt_landmarks[name], T, atol=1e-6)


# --- (b) generate --format bop -------------------------------------------------------------


@pytest.fixture(scope="module")
def generated_bop(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bop") / "synthetic"
    p = subprocess.run(
        [sys.executable, "-m", "workbench.generate", "synthetic", "--format", "bop", "--frames", str(GEN_FRAMES), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert "--scene 0" in p.stdout
    return out


def test_generated_bop_dataset_reads_back(generated_bop):
    src_ds = SyntheticDataset(SyntheticConfig(frames=GEN_FRAMES, seed=0))
    ds = BopDataset(generated_bop, 0, odometry=generated_bop / "trajectories/odometry/000000.txt")
    src, got = _frames(src_ds), _frames(ds)
    assert len(ds) == GEN_FRAMES and ds.has_odometry and ds.classes == src_ds.classes
    # the scene is metres across: 0.1 mm units would overflow uint16, so 1 mm (quantisation 0.5 mm)
    assert {c["depth_scale"] for c in json.loads((generated_bop / "test/000000/scene_camera.json").read_text()).values()} == {1.0}
    _check_frames(src, got, src_ds.classes, depth_tol=0.5e-3 + 1e-6)
    for s, g in zip(src, got):
        assert np.allclose(g.odometry_pose, s.odometry_pose, atol=1e-6)
        assert g.timestamp == pytest.approx(s.timestamp)
        for d in s.detections:  # the source's boxes and visibilities survive
            dg = g.detection(d.object)
            assert dg is not None and dg.box == d.box and dg.visibility == pytest.approx(d.visibility)
    for name, T in src_ds.gt_landmarks.items():
        assert np.allclose(ds.gt_landmarks[name], T, atol=1e-9)
    for name, m in ds.models.items():
        sm = src_ds.models[name]
        assert np.allclose(m.mesh.vertices, sm.mesh.vertices, atol=1e-6)  # metres
        assert np.array_equal(m.mesh.faces, sm.mesh.faces)
        assert np.allclose(m.points, sm.points, atol=1e-6)  # models_eval: the metrics' points
        assert m.diameter == pytest.approx(sm.diameter)
        s, g = sm.symmetry, m.symmetry
        assert (g.axis, g.discrete, g.discrete_offsets, g.adds) == (s.axis, s.discrete, s.discrete_offsets, s.adds), name
        assert (g.feature is None) == (s.feature is None)
        if s.feature is not None:  # the mug's handle: not in BOP, found again from the points
            assert np.dot(g.feature, s.feature) > 0.999
        raw = trimesh.load(generated_bop / "models" / f"obj_{ds.obj_ids[name]:06d}.ply", process=False)
        assert np.allclose(raw.vertices, sm.mesh.vertices * 1000, atol=1e-3)  # mm on disk
    info = json.loads((generated_bop / "models/models_info.json").read_text())
    box = info[str(ds.obj_ids["box"])]
    assert len(box["symmetries_discrete"]) == 3 and all(len(s) == 16 for s in box["symmetries_discrete"])
    assert info[str(ds.obj_ids["can"])]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert info[str(ds.obj_ids["box"])]["diameter"] == pytest.approx(src_ds.models["box"].diameter * 1000)


def test_discrete_symmetry_offsets_are_mm_on_disk(tmp_path):
    T = make_pose(rotation_about([0, 0, 1], np.pi), [0.01, -0.02, 0.0])
    write_models_info(tmp_path / "models_info.json", {7: BopModelInfo(diameter=0.1, symmetries_discrete=[T])})
    raw = json.loads((tmp_path / "models_info.json").read_text())["7"]
    assert raw["diameter"] == pytest.approx(100.0)
    assert np.allclose(np.reshape(raw["symmetries_discrete"][0], (4, 4))[:3, 3], [10.0, -20.0, 0.0])
    sym = symmetry_from_info(read_models_info(tmp_path / "models_info.json")[7], "test")
    assert np.allclose(sym.discrete_transforms()[0], T, atol=1e-12)
    assert np.allclose(sym.discrete_offsets, [[0.01, -0.02, 0.0]])


# --- (c) results CSV through the BOP front end ---------------------------------------------


def _pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(rotation_about(rng.normal(size=3), rng.uniform(0, np.pi)), rng.normal(0, 0.3, 3) + [0, 0, 1.5])


def test_results_csv_round_trips_through_the_frontend(tmp_path):
    rng = np.random.default_rng(0)
    obj_ids = {"mug": 1, "can": 2, "box": 3}
    mug = PoseHypotheses("mug", np.stack([_pose(rng) for _ in range(5)]), [0.1, 0.4, 0.2, 0.25, 0.05])
    can = PoseHypotheses("can", np.stack([_pose(rng) for _ in range(2)]))
    rows = bop_result_rows(7, 12, [mug, can], obj_ids) + bop_result_rows(7, 13, [can], obj_ids) + bop_result_rows(8, 12, [mug], obj_ids)
    path = tmp_path / "method_ycbv-test.csv"
    write_bop_results(path, rows)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 1 + 5 + 2 + 2 + 5
    first = lines[1].split(",")
    assert np.allclose([float(v) for v in first[5].split()], mug.poses[0][:3, 3] * 1000) and first[6] == "-1"  # t in mm
    R_bad = "1 0 0 0 1 0 0 0 2"
    good_R = " ".join(map(str, np.eye(3).reshape(-1)))
    with open(path, "a") as f:
        f.write(f"7,12,1,0.9,{good_R},nan 0 1000,-1\n")  # NaN
        f.write(f"7,12,1,0.9,{R_bad},0 0 1000,-1\n")  # not a rotation
        f.write(f"7,12,1,0.9,{good_R},0 0,-1\n")  # 2 translation values
        f.write("7,12,1,0.9\n")  # fields missing
        f.write(f"7,12,99,0.9,{good_R},0 0 1000,-1\n")  # unknown object
    fe = BopResultsFrontend(path, {i: n for n, i in obj_ids.items()}, scene_id=7, n=3)
    assert fe.counts == {
        "rows": 19,
        "dropped_bad_fields": 2,
        "dropped_nan": 1,
        "dropped_not_rotation": 1,
        "other_scene": 5,
        "dropped_unknown_object": 1,
        "beyond_top_n": 2,
        "raised_score": 0,
    }
    hyps = {h.object: h for h in fe(Frame(index=0, image_id=12))}
    top = np.argsort(-mug.weights)[:3]  # the top 3 by score, best first, weights renormalised
    assert np.allclose(hyps["mug"].poses, mug.poses[top], atol=1e-12)
    assert np.allclose(hyps["mug"].weights, mug.weights[top] / mug.weights[top].sum())
    assert np.allclose(hyps["can"].poses, can.poses, atol=1e-12) and np.allclose(hyps["can"].weights, [0.5, 0.5])
    assert [h.object for h in fe(Frame(index=5, image_id=13))] == ["can"]
    assert fe(Frame(index=12, image_id=99)) == []  # keyed on image_id, not the run's position
    assert fe.name == "bop" and "scene 7" in str(fe) and fe.describe()["counts"] == fe.counts
    # written again from the front end's hypotheses: the same rows
    again = tmp_path / "again.csv"
    write_bop_results(again, bop_result_rows(7, 12, fe(Frame(index=0, image_id=12)), obj_ids))
    fe2 = BopResultsFrontend(again, {i: n for n, i in obj_ids.items()}, scene_id=7, n=3)
    for h, h2 in zip(fe(Frame(index=0, image_id=12)), fe2(Frame(index=0, image_id=12))):
        assert h.object == h2.object and np.allclose(h.poses, h2.poses, atol=1e-12) and np.allclose(h.weights, h2.weights)


def test_scores_that_are_not_positive_still_give_positive_weights(tmp_path):
    R = " ".join(map(str, np.eye(3).reshape(-1)))
    path = tmp_path / "r.csv"
    path.write_text(
        "".join(f"0,1,{o},{s},{R},0 0 {1000 + k},-1\n" for k, (o, s) in enumerate([(1, 0.8), (1, 0.0), (2, -1.0), (2, 0.0)]))
    )  # no header
    fe = BopResultsFrontend(path, {1: "mug", 2: "can"}, scene_id=0)
    hyps = {h.object: h for h in fe(Frame(index=0, image_id=1))}
    assert np.all(hyps["mug"].weights > 0) and hyps["mug"].weights[0] > 0.999
    assert hyps["can"].weights is None  # no positive score: equal weights
    assert fe.counts["raised_score"] == 1


def test_results_file_errors_name_the_file(tmp_path):
    with pytest.raises(BopResultsError, match="missing.csv"):
        BopResultsFrontend(tmp_path / "missing.csv", {1: "mug"}, 0)
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,R,t\n")
    with pytest.raises(BopResultsError, match=r"bad\.csv.*score"):
        BopResultsFrontend(bad, {1: "mug"}, 0)


# --- (d) bad input ---------------------------------------------------------------------------


def test_corrupt_scene_gt_names_the_file(generated_bop, tmp_path):
    root = tmp_path / "bop"
    shutil.copytree(generated_bop, root)
    path = root / "test/000000/scene_gt.json"
    path.write_text(path.read_text()[:200])
    with pytest.raises(DatasetError, match=r"scene_gt\.json"):
        BopDataset(root, 0)
    path.write_text(json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 3], "cam_t_m2c": [0, 0, 1000]}]}))
    with pytest.raises(DatasetError, match=r"scene_gt\.json: image 0, instance 0: 'cam_R_m2c' is not a rotation"):
        BopDataset(root, 0)


def test_missing_or_corrupt_images_are_skipped_and_named(generated_bop, tmp_path):
    root = tmp_path / "bop"
    shutil.copytree(generated_bop, root)
    (root / "test/000000/rgb/000001.png").unlink()
    (root / "test/000000/depth/000002.png").write_bytes(b"\x89PNG broken")
    items = list(BopDataset(root, 0))
    skipped = [f for f in items if isinstance(f, SkippedFrame)]
    assert len(items) == GEN_FRAMES and [s.index for s in skipped] == [1, 2]
    assert "rgb/000001.png is missing" in skipped[0].reason
    assert "depth/000002.png" in skipped[1].reason and "000002" in skipped[1].source
    with pytest.raises(DatasetError, match="scene 5 of split 'test' not found"):
        BopDataset(root, 5)


def test_add_s_is_decided_once_from_the_models_symmetry_for_bop_named_objects(generated_bop, tmp_path):
    """Objects named obj_XXXXXX (no classes.txt) are symmetric only by models_info.json: the
    tables, evaluate and failures all score those with ADD-S (evaluate once decided by name and
    scored them with ADD)."""
    import shutil

    import polars as pl

    from workbench.analysis.evaluate import evaluate
    from workbench.core.metrics import auc

    root = tmp_path / "bop"
    shutil.copytree(generated_bop, root)
    (root / "classes.txt").unlink()
    from workbench import process

    p = call(
        process.main,
        root,
        "--scene",
        "0",
        "--odometry",
        root / "trajectories/odometry/000000.txt",
        "--frontend",
        "simulated",
        "--out",
        tmp_path,
        "--name",
        "r",
        "--backend",
        "max-mixture",
        "--no-record",
        "--no-plots",
    )
    assert p.returncode == 0, p.stderr[-2000:]
    ds = BopDataset(root, 0)
    want = sorted(n for n, m in ds.models.items() if m.symmetry.adds)
    assert want and all(n.startswith("obj_") for n in want)  # by name, none of these would be ADD-S
    run = tmp_path / "r"
    ann = pl.read_parquet(run / "annotations.parquet")
    assert sorted(ann.filter(pl.col("adds"))["object"].unique().to_list()) == want
    r = evaluate(run, threshold=0.5)
    assert r["symmetric_classes_for_add_s"] == want
    best = pl.read_parquet(run / "hypotheses.parquet").group_by("frame", "object").agg(pl.col("add_s_m").min(), pl.col("add_m").min())
    for name in want:
        b = best.filter(pl.col("object") == name)
        assert r["add_s_auc"][name] == pytest.approx(auc(b["add_s_m"].to_numpy(), 0.5))
    assert any(r["add_s_auc"][n] != pytest.approx(r["add_auc"][n]) for n in want)  # ADD-S is not ADD for them
    # failures: adds_ok_m below 0 lists every kept branch in `far`, with the error it is scored by
    from workbench.analysis.failures import find_failures

    far = find_failures(run, "max-mixture", adds_ok_m=-1.0).far
    hyp = pl.read_parquet(run / "hypotheses.parquet").select("frame", "object", "hypothesis", "adds_m", "add_m")
    kept = far.join(hyp, on=["frame", "object", "hypothesis"])
    sym = kept.filter(pl.col("object").is_in(want))
    assert kept.height == far.height and sym["object"].n_unique() == len(want)
    assert (sym["chosen_add_s_m"] - sym["adds_m"]).abs().max() < 1e-12 and (sym["chosen_add_s_m"] - sym["add_m"]).abs().max() > 1e-3  # ADD-S, not ADD


# --- (e) inout: each file format's save then load ------------------------------------------


def test_inout_save_then_load_gives_the_records_back(tmp_path):
    rng = np.random.default_rng(3)
    K = CameraIntrinsics(600.5, 601.25, 320.1, 240.2, 640, 480)
    write_camera(tmp_path / "camera.json", K, 0.1)
    assert read_camera(tmp_path / "camera.json") == (K, 0.1)

    cams = {7: BopCamera(K.K, 0.1, _pose(rng)), 0: BopCamera(K.K, None)}
    write_scene_camera(tmp_path / "scene_camera.json", cams)
    got = read_scene_camera(tmp_path / "scene_camera.json")
    assert list(got) == [0, 7]  # image ids in numeric order, as the toolkit writes them
    assert got[0].depth_scale is None and got[0].T_cw is None and np.array_equal(got[0].K, K.K)
    assert got[7].depth_scale == 0.1 and np.allclose(got[7].T_cw, cams[7].T_cw, atol=POSE_TOL)

    gt = {0: [BopGt(1, _pose(rng)), BopGt(3, _pose(rng))], 10: []}
    write_scene_gt(tmp_path / "scene_gt.json", gt)
    got_gt = read_scene_gt(tmp_path / "scene_gt.json")
    assert [[g.obj_id for g in v] for v in got_gt.values()] == [[1, 3], []]
    assert all(np.allclose(a.T_co, b.T_co, atol=POSE_TOL) for a, b in zip(got_gt[0], gt[0]))

    info = {0: [BopGtInfo((1, 2, 30, 40), (3, 4, 10, 12), 1000, 900, 800, 0.8), BopGtInfo(NO_BOX, NO_BOX, 0, 0, 0, 0.0)]}
    write_scene_gt_info(tmp_path / "scene_gt_info.json", info)
    assert read_scene_gt_info(tmp_path / "scene_gt_info.json") == info

    sym = make_pose(rotation_about([0, 0, 1], np.pi), [0.01, 0.0, 0.0])
    models = {
        2: BopModelInfo(
            0.2, np.array([-0.05, -0.05, 0.0]), np.array([0.1, 0.1, 0.2]), [sym], [(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.001, 0.0]))]
        )
    }
    write_models_info(tmp_path / "models_info.json", models)
    m = read_models_info(tmp_path / "models_info.json")[2]
    assert m.diameter == pytest.approx(0.2) and np.allclose(m.min_xyz, models[2].min_xyz) and np.allclose(m.size_xyz, models[2].size_xyz)
    assert np.allclose(m.symmetries_discrete[0], sym, atol=1e-12)
    assert np.allclose(m.symmetries_continuous[0][0], [0, 0, 1]) and np.allclose(m.symmetries_continuous[0][1], [0, 0.001, 0])

    box = trimesh.creation.box((0.1, 0.2, 0.3))
    verts = write_model_ply(tmp_path / "obj_000001.ply", np.asarray(box.vertices), box)
    v, mesh, *_ = read_model_ply(tmp_path / "obj_000001.ply")
    assert np.allclose(v, verts, atol=1e-9) and np.array_equal(mesh.faces, box.faces)
    points = rng.normal(0, 0.05, (20, 3))
    write_model_ply(tmp_path / "obj_000002.ply", points)
    v, mesh, *_ = read_model_ply(tmp_path / "obj_000002.ply")
    assert mesh is None and np.allclose(v, points, atol=1e-9)

    save_json(tmp_path / "any.json", {10: {"b": 1, "a": [1.5]}, 2: {}})
    assert (tmp_path / "any.json").read_text() == '{\n  "2": {},\n  "10": {"a": [1.5], "b": 1}\n}'  # one entry per line
    assert load_json(tmp_path / "any.json") == {"2": {}, "10": {"a": [1.5], "b": 1}}


@pytest.mark.parametrize("read", [read_camera, read_scene_camera, read_scene_gt, read_scene_gt_info, read_models_info, load_json])
def test_inout_malformed_json_names_the_file(tmp_path, read):
    path = tmp_path / "damaged.json"
    path.write_text('{"0": [{"obj_id": 1,')
    with pytest.raises(DatasetError, match=r"damaged\.json: not valid JSON"):
        read(path)


def test_inout_errors_name_the_image_instance_or_object(tmp_path):
    path = tmp_path / "scene_camera.json"
    path.write_text('{"3": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0]}}')
    with pytest.raises(DatasetError, match=r"scene_camera\.json: image 3: 'cam_K' must be a list of 9 numbers"):
        read_scene_camera(path)
    path = tmp_path / "scene_gt_info.json"
    path.write_text('{"0": [{"bbox_visib": [0, 0, 1, 1], "visib_fract": 2}]}')
    with pytest.raises(DatasetError, match=r"scene_gt_info\.json: image 0, instance 0: 'visib_fract' must lie in 0\.\.1"):
        read_scene_gt_info(path)
    path = tmp_path / "models_info.json"
    path.write_text('{"5": {"diameter": -1}}')
    with pytest.raises(DatasetError, match=r"models_info\.json: object 5: 'diameter' must be > 0"):
        read_models_info(path)
    path = tmp_path / "obj_000001.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")
    with pytest.raises(DatasetError, match=r"obj_000001\.ply"):
        read_model_ply(path)


def test_results_header_is_written_and_recognised_once(tmp_path):
    rows = bop_result_rows(0, 1, [PoseHypotheses("mug", np.eye(4)[None])], {"mug": 1})
    write_bop_results(tmp_path / "a.csv", rows + rows)
    stream = BopResultsStream(tmp_path / "b.csv")
    stream.add(rows)  # frame by frame: the header once, before the first frame's rows
    stream.add([])
    stream.add(rows)
    stream.close()
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    lines = (tmp_path / "a.csv").read_text().splitlines()
    assert lines[0] == RESULTS_HEADER == ",".join(RESULT_COLUMNS) and lines.count(RESULTS_HEADER) == 1 and len(lines) == 3
    assert is_bop_results_file(tmp_path / "a.csv")
    (tmp_path / "c.csv").write_text("\n".join(lines[1:]) + "\n")  # no header: readable, not recognised
    assert read_bop_results(tmp_path / "c.csv")[1]["rows"] == 2 and not is_bop_results_file(tmp_path / "c.csv")
    assert not is_bop_results_file(tmp_path / "missing.csv")
