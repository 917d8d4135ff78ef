"""Recordings, tables, ICP, external hypotheses and the notebook (issue: workbench recordings)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench.analysis.tables import backend_view
from workbench.backend.params import MaxMixtureParams
from workbench.core import entities as E
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.builtins import FileOptions
from workbench.run.pipeline import run
from workbench.run.refine import IcpParams
from workbench.run.spec import OutputSpec, RunSpec

N_FRAMES = 25


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    ds = SyntheticDataset(SyntheticConfig(frames=N_FRAMES, seed=1))
    res = run(RunSpec(ds, "simulated", output=OutputSpec(out, "r", progress=False)))
    return res


def _store(path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().collect()


def _table(store, contents):
    return pl.from_arrow(store.reader(index="frame", contents=contents).to_arrow_table())


def test_recording_entities_and_frames(run_folder):
    path = run_folder.folder / "recording.rrd"
    assert subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)], capture_output=True).returncode == 0
    store = _store(path)
    img = _table(store, E.query(E.IMAGE, subtree=True))
    cols = " ".join(img.columns)
    for part in (
        f"{E.query(E.IMAGE_RGB)}:EncodedImage",
        f"{E.query(E.IMAGE_BOXES)}:Boxes2D:labels",
        E.query(E.image_hypotheses("max-mixture")) + "/",
    ):
        assert part in cols, part
    depth = _table(store, E.query(E.DEPTH, subtree=True))
    assert f"{E.query(E.DEPTH_IMAGE)}:EncodedDepthImage:blob" in depth.columns and depth["frame"].n_unique() == N_FRAMES
    assert img["frame"].n_unique() == N_FRAMES
    hyp3d = _table(store, E.query(E.hypotheses("max-mixture"), subtree=True))
    assert any(c.endswith(":Transform3D:translation") for c in hyp3d.columns)
    prefix = E.query(E.hypotheses("max-mixture")) + "/"
    assert len({c[len(prefix) :].split("/")[0] for c in hyp3d.columns if c.startswith(prefix)}) == 5  # all five objects
    for backend in run_folder.backends:
        errs = _table(store, E.query(E.errors("camera_translation_m", backend)))
        assert errs.height == N_FRAMES, backend
    logs = pl.from_arrow(store.reader(index="log_time", contents=E.query(E.LOG)).to_arrow_table())
    text = logs[next(c for c in logs.columns if c.endswith("TextLog:text"))].to_list()
    assert any("front end ambiguity simulator" in str(v) for v in text)
    assert any("switched from branch" in str(v) for v in text)  # component switches are logged


def test_error_series_read_frame_errors_by_name_and_messages_pickle():
    """Each plotted error is the FrameErrors field of its key (not a position), and every message
    crosses the pipe to the writer process as it is."""
    import pickle
    from dataclasses import fields

    from workbench import recording
    from workbench.core.records import FrameErrors, PoseHypotheses, SwitchEvent

    assert {s.key for s in recording.ERROR_SERIES} == {f.name for f in fields(FrameErrors)}
    e = FrameErrors(camera_rotation_deg=2.0, camera_translation_m=0.1, landmark_m=None)
    assert {s.key: s.value(e) for s in recording.ERROR_SERIES} == {"camera_rotation_deg": 2.0, "camera_translation_m": 0.1, "landmark_m": None}
    step = recording.StepMessage(np.eye(4), {"mug": np.eye(4)}, {"mug": 1}, True, (SwitchEvent(3, "mug", 1, 0, 1),), e)
    msgs = [
        recording.TextMessage("hello", "WARN"),
        recording.FinalMessage({"max-mixture": np.zeros((2, 3))}, {}),
        recording.CloseMessage(),
        recording.FrameMessage(
            4, None, None, np.eye(4), None, None, (), {}, (), (PoseHypotheses("mug", np.eye(4)[None]),), None, {"max-mixture": step}
        ),
    ]
    for m in msgs:
        back = pickle.loads(pickle.dumps(m))
        assert type(back) is type(m) and repr(back) == repr(m)


def test_logged_active_index_equals_parquet(run_folder):
    store = _store(run_folder.folder / "recording.rrd")
    mm = backend_view(run_folder.folder, "max-mixture").filter(pl.col("active_online"))
    checked = 0
    for obj in ("mug", "can", "box", "bowl", "clamp"):
        t = _table(store, E.query(E.active("max-mixture", obj)))
        col = next(c for c in t.columns if c.endswith("Scalars:scalars"))
        logged = {int(f): int(v[0]) for f, v in zip(t["frame"], t[col]) if v is not None}
        table = dict(mm.filter(pl.col("object") == obj).select("frame", "hypothesis").iter_rows())
        assert logged == table and len(logged) > 0, obj
        checked += len(logged)
    assert checked > 40


def test_hypotheses_and_frames_tables(run_folder):
    hyp = pl.read_parquet(run_folder.folder / "hypotheses.parquet")
    from workbench.core.layout import (
        APPEARANCE_COLUMN,
        COVARIANCE_COLUMN,
        DEPTH_COLUMNS,
        NETWORK_WEIGHT_COLUMN,
        SIGMA_COLUMNS,
        TWIN_COLUMN,
        TWIN_MARGIN_COLUMN,
    )

    need = [
        "frame",
        "image_id",
        "object",
        "hypothesis",
        "qw",
        "qx",
        "qy",
        "qz",
        "tx",
        "ty",
        "tz",
        "weight",
        "add_m",
        "adds_m",
        "add_s_m",
        "rotation_error_deg",
        "icp_fitness",
        "icp_rmse_m",
        *SIGMA_COLUMNS,
        COVARIANCE_COLUMN,
        NETWORK_WEIGHT_COLUMN,
        *DEPTH_COLUMNS,
        APPEARANCE_COLUMN,
        TWIN_COLUMN,
        TWIN_MARGIN_COLUMN,
    ]
    assert hyp.columns == need
    # the simulator knows no uncertainty: those columns are null, not made up
    assert all(
        hyp[c].null_count() == hyp.height
        for c in (*SIGMA_COLUMNS, COVARIANCE_COLUMN, NETWORK_WEIGHT_COLUMN, *DEPTH_COLUMNS, APPEARANCE_COLUMN, TWIN_COLUMN, TWIN_MARGIN_COLUMN)
    )
    # one row per hypothesis (not one per back end): keys are unique
    n_obs = sum(r.mixture.n_hypotheses for r in run_folder.backends["max-mixture"].observations())
    assert hyp.height == n_obs and not hyp.select("frame", "object", "hypothesis").is_duplicated().any()
    q = hyp.select("qw", "qx", "qy", "qz").to_numpy()
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1)
    assert hyp["add_m"].null_count() == 0 and hyp["icp_fitness"].null_count() == hyp.height
    ch = pl.read_parquet(run_folder.folder / "choices.parquet")
    assert ch.columns == ["backend", "frame", "object", "hypothesis", "active_online", "active_final", "mahalanobis"]
    assert set(ch["backend"]) == {"max-mixture", "averaging", "random", "single", "oracle"}  # odometry makes no choices
    assert (ch["hypothesis"] >= 0).all()  # no null component in this run
    # exactly one active branch per observation for max-mixture; none for averaging
    mm = backend_view(run_folder.folder, "max-mixture")
    assert mm.height == hyp.height
    per = mm.group_by("frame", "object").agg(pl.col("active_final").sum(), pl.col("active_online").sum())
    assert (per["active_final"] == 1).all() and (per["active_online"] == 1).all()
    av = backend_view(run_folder.folder, "averaging")
    assert av["active_final"].null_count() == av.height
    # the final active branch is the one nearest the final estimate in Mahalanobis distance
    nearest = mm.sort("mahalanobis").group_by("frame", "object").first()
    assert (nearest["active_final"]).mean() > 0.95  # equal weights: only the log-det term differs (none here)
    frames = pl.read_parquet(run_folder.folder / "frames.parquet")
    assert frames.height == N_FRAMES * 6 and frames["camera_translation_m"].null_count() == 0
    # the per-frame errors are the recording's (computed once)
    store = _store(run_folder.folder / "recording.rrd")
    t = _table(store, E.query(E.errors("camera_translation_m", "max-mixture")))
    col = next(c for c in t.columns if c.endswith("Scalars:scalars"))
    logged = {int(f): float(v[0]) for f, v in zip(t["frame"], t[col])}
    table = dict(frames.filter(pl.col("backend") == "max-mixture").select("frame", "camera_translation_m").iter_rows())
    assert logged == pytest.approx(table)


def test_null_component_shows_in_the_tables(tmp_path):
    from workbench.analysis.tables import NULL_COMPONENT, null_choices
    from workbench.frontends.simulated import SimulatorConfig

    ds = SyntheticDataset(SyntheticConfig(frames=20, seed=3, render=False))
    # every hypothesis wrong: the null component must win often
    res = run(
        RunSpec(
            ds,
            "simulated",
            SimulatorConfig(inclusion_rate=0.0),
            backends=("max-mixture",),
            seed=3,
            backend_options={"max-mixture": MaxMixtureParams(null_hypothesis=True)},
            output=OutputSpec.quiet(tmp_path, "n"),
        )
    )
    ch = pl.read_parquet(res.folder / "choices.parquet")
    per = ch.group_by("frame", "object").agg(pl.col("hypothesis").max().alias("last"), pl.col("hypothesis").min().alias("first"), pl.len())
    assert (per["first"] == NULL_COMPONENT).all()  # every observation has its null row
    nulls = null_choices(res.folder, "max-mixture")
    online_null = sum(r.active_online == r.mixture.null_index for r in res.backends["max-mixture"].records)
    assert online_null > 0 and nulls.filter(pl.col("active_online")).height == online_null
    # where the null component is active, no hypothesis row is
    view = backend_view(res.folder, "max-mixture").join(nulls.filter(pl.col("active_final")).select("frame", "object"), on=["frame", "object"])
    assert view.height > 0 and not view["active_final"].any()


def test_external_hypotheses_reproduce_a_run(run_folder, tmp_path):
    hyp = pl.read_parquet(run_folder.folder / "hypotheses.parquet")
    f = tmp_path / "h.csv"
    hyp.select("frame", "object", "hypothesis", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "weight").write_csv(f)
    ds = SyntheticDataset(SyntheticConfig(frames=N_FRAMES, seed=1, render=False))
    res = run(RunSpec(ds, "file", FileOptions(f), backends=("max-mixture",), output=OutputSpec.quiet(tmp_path, "f")))
    assert res.summary.frontend == "file"
    a = res.summary.backends["max-mixture"].ape_translation_rmse_m
    b = run_folder.summary.backends["max-mixture"].ape_translation_rmse_m
    assert a == pytest.approx(b, rel=1e-3)
    # the run's own table, as it is (keyed on image_id): N stays 5, not 5 x the number of back ends
    res = run(
        RunSpec(ds, "file", FileOptions(run_folder.folder / "hypotheses.parquet"), backends=("max-mixture",), output=OutputSpec.quiet(tmp_path, "g"))
    )
    assert {r.mixture.n_hypotheses for r in res.backends["max-mixture"].observations()} == {5}
    assert res.summary.backends["max-mixture"].ape_translation_rmse_m == pytest.approx(b, rel=1e-3)


def test_bad_hypotheses_files(tmp_path):
    from workbench.frontends.file import HypothesisFileError, read_hypotheses

    base = {
        "frame": [0, 0, 0, 0, 1],
        "object": ["mug"] * 5,
        "hypothesis": [0, 1, 2, 3, 0],
        "qw": [1.0, float("nan"), 0.0, 2.0, 1.0],
        "qx": [0.0, 0, 0, 0, 0],
        "qy": [0.0] * 5,
        "qz": [0.0] * 5,
        "tx": [0.0] * 5,
        "ty": [0.0] * 5,
        "tz": [1.0] * 5,
    }
    p = tmp_path / "h.parquet"
    pl.DataFrame(base).write_parquet(p)
    by_frame, counts = read_hypotheses(p, {"mug"})
    assert counts["dropped_nan"] == 1 and counts["dropped_zero_norm"] == 1 and counts["normalised"] == 1
    assert by_frame[0][0].n == 2 and np.allclose(by_frame[0][0].poses[1][:3, :3], np.eye(3))
    pl.DataFrame(base | {"object": ["mug", "mug", "mug", "mug", "teapot"]}).write_parquet(p)
    by_frame, counts = read_hypotheses(p, {"mug"})
    assert counts["dropped_unknown_object"] == 1 and 1 not in by_frame
    pl.DataFrame(base | {"qx": ["a", "b", "c", "d", "e"]}).write_parquet(p)
    with pytest.raises(HypothesisFileError, match="'qx' must be numeric"):
        read_hypotheses(p)
    pl.DataFrame({k: v for k, v in base.items() if k != "tz"}).write_parquet(p)
    with pytest.raises(HypothesisFileError, match="missing column.*tz"):
        read_hypotheses(p)
    (tmp_path / "x.csv").write_text("garbage\x00\x01")
    with pytest.raises(HypothesisFileError, match="x.csv"):
        read_hypotheses(tmp_path / "x.csv")


def test_icp_refines_on_rendered_depth():
    from workbench.core.metrics import add_error
    from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig
    from workbench.run.refine import refine_hypotheses

    ds = SyntheticDataset(SyntheticConfig(frames=10, seed=0))
    fe = SimulatedFrontend(ds.models, SimulatorConfig(inclusion_rate=1.0, rotation_noise_deg=4, translation_noise_rel=0.04))
    before, after = [], []
    for f in (ds.frame(0), ds.frame(5)):
        for h in fe(f):
            gt, pts = f.gt_object_poses[h.object], ds.models[h.object].points
            r, res = refine_hypotheses(f, h, ds.models[h.object], ds.intrinsics, ds.classes.index(h.object) + 1)
            assert len(res) == h.n and all(0 <= x.fitness <= 1 for x in res)
            before.append(min(add_error(T, gt, pts) for T in h.poses))
            after.append(min(add_error(T, gt, pts) for T in r.poses))
    assert np.mean(after) < 0.7 * np.mean(before), (np.mean(before), np.mean(after))


def test_icp_improves_best_hypothesis_on_real_frames(ycbv_root):
    from workbench.core.metrics import add_error
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.frontends.simulated import SimulatedFrontend
    from workbench.run.refine import refine_hypotheses

    before, after = [], []
    for video in ("0002", "0050"):
        ds = YcbvDataset(ycbv_root, video, frames=3)
        fe = SimulatedFrontend(ds.models)
        for f in ds:
            for h in fe(f):
                gt, pts = f.gt_object_poses[h.object], ds.models[h.object].points
                h.twins, h.twin_margins = np.arange(h.n), np.full(h.n, 0.5)  # what a check before ICP would have left
                r, _ = refine_hypotheses(f, h, ds.models[h.object], ds.intrinsics, ds.classes.index(h.object) + 1)
                assert r.twins is h.twins and r.twin_margins is h.twin_margins and r.weights is h.weights  # every other field carried
                before.append(min(add_error(T, gt, pts) for T in h.poses))
                after.append(min(add_error(T, gt, pts) for T in r.poses))
    assert len(before) >= 20 and np.mean(after) < 0.8 * np.mean(before), (np.mean(before), np.mean(after))


def test_icp_run_records_fitness(tmp_path):
    ds = SyntheticDataset(SyntheticConfig(frames=6, seed=2))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture",), icp=IcpParams(), output=OutputSpec(tmp_path, "i", plots=False, progress=False)))
    hyp = pl.read_parquet(res.folder / "hypotheses.parquet")
    assert res.summary.icp and hyp["icp_fitness"].null_count() == 0 and (hyp["icp_fitness"] > 0.5).mean() > 0.5
    store = _store(res.folder / "recording.rrd")
    assert any("hypotheses_frontend" in c for c in _table(store, E.query(E.FRONTEND_HYPOTHESES, subtree=True)).columns)


def test_notebook_runs_on_a_fresh_run(run_folder):
    import nbformat
    from nbclient import NotebookClient

    root = Path(__file__).resolve().parents[1]
    nb = nbformat.read(root / "notebooks" / "ambiguity_failures.ipynb", as_version=4)
    os.environ["RUN_FOLDER"] = str(run_folder.folder)
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root / "notebooks")}}).execute()
    finally:
        os.environ.pop("RUN_FOLDER", None)
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "observations switched" in text and "frames to open" in text and "frames:" in text
    assert f"python -m workbench.failures {run_folder.folder} --open" in text  # each failure says how to open it
    assert (run_folder.folder / "plots" / "notebook_branches.png").stat().st_size > 5000
    # the by-class section made the report the run had not yet, and shows its table
    by_class = pl.read_parquet(run_folder.folder / "ambiguity.parquet")
    assert by_class.height == 5 and all(o in text for o in by_class["object"]) and "modes_mean" in text
    assert (run_folder.folder / "plots" / "ambiguity.png").stat().st_size > 10_000


def test_recorded_arrow_types_are_the_sdk_types(run_folder):
    """Data that crosses the writer process keeps Rerun's exact Arrow types (a pickled pyarrow
    array loses nested non-null flags, and the viewer then draws nothing)."""
    import rerun as rr
    from rerun.chunk import RrdReader

    store = RrdReader(str(run_folder.folder / "recording.rrd")).stream().collect()
    t = store.reader(index="frame", contents=E.query(E.trajectory("max-mixture"))).to_arrow_table()
    col = next(c for c in t.column_names if c.endswith("LineStrips3D:strips"))
    want = rr.LineStrips3D([np.zeros((2, 3), np.float32)]).as_component_batches()[0].as_arrow_array().type
    assert t.schema.field(col).type.value_type.equals(want, check_metadata=False) or str(want) in str(t.schema.field(col).type), (
        t.schema.field(col).type,
        want,
    )
    pts = store.reader(index="frame", contents=E.query(E.image_hypotheses("max-mixture"), subtree=True)).to_arrow_table()
    pcol = next(c for c in pts.column_names if c.endswith("Points2D:positions"))
    want_p = rr.Points2D(np.zeros((2, 2), np.float32)).as_component_batches()[0].as_arrow_array().type
    assert str(want_p) in str(pts.schema.field(pcol).type), (pts.schema.field(pcol).type, want_p)
    assert "not null" in str(want_p)


def test_the_recording_is_optimised_beside_the_plots_and_kept_where_it_cannot_be(run_folder, tmp_path, monkeypatch, caplog):
    import logging
    import shutil

    from workbench import recording

    optimised = run_folder.folder / "recording.rrd"
    assert (run_folder.folder / "plots" / "top_view.png").is_file() and not list(run_folder.folder.glob("*.optimizing.rrd"))
    monkeypatch.setattr(recording.Optimizing, "start", classmethod(lambda cls, path: None))  # no `rerun` to run
    with caplog.at_level(logging.WARNING, logger="workbench"):
        res = run(RunSpec(SyntheticDataset(SyntheticConfig(frames=N_FRAMES, seed=1)), "simulated", output=OutputSpec(tmp_path, "r", progress=False)))
    assert "could not optimise" in caplog.text
    raw = res.folder / "recording.rrd"
    assert optimised.stat().st_size < 0.95 * raw.stat().st_size  # the many per-frame chunks merged (25 frames: 17 % smaller)
    frames = [_table(_store(p), E.query(E.IMAGE, subtree=True))["frame"].n_unique() for p in (raw, optimised)]
    assert frames == [N_FRAMES, N_FRAMES]
    monkeypatch.undo()

    copy = tmp_path / "copy.rrd"
    shutil.copy(raw, copy)
    job = recording.Optimizing.start(copy)
    assert job is not None
    job.cancel()  # the run ended another way: the original stays, nothing half-written beside it
    assert copy.read_bytes() == raw.read_bytes() and not list(tmp_path.glob("*.optimizing.rrd"))
    job = recording.Optimizing.start(copy)
    assert job is not None and job.wait() == (raw.stat().st_size, copy.stat().st_size) and copy.stat().st_size < 0.95 * raw.stat().st_size
