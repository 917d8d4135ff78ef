"""Runs without ground truth (a robot's own recording): every output that needs none is written, every
metric that needs it is absent with the reason (summary.json, console, recording), and evaluate and
failures give what they can compute."""

import dataclasses
import json

import numpy as np
import polars as pl
import pytest

from workbench import evaluate as evaluate_cli
from workbench import failures as failures_cli
from workbench.analysis.failures import MAHALANOBIS_OK, SWITCH_KINDS, find_failures
from workbench.core.metrics import running_average
from workbench.core.options import SpecError
from workbench.core.summary import CAMERA_METRICS, read_summary
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.datasets.tum import read_tum
from workbench.frontends.builtins import FileOptions
from workbench.run.cli import print_summary
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec

FRAMES = 40


class WithoutTruth:
    """A dataset with its ground truth taken away: none at all (`keep_camera` None), or the camera's
    on the frames keep_camera(index) says."""

    def __init__(self, inner, keep_camera=None):
        self._inner, self.keep_camera = inner, keep_camera
        for k in (
            "name",
            "intrinsics",
            "models",
            "classes",
            "odometry_noise",
            "has_odometry",
            "object_scale",
            "odometry_source",
            "scene_id",
            "obj_ids",
            "absolute_stamps",
            "has_boxes",
        ):
            setattr(self, k, getattr(inner, k))
        self.has_camera_truth = keep_camera is not None
        self.has_object_truth = False
        self.default_frontend = None
        self.gt_landmarks = {}

    def odometry_summary(self):
        return None

    def __len__(self):
        return len(self._inner)

    def __iter__(self):
        for f in self._inner:
            cam = f.gt_camera_pose if self.keep_camera is not None and self.keep_camera(f.index) else None
            yield dataclasses.replace(f, gt_camera_pose=cam, gt_object_poses={}, mask_visible=None, label=None)


def _scene():
    return SyntheticDataset(SyntheticConfig(frames=FRAMES, seed=3, render=False))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The built-in scene with its truth (simulated hypotheses), and the same hypotheses (file front
    end) on the same frames without any truth, recorded."""
    out = tmp_path_factory.mktemp("truth")
    with_truth = run(RunSpec(_scene(), "simulated", seed=3, output=OutputSpec.quiet(out, "truth")))
    spec = RunSpec(
        WithoutTruth(_scene()),
        "file",
        FileOptions(out / "truth" / "hypotheses.parquet"),
        seed=3,
        output=OutputSpec(out, "blind", progress=False, record_in_process=True),
    )
    return with_truth, run(spec), out


def test_a_run_without_truth_writes_what_needs_none_and_says_what_is_absent(runs, capsys):
    truth, blind, out = runs
    s = json.loads((out / "blind" / "summary.json").read_text())
    assert s["frames"] == FRAMES and s["ground_truth"]["camera_frames"] == 0 and s["ground_truth"]["object_frames"] == 0
    absent = s["ground_truth"]["absent"]
    for key in ("ape_translation_rmse_m", "rpe_translation_rmse_m", "landmark_chordal_mean"):
        assert "has no ground-truth" in absent[key] and all(m[key] is None for m in s["backends"].values())
    assert "oracle" not in s["backends"] and "chooses by the ground-truth object poses" in absent["back end oracle"]
    assert "oracle" in truth.summary.backends and truth.summary.ground_truth.absent == {}
    # the same hypotheses give the same estimates: the blind run's world is its first camera, the other's the truth's
    T0 = _scene().camera_poses[0]
    for name in blind.summary.backends:
        _, a = read_tum(out / "truth" / "trajectories" / f"{name}.tum")
        _, b = read_tum(out / "blind" / "trajectories" / f"{name}.tum")
        assert np.abs(np.linalg.inv(T0) @ a - b).max() < 1e-4, name
    assert not (out / "blind" / "trajectories" / "ground_truth.tum").exists() and (out / "truth" / "trajectories" / "ground_truth.tum").is_file()
    hyp = pl.read_parquet(out / "blind" / "hypotheses.parquet")
    assert hyp.height == pl.read_parquet(out / "truth" / "hypotheses.parquet").height > 0
    assert hyp["add_m"].null_count() == hyp.height and hyp["rotation_error_deg"].null_count() == hyp.height  # null, never 0 or NaN
    ch = pl.read_parquet(out / "blind" / "choices.parquet").filter(pl.col("backend") == "max-mixture")
    assert ch.filter(pl.col("active_final"))["mahalanobis"].is_not_null().all() and ch.height > 0
    assert pl.read_parquet(out / "blind" / "annotations.parquet").height == 0
    assert (out / "blind" / "plots" / "top_view.png").is_file() and not (out / "blind" / "plots" / "camera_error_running_mean.png").exists()
    print_summary(read_summary(out / "blind" / "summary.json"))
    console = capsys.readouterr().out
    assert "absent: APE t (m), APE R (deg), RPE t (m): synthetic has no ground-truth camera poses" in console
    assert "absent: back end oracle: left out" in console


def test_the_recording_says_where_its_error_plots_have_no_truth(runs):
    from rerun.chunk import RrdReader

    _, blind, out = runs
    texts = {}
    for chunk in RrdReader(str(out / "blind" / "recording.rrd")).stream().collect().stream():
        b = chunk.to_record_batch()
        for col in (c for c in b.schema.names if c.endswith(":text")):
            texts[chunk.entity_path] = " ".join(map(str, b.column(col).to_pylist()))
    for key in ("camera_translation_m", "camera_rotation_deg", "landmark_m"):
        assert "No ground truth: synthetic has no ground-truth" in texts[f"/errors/{key}"]
    rows = (
        RrdReader(str(out / "blind" / "recording.rrd"))
        .stream()
        .collect()
        .reader(index="frame", contents="/world/max-mixture/camera")
        .to_arrow_table()
    )
    assert pl.from_arrow(rows)["frame"].n_unique() == FRAMES  # the estimates are there, frame by frame


def test_failures_and_evaluate_give_what_needs_no_truth(runs, capsys):
    _, _, out = runs
    f = find_failures(out / "blind")
    assert set(f.absent) == {"missed", "far", *SWITCH_KINDS} and f.missed.height == 0 and f.far.height == 0
    assert f.switched["kind"].null_count() == f.switched.height  # a branch change, unclassified without truth
    g = find_failures(out / "truth")  # the same hypotheses and choices: the lists that need no truth agree
    branches = ["frame", "object", "online", "final"]
    assert g.absent == {} and f.switched.select(branches).equals(g.switched.select(branches)) and f.off_map.height == g.off_map.height > 0
    key = ["frame", "object", "hypothesis"]
    assert f.off_map.select(key).sort(key).equals(g.off_map.select(key).sort(key))
    assert np.allclose(f.off_map.sort(key)["mahalanobis"], g.off_map.sort(key)["mahalanobis"], rtol=1e-3)
    assert (f.off_map["mahalanobis"] > MAHALANOBIS_OK).all()
    assert failures_cli.main([str(out / "blind")]) == 0
    assert "missed: absent: the run has no ground-truth object poses" in capsys.readouterr().out
    assert evaluate_cli.main([str(out / "blind")]) == 0
    assert "no accuracy scores" in capsys.readouterr().out
    r = json.loads((out / "blind" / "evaluation.json").read_text())
    hyp = pl.read_parquet(out / "blind" / "hypotheses.parquet")
    sets = hyp.group_by("frame", "object").agg(pl.col("weight").max())
    assert r["observations"]["All"] == sets.height and r["top_weight_mean"]["All"] == pytest.approx(sets["weight"].mean())
    assert "add_auc" in r["absent"] and "add_auc" not in r


def test_partial_camera_truth_scores_the_frames_that_have_it(tmp_path):
    full = run(RunSpec(_scene(), "simulated", backends=("max-mixture",), seed=3, output=OutputSpec.quiet(tmp_path, "full")))
    hyps = FileOptions(tmp_path / "full" / "hypotheses.parquet")
    half = run(
        RunSpec(
            WithoutTruth(_scene(), lambda k: k % 2 == 0),
            "file",
            hyps,
            backends=("max-mixture",),
            seed=3,
            output=OutputSpec(tmp_path, "half", record=False, progress=False),
        )
    )
    assert (tmp_path / "half" / "plots" / "camera_error_running_mean.png").stat().st_size > 5000  # the running mean skips the gaps
    assert np.isfinite(running_average([0.1, np.nan, 0.3])).all() and running_average([np.nan, 0.2])[1] == 0.2
    g = half.summary.ground_truth
    assert g.camera_frames == FRAMES // 2 and "ape_translation_rmse_m" not in g.absent
    a, b = (r.summary.backends["max-mixture"].ape_translation_rmse_m for r in (full, half))
    assert b is not None and 0.5 * a < b < 2 * a, (a, b)  # the same estimates, scored on every other frame
    # a truth that starts late: the estimate (from the first camera) aligned to it, and said so
    late = run(
        RunSpec(
            WithoutTruth(_scene(), lambda k: k >= 5),
            "file",
            hyps,
            backends=("max-mixture",),
            seed=3,
            output=OutputSpec(tmp_path, "late", record=False, progress=False),
        )
    )
    assert pl.read_parquet(tmp_path / "late" / "frames.parquet")["camera_translation_m"].null_count() == FRAMES  # no frame shared with the truth
    assert not (tmp_path / "late" / "plots" / "camera_error_running_mean.png").exists() and (tmp_path / "late" / "plots" / "top_view.png").is_file()
    g = late.summary.ground_truth
    assert g.camera_frames == FRAMES - 5 and "SE(3) alignment" in g.aligned and not set(CAMERA_METRICS) & set(g.absent)
    c = late.summary.backends["max-mixture"].ape_translation_rmse_m
    assert c is not None and c < 1.05 * a + 1e-3, (a, c)  # the best rigid fit of the same estimate is no worse than the anchored one


def test_the_oracle_asked_for_on_a_dataset_without_truth_is_refused(tmp_path):
    spec = RunSpec(
        WithoutTruth(_scene()), "file", FileOptions(tmp_path / "none.parquet"), backends=("oracle", "max-mixture"), output=OutputSpec.none()
    )
    with pytest.raises(SpecError, match="--backend oracle: it chooses hypotheses by the ground-truth object poses, and synthetic has none"):
        run(spec)


def test_the_simulator_on_a_dataset_without_object_truth_is_refused_not_silent(tmp_path):
    """It builds its hypotheses from the true poses: on such a dataset it would give none, and the run would look like one of a blind front end."""
    with pytest.raises(SpecError, match="--frontend simulated: it builds hypotheses from the ground-truth object poses, and synthetic has none"):
        run(RunSpec(WithoutTruth(_scene()), "simulated", output=OutputSpec.quiet(tmp_path, "s")))
