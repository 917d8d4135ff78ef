"""The shipped YCB-Video MHPE model on real YCB-Video frames (issue: MHPE on real images).

It was trained on renders of the 21 meshes only (README, "The shipped models"), so every real
frame here is a measurement. Bounds are from benchmarks/mhpe_real.py on the same frames (the
figures in benchmarks/README.md), with a small margin for bf16 / fp32 differences between CPUs.
"""

import json

import numpy as np
import polars as pl
import pytest
import trimesh
from incli import call

from workbench.frontends.mhpe.frontend import SHIPPED_YCBV_WEIGHTS
from workbench.frontends.mhpe.model import read_model_file

# Measured on video 0050's 20 real frames (100 objects; benchmarks/mhpe_real.py, benchmarks/README.md
# "The appearance check"): the model trained on textured renders, its twins chosen by the print:
# best-of-5 ADD-S AUC 88.5, median best ADD(-S) 3.1 cm (ADD: 0050's five objects are not in
# PoseCNN's symmetric list); the combined weight's top is the best for 59 % of the objects (the
# network's own 34 %), log loss of the best 1.29.
MEASURED_ADDS_AUC_0050 = 88.5
MEASURED_MEDIAN_BEST_ADDS_0050 = 0.031
MEASURED_COMBINED_TOP_IS_BEST_0050 = 0.59
MEASURED_COMBINED_LOG_LOSS_0050 = 1.287


def _process(root, tmp_path, name, *extra):
    from workbench import process

    return call(process.main, root, "--out", tmp_path, "--name", name, "--backend", "max-mixture", "--no-record", "--no-plots", *extra)


def test_shipped_ycbv_file_is_small_weights_only_and_carries_its_meshes():
    assert SHIPPED_YCBV_WEIGHTS.stat().st_size <= 50 * 1024 * 1024
    state = read_model_file(SHIPPED_YCBV_WEIGHTS)  # weights-only loading
    cfg = state["model_config"]
    assert cfg["n_hypotheses"] == 5 and len(cfg["classes"]) == 21 and cfg["depth"] and cfg["input"] == "crop"
    assert all(v.dtype.is_floating_point is False or str(v.dtype) == "torch.float16" for k, v in state["model"].items() if k != "diameters")
    assert tuple(state["class_points"].shape) == (21, 512, 3)
    assert state["provenance"]["train_config"]["dataset"].endswith("ycbv") and not state["provenance"]["train_config"]["real_frames"]


def test_ycbv_root_runs_the_shipped_ycbv_model_on_real_frames(tmp_path, ycbv_root):
    """The default front end of a YCB-Video root is MHPE with the shipped model; on video 0050's
    real frames (boxes from -box.txt, real depth) its best-of-5 errors hold the measured level."""
    odo = ycbv_root / "trajectories/orbslam3_odometry/0050.txt"
    p = _process(ycbv_root, tmp_path, "y", "--video", "0050", "--odometry", odo)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "front end: MHPE" in p.stdout and "shipped model" in p.stdout
    summary = json.loads((tmp_path / "y/summary.json").read_text())
    assert summary["frontend"] == "mhpe" and summary["weights"] == str(SHIPPED_YCBV_WEIGHTS) and summary["frontend_model"]["shipped"]
    hyp = pl.read_parquet(tmp_path / "y/hypotheses.parquet")
    assert hyp.select("frame", "object").unique().height == 100  # 20 frames x 5 objects, each with N = 5
    best = hyp.group_by("frame", "object").agg(pl.col("add_s_m").min())["add_s_m"].to_numpy()
    from workbench import evaluate

    e = call(evaluate.main, tmp_path / "y")
    assert e.returncode == 0, e.stderr[-2000:]
    ev = json.loads((tmp_path / "y/evaluation.json").read_text())
    assert ev["threshold_m"] == pytest.approx(0.1)
    assert ev["adds_auc"]["All"] >= MEASURED_ADDS_AUC_0050 - 3.0, ev["adds_auc"]
    assert np.median(best) <= MEASURED_MEDIAN_BEST_ADDS_0050 * 1.15 + 0.002, np.median(best)
    # the weights re-combined with the appearance score (the weights file's fit on renders): every object
    check = summary["models"]["appearance_check"]
    assert check["objects_reweighted"] == 100 and check["twin_margin"] == pytest.approx(0.15)
    scores = ev["calibration"]["by_score"]
    assert set(scores) == {"network", "depth", "appearance", "combined"}
    combined, network = scores["combined"]["all"], scores["network"]["all"]
    assert combined["top_is_best"] >= MEASURED_COMBINED_TOP_IS_BEST_0050 - 0.08, combined
    assert combined["top_is_best"] > network["top_is_best"], (combined, network)
    assert combined["log_loss"] <= MEASURED_COMBINED_LOG_LOSS_0050 + 0.1, combined


def test_bop_copy_with_models_in_other_frames_gives_the_same_poses(tmp_path, ycbv_root):
    """BOP's ycbv models are YCB-Video's moved into other frames: the same real frames written as a
    BOP root whose models are shifted and turned (and the ground truth with them) get MHPE by
    default too, with hypotheses registered into the BOP models' frames: best-of-5 errors equal
    those on the same copy with the models left in YCB-Video's frames, within the registration's
    millimetres (the two copies share BOP's visible boxes, which differ from -box.txt's)."""
    from workbench.core.geometry import inv, make_pose, rotation_about
    from workbench.core.objects import load_mesh_file, symmetry_for
    from workbench.datasets.bop.export import write_bop_dataset
    from workbench.datasets.bop.inout import read_model_ply, read_scene_gt, write_model_ply, write_scene_gt
    from workbench.datasets.ycbv import YcbvDataset

    frames = 4
    same, root = tmp_path / "same", tmp_path / "bop"
    for r in (same, root):
        write_bop_dataset(YcbvDataset(ycbv_root, "0050", frames=frames), r, scene=50)
        names = (r / "classes.txt").read_text().split()
        for ply in (r / "models").glob("obj_*.ply"):  # BOP ships meshes
            mesh = load_mesh_file(ycbv_root / "models" / names[int(ply.stem[4:]) - 1] / "textured_simple.obj")
            write_model_ply(ply, np.asarray(mesh.vertices), mesh)
    offsets = {}
    for k, ply in enumerate(sorted((root / "models").glob("obj_*.ply"))):
        obj = int(ply.stem[4:])
        T = make_pose(rotation_about(np.array([0.0, 0.0, 1.0]), np.pi / 2 * (k % 4)), np.array([0.02, -0.01, 0.03]))  # x_bop = T x_ycb
        offsets[obj] = T
        points = read_model_ply(root / "models_eval" / ply.name)[0]
        write_model_ply(root / "models_eval" / ply.name, points @ T[:3, :3].T + T[:3, 3])
        mesh = read_model_ply(ply)[1]
        moved = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
        write_model_ply(ply, moved, trimesh.Trimesh(vertices=moved, faces=mesh.faces, process=False))
    gt_file = root / "test/000050/scene_gt.json"
    gt = read_scene_gt(gt_file)
    for im, entries in gt.items():
        for g in entries:
            g.T_co = g.T_co @ inv(offsets[g.obj_id])
    write_scene_gt(gt_file, gt)
    # models_info.json keeps its YCB-frame boxes and symmetries: ADD (compared below) needs neither
    # the hypotheses are compared: no odometry, no back ends; the engine choice is tested elsewhere
    a = _process(same, tmp_path, "y", "--scene", "50", "--no-rgbd-odometry", "--mhpe-engine", "eager-fp32")
    b = _process(root, tmp_path, "b", "--scene", "50", "--no-rgbd-odometry", "--mhpe-engine", "eager-fp32")
    assert a.returncode == 0 and b.returncode == 0, (a.stderr[-1500:], b.stderr[-1500:])
    assert "front end: MHPE" in b.stdout
    summary = json.loads((tmp_path / "b/summary.json").read_text())
    assert summary["frontend"] == "mhpe" and len(summary["frontend_model"]["model_offsets"]) == 5
    assert json.loads((tmp_path / "y/summary.json").read_text())["frontend_model"]["model_offsets"] == []
    key = ["frame", "object"]
    best = lambda run: pl.read_parquet(tmp_path / run / "hypotheses.parquet").group_by(key).agg(pl.col("add_m").min(), pl.col("adds_m").min())  # noqa: E731
    both = best("y").join(best("b"), on=key, suffix="_b")
    assert both.height == frames * 5
    # ADD-S everywhere; ADD where the shape has no listed symmetry (a can's offset is found up to a
    # turn about its axis). Measured: ADD-S within 0.6 mm; ADD within 0.6 mm except one object of
    # 0050 whose shape is nearly symmetric, registered a few degrees off (up to 13.5 mm).
    assert (both["adds_m"] - both["adds_m_b"]).abs().max() < 0.006, both
    plain = both.filter(~pl.col("object").map_elements(lambda o: symmetry_for(o).is_ambiguous, return_dtype=pl.Boolean))
    assert plain.height >= frames * 2 and (plain["add_m"] - plain["add_m_b"]).abs().max() < 0.02, plain


def test_a_model_that_is_not_the_trained_mesh_is_skipped_and_said(tmp_path, ycbv_root):
    """A YCB-Video root whose cracker box model is another object's (the sugar box's points): the
    network knows the name, not that shape, so the class gets no hypotheses and the run says why."""
    root = tmp_path / "ycbv"
    (root / "data").mkdir(parents=True)
    (root / "data/0050").symlink_to(ycbv_root / "data/0050")
    (root / "classes.txt").symlink_to(ycbv_root / "classes.txt")
    (root / "models").mkdir()
    for m in (ycbv_root / "models").iterdir():
        if m.name != "003_cracker_box":
            (root / "models" / m.name).symlink_to(m)
    (root / "models/003_cracker_box").mkdir()
    (root / "models/003_cracker_box/points.xyz").symlink_to(ycbv_root / "models/004_sugar_box/points.xyz")
    p = _process(
        root,
        tmp_path,
        "s",
        "--video",
        "0050",
        "--frames",
        2,
        "--odometry",
        ycbv_root / "trajectories/orbslam3_odometry/0050.txt",
        "--mhpe-engine",
        "eager-fp32",
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "003_cracker_box" in p.stderr and "does not match the mesh the network was trained on" in p.stderr
    fm = json.loads((tmp_path / "s/summary.json").read_text())["frontend_model"]
    assert list(fm["skipped_classes"]) == ["003_cracker_box"]
    hyp = pl.read_parquet(tmp_path / "s/hypotheses.parquet")
    assert "003_cracker_box" not in hyp["object"].to_list() and hyp["object"].n_unique() == 4
