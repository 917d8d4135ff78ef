"""Boxes from the image (issue 42): a detector trained on the project's renders, its AP as
pycocotools scores it, and runs that take their boxes from it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from incli import call

from workbench.core.detection import best_per_class, coco_ap
from workbench.frontends.detector.stage import SHIPPED_DETECTOR

# Measured (benchmarks/README.md, "A detector"): the shipped detector on the built-in scene with
# YCB-Video's models (10 frames, renders like its training's): AP 40.7, AP50 61.8.
MEASURED_RENDER_AP50 = 61.8


def test_ap_on_a_hand_made_case_is_what_cocoeval_gives():
    """Class a: two boxes, one found exactly (score 0.9), the other missed by a wrong box (0.7):
    precision 1 up to recall 0.5, then nothing: AP = 51/101 of the 101 recall points at every IoU.
    Class b: found at IoU 0.95 (38 x 60 of 40 x 60): AP 100 at every threshold up to 0.95.
    A stray box of a class (b on image 1) with no truth there is a false positive below b's true one."""
    gts = [(0, "a", (10, 10, 50, 50)), (0, "b", (60, 60, 100, 120)), (1, "a", (0, 0, 20, 20))]
    dets = [(0, "a", (10, 10, 50, 50), 0.9), (0, "b", (62, 60, 100, 120), 0.8), (1, "a", (30, 30, 50, 50), 0.7), (1, "b", (0, 0, 5, 5), 0.2)]
    r = coco_ap(gts, dets)
    assert r["per_class"]["a"] == pytest.approx(100 * 51 / 101, abs=1e-6)
    assert r["per_class"]["b"] == pytest.approx(100.0, abs=1e-6)
    assert r["ap"] == pytest.approx((100 * 51 / 101 + 100) / 2, abs=1e-6) and r["ap50"] == pytest.approx(r["ap"], abs=1e-6)
    assert coco_ap(gts, [])["ap"] == 0.0 and np.isnan(coco_ap([], dets)["ap"])


def test_one_box_per_class_is_its_best_above_the_threshold():
    dets = [("a", (0, 0, 1, 1), 0.4), ("a", (1, 1, 2, 2), 0.8), ("b", (0, 0, 1, 1), 0.2), ("c", (0, 0, 3, 3), 0.5)]
    assert best_per_class(dets, 0.3) == [("a", (1, 1, 2, 2), 0.8), ("c", (0, 0, 3, 3), 0.5)]


def test_the_threshold_fit_weighs_misses_by_beta_and_reads_a_run_folders_tables(tmp_path):
    """Eight frames, one object each: four found at 0.6, one only at 0.04, three with only a
    wrong-place box at 0.04. At 0.5: 4 right, 0 false (F1 0.667, F2 0.556); at 0.03: 5 right, 3
    false (0.625 both): F1 keeps the higher threshold, F2 (a miss weighs as four false boxes) the
    lower; a tie goes to the higher one."""
    import polars as pl

    from workbench.frontends.detector.training import fit_threshold, run_predictions

    right, off = (10.0, 10.0, 50.0, 50.0), (200.0, 200.0, 240.0, 240.0)  # off: IoU 0 with the truth
    truth = [("a", right)]
    views = [([("a", right, 0.6)], truth)] * 4 + [([("a", right, 0.04)], truth)] + [([("a", off, 0.04)], truth)] * 3
    th1, t1 = fit_threshold(views, beta=1.0, thresholds=(0.03, 0.5))
    th2, _ = fit_threshold(views, beta=2.0, thresholds=(0.03, 0.5))
    assert {r["threshold"]: (r["tp"], r["fp"], r["truth"]) for r in t1} == {0.03: (5, 3, 8), 0.5: (4, 0, 8)}
    assert t1[0]["f1"] == pytest.approx(0.625) and t1[1]["f1"] == pytest.approx(2 / 3)
    assert (th1, th2) == (0.5, 0.03)
    assert fit_threshold([([("a", right, 0.6)], truth)], thresholds=(0.03, 0.5))[0] == 0.5
    # a run folder's tables as the fit reads them: every detection of a frame, the dataset's boxes
    folder = tmp_path / "run"
    folder.mkdir()
    pl.DataFrame(
        {"frame": [0, 0, 1], "image_id": ["0", "0", "1"], "object": ["a", "a", "b"], "x1": [10.0, 200.0, 0.0], "y1": [10.0, 200.0, 0.0],
         "x2": [50.0, 240.0, 5.0], "y2": [50.0, 240.0, 5.0], "score": [0.6, 0.3, 0.1], "kept": [True, False, True]}
    ).write_parquet(folder / "detections.parquet")  # fmt: skip
    pl.DataFrame(
        {"frame": [0, 1, 2], "object": ["a", "a", "b"], "box_x1": [10.0, 10.0, 1.0], "box_y1": [10.0, 10.0, 1.0],
         "box_x2": [50.0, 50.0, 9.0], "box_y2": [50.0, 50.0, 9.0]}
    ).write_parquet(folder / "annotations.parquet")  # fmt: skip
    got = run_predictions(folder)
    assert got == [
        ([("a", (10.0, 10.0, 50.0, 50.0), 0.6), ("a", (200.0, 200.0, 240.0, 240.0), 0.3)], [("a", (10.0, 10.0, 50.0, 50.0))]),
        ([("b", (0.0, 0.0, 5.0, 5.0), 0.1)], [("a", (10.0, 10.0, 50.0, 50.0))]),
        ([], [("b", (1.0, 1.0, 9.0, 9.0))]),
    ]
    with pytest.raises(ValueError, match="no detections.parquet"):
        run_predictions(tmp_path)


@pytest.fixture(scope="module")
def two_meshes(ycbv_root, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("two")
    for c in ("003_cracker_box", "005_tomato_soup_can"):
        (folder / c).symlink_to(ycbv_root / "models" / c)
    return folder


def test_a_tiny_detector_trains_on_renders_of_two_meshes_and_its_loss_falls(two_meshes):
    """Eight textured detection views of the two meshes, 12 steps on them: the loss falls by more
    than a third (measured 9.9 -> 4.0 in one run here)."""
    import torch

    from workbench.datasets.user_objects import load_model_set
    from workbench.frontends.detector.model import DetectorConfig, build_detector
    from workbench.frontends.detector.training import _frozen_stem, _tensors, render_views

    torch.manual_seed(0)
    classes, models = load_model_set(two_meshes)
    views = list(render_views(models, classes, seed=5, count=8))
    assert all(len(b) and (b[:, 2] > b[:, 0]).all() and b.max() <= 320 for _, b, _ in views)
    model = build_detector(DetectorConfig(tuple(classes)), pretrained=True)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    imgs, targets = _tensors(views)
    losses = []
    for _ in range(12):
        model.train()
        _frozen_stem(model)
        loss = sum(model(imgs, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-2:]) < 0.66 * np.mean(losses[:2]), losses


def test_detector_training_resumes_and_writes_a_weights_only_file(two_meshes, tmp_path):
    from workbench.frontends.detector.model import load_detector
    from workbench.frontends.detector.training import DetectorTrainConfig, train_detector

    cfg = DetectorTrainConfig(str(two_meshes), str(tmp_path / "d"), epochs=1, images_per_epoch=8, batch=4, eval_views=4, threads=1)
    path = train_detector(cfg, progress=False)
    first = json.loads((tmp_path / "d" / "history.json").read_text())
    assert len(first) == 1 and 0.0 <= first[0]["held_out_ap50"] <= 100.0
    cfg.epochs = 2
    train_detector(cfg, resume=True, progress=False)
    again = json.loads((tmp_path / "d" / "history.json").read_text())
    assert [e["epoch"] for e in again] == [1, 2] and again[0] == first[0]
    model, dcfg, state = load_detector(path)
    assert dcfg.classes == ("003_cracker_box", "005_tomato_soup_can") and state["format"] == "workbench-detector-1"
    assert path.stat().st_size < 20 * 1024 * 1024


@pytest.mark.parametrize("damage", ["missing", "garbage", "pickle", "other"])
def test_a_bad_or_missing_detector_file_is_a_clear_error(ycbv_root, tmp_path, damage):
    import datetime
    import pickle

    import torch

    from workbench import process

    bad = tmp_path / "det.pt"
    if damage == "garbage":
        bad.write_bytes(b"not a detector")
    elif damage == "pickle":
        bad.write_bytes(pickle.dumps({"format": "workbench-detector-1", "model": {}, "x": datetime.date(2026, 12, 24)}))
    elif damage == "other":
        torch.save({"format": "something-else", "model": {}}, bad)
    p = call(
        process.main,
        ycbv_root,
        "--video",
        "0050",
        "--frames",
        2,
        "--boxes",
        "detector",
        "--detector",
        bad,
        "--out",
        tmp_path,
        "--no-record",
        "--no-plots",
    )
    assert p.returncode == 2, p.stdout[-800:]
    said = {
        "missing": ("does not exist",),
        "garbage": ("not a readable detector file", "refused"),
        "pickle": ("refused",),
        "other": ("not a workbench detector file",),
    }
    assert str(bad) in p.stderr and any(w in p.stderr for w in said[damage]), p.stderr[-800:]


needs_shipped = pytest.mark.skipif(not SHIPPED_DETECTOR.is_file(), reason=f"no shipped detector at {SHIPPED_DETECTOR}")


@needs_shipped
def test_on_renders_of_the_built_in_scene_the_shipped_detector_finds_the_objects(ycbv_root, tmp_path):
    """The built-in scene with YCB-Video's models, --boxes detector: detections.parquet holds every
    detection, the kept ones are the run's boxes, and evaluate's AP50 against the scene's own boxes
    holds the measured level."""
    from workbench import evaluate, process

    p = call(
        process.main, "synthetic", "--models", ycbv_root / "models", "--frames", 10, "--boxes", "detector", "--frontend", "simulated",
        "--backend", "max-mixture", "--no-record", "--no-plots", "--out", tmp_path, "--name", "r",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert "boxes: the detector" in p.stdout
    det = pl.read_parquet(tmp_path / "r" / "detections.parquet")
    assert det.height > 0 and set(det.columns) >= {"frame", "image_id", "object", "x1", "y1", "x2", "y2", "score", "kept"}
    assert det.filter(pl.col("kept")).group_by("frame", "object").len()["len"].max() == 1  # one box per class per frame
    e = call(evaluate.main, tmp_path / "r")
    assert e.returncode == 0, e.stderr[-2000:]
    ev = json.loads((tmp_path / "r" / "evaluation.json").read_text())
    assert ev["detection"]["ap50"] >= MEASURED_RENDER_AP50 - 10.0, ev["detection"]


@needs_shipped
def test_a_tum_copy_of_real_frames_without_boxes_runs_mhpe_on_detected_boxes(ycbv_root, tmp_path):
    """Video 0050's first frames written as a TUM RGB-D sequence with its models and no boxes: the
    run says it takes the boxes from the shipped detector and MHPE makes hypotheses on them."""
    import cv2

    from workbench import process
    from workbench.datasets.tum_rgbd import DEPTH_FACTOR
    from workbench.datasets.ycbv import YcbvDataset

    ds = YcbvDataset(ycbv_root, "0050", frames=6)
    root = tmp_path / "rgbd_dataset_ycbv_0050"
    for sub in ("rgb", "depth", "models"):
        (root / sub).mkdir(parents=True)
    rgb, depth = ["# color images\n"], ["# depth images\n"]
    for k, f in enumerate(ds):
        t = 1305031100.0 + k / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), f.rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.rint(f.depth * DEPTH_FACTOR).clip(0, 65535).astype(np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        depth.append(f"{t:.6f} depth/{t:.6f}.png\n")
    (root / "rgb.txt").write_text("".join(rgb))
    (root / "depth.txt").write_text("".join(depth))
    for name in ds.models:
        (root / "models" / name).symlink_to(ycbv_root / "models" / name)
    K = ds.intrinsics
    p = call(
        process.main, root, "--models", root / "models", "--intrinsics", K.fx, K.fy, K.cx, K.cy, "--backend", "max-mixture",
        "--out", tmp_path, "--name", "t", "--no-record", "--no-plots",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert "boxes: the detector" in p.stdout and "the dataset has no boxes of its own" in p.stdout
    hyp = pl.read_parquet(tmp_path / "t" / "hypotheses.parquet")
    det = pl.read_parquet(tmp_path / "t" / "detections.parquet")
    kept = det.filter(pl.col("kept")).select("frame", "object").unique()
    assert kept.height >= 6 and hyp.select("frame", "object").unique().height == kept.height
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert summary["frontend"] == "mhpe" and summary["detector"]["boxes_kept"] == kept.height
