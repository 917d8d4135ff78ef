"""python -m workbench.compare: runs that differ in one known way report exactly that difference;
runs over other frames are refused."""

import json

import numpy as np
import polars as pl
import pytest

from workbench.analysis.compare import CompareError, compare, write
from workbench.backend.params import MaxMixtureParams
from workbench.compare import main
from workbench.core.errors import InputError
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.builtins import FileOptions
from workbench.frontends.simulated import SimulatorConfig
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec

FRAMES = 20
BACKENDS = ("max-mixture", "averaging", "odometry")


def _dataset(frames=FRAMES):
    return SyntheticDataset(SyntheticConfig(frames=frames, seed=1, render=False))


@pytest.fixture(scope="module")
def file_runs(tmp_path_factory):
    """The same hypotheses through the file front end twice, the second with every mug hypothesis
    moved 1 m along the camera's x: a front end worse on one object only."""
    out = tmp_path_factory.mktemp("compare")
    base = run(
        RunSpec(_dataset(), "simulated", SimulatorConfig(inclusion_rate=1.0), backends=("max-mixture",), seed=1, output=OutputSpec.quiet(out, "base"))
    )
    table = pl.read_parquet(base.folder / "hypotheses.parquet").select(
        "frame", "image_id", "object", "hypothesis", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "weight"
    )
    table.write_parquet(out / "good.parquet")
    table.with_columns(pl.when(pl.col("object") == "mug").then(pl.col("tx") + 1.0).otherwise(pl.col("tx")).alias("tx")).write_parquet(
        out / "bad.parquet"
    )
    for name in ("good", "bad"):
        run(RunSpec(_dataset(), "file", FileOptions(out / f"{name}.parquet"), backends=BACKENDS, seed=1, output=OutputSpec.quiet(out, name)))
    return out


def test_a_front_end_worse_on_one_object_differs_on_that_object_only(file_runs, tmp_path):
    c = compare([file_runs / "good", file_runs / "bad"], ["good", "bad"])
    obs = c.observations
    differs = obs.filter((pl.col("best good") - pl.col("best bad")).abs() > 1e-9)
    assert differs.height > 0 and differs["object"].unique().to_list() == ["mug"]
    assert (differs["best bad"] - differs["best good"]).min() > 0.5  # 1 m off: ADD(-S) far above the truth's
    cls = {r["object"]: r for r in c.classes.iter_rows(named=True)}
    assert cls["mug"]["auc bad"] < cls["mug"]["auc good"] - 50
    for obj in set(cls) - {"mug", "All"}:  # every other class: the same hypotheses, the same AUC
        assert cls[obj]["auc bad"] == pytest.approx(cls[obj]["auc good"])
    assert c.failures["missed"].height > 0 and set(c.failures["missed"]["object"]) == {"mug"} and set(c.failures["missed"]["fails_in"]) == {"bad"}
    # the metrics: odometry alone has no object factors, so it is the same; max-mixture is not
    m = {(r["backend"], r["metric"]): r for r in c.metrics.iter_rows(named=True)}
    assert m[("odometry", "ape_translation_rmse_m")]["ratio bad"] == pytest.approx(1.0)
    assert m[("max-mixture", "landmark_translation_mean_m")]["ratio bad"] > 1.0
    js, parquet = write(c, tmp_path)
    data = json.loads(js.read_text())
    assert data["failures"]["missed"][0]["open"].endswith(f"--recording --open {data['failures']['missed'][0]['frame']}")
    assert pl.read_parquet(parquet).equals(obs)


def test_the_null_component_on_and_off(tmp_path):
    """Every hypothesis wrong (inclusion rate 0): only the run with the null component can let it
    win, and the labels say which run had it."""
    sim = SimulatorConfig(inclusion_rate=0.0)
    for name, on in (("off", False), ("on", True)):
        run(
            RunSpec(
                _dataset(),
                "simulated",
                sim,
                backends=("max-mixture",),
                backend_options={"max-mixture": MaxMixtureParams(null_hypothesis=on)},
                seed=1,
                output=OutputSpec.quiet(tmp_path, name),
            )
        )
    c = compare([tmp_path / "off", tmp_path / "on"])
    assert c.labels == ["no-null_hypothesis", "null_hypothesis"]
    null = c.failures["null"]
    assert null.height > 0 and set(null["fails_in"]) == {"null_hypothesis"}
    # the same hypotheses in both: the best and top-weight errors agree everywhere
    for col in ("best", "top"):
        assert (c.observations[f"{col} no-null_hypothesis"] - c.observations[f"{col} null_hypothesis"]).abs().max() < 1e-12, col


def test_runs_over_other_frames_or_datasets_are_refused(file_runs, tmp_path, capsys):
    run(RunSpec(_dataset(15), "simulated", backends=("max-mixture",), seed=1, output=OutputSpec.quiet(tmp_path, "short")))
    with pytest.raises(CompareError, match="other frames"):
        compare([file_runs / "good", tmp_path / "short"])
    assert main([str(file_runs / "good"), str(tmp_path / "short"), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "other frames" in err
    assert not (tmp_path / "c").exists()
    with pytest.raises(InputError, match="--label given 1 times for 2 runs"):
        compare([file_runs / "good", file_runs / "bad"], ["x"])
    import shutil  # the same frames, another dataset (as its summary says)

    shutil.copytree(file_runs / "bad", tmp_path / "other")
    summary = json.loads((tmp_path / "other" / "summary.json").read_text())
    (tmp_path / "other" / "summary.json").write_text(json.dumps(summary | {"dataset": "synthetic-elsewhere"}))
    with pytest.raises(CompareError, match=r"other datasets \(synthetic-elsewhere vs synthetic\)"):
        compare([file_runs / "good", tmp_path / "other"])


def test_batches_compare_video_by_video(file_runs, tmp_path):
    """Two batch folders (a dataset_summary.json and a run folder per video) of the same videos."""
    import shutil

    for batch, name in (("A", "good"), ("B", "bad")):
        for video in ("0000", "0001"):
            shutil.copytree(file_runs / name, tmp_path / batch / video)
        (tmp_path / batch / "dataset_summary.json").write_text("{}")
    c = compare([tmp_path / "A", tmp_path / "B"], ["good", "bad"])
    assert c.videos == ["0000", "0001"] and set(c.metrics["video"]) == {"0000", "0001"}
    assert c.observations.height == 2 * compare([file_runs / "good", file_runs / "bad"]).observations.height
    mug = c.classes.filter(pl.col("object") == "mug").row(0, named=True)
    assert mug["auc bad"] < mug["auc good"] - 50


def test_compare_prints_its_tables_and_writes_them(file_runs, tmp_path, capsys):
    assert main([str(file_runs / "good"), str(file_runs / "bad"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "APE t (m)" in out and "missed: " in out and "fails in hypotheses-bad, not in hypotheses-good" in out  # labels: what differs
    assert (tmp_path / "compare.json").is_file() and (tmp_path / "compare.parquet").is_file()
    assert np.isfinite(json.loads((tmp_path / "compare.json").read_text())["classes"][0]["auc hypotheses-good"])


def test_the_comparison_notebook_runs_on_two_runs(file_runs):
    import os
    from pathlib import Path

    import nbformat
    from nbclient import NotebookClient

    root = Path(__file__).resolve().parents[1]
    nb = nbformat.read(root / "notebooks" / "compare_runs.ipynb", as_version=4)
    os.environ |= {"RUN_A": str(file_runs / "good"), "RUN_B": str(file_runs / "bad")}
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root / "notebooks")}}).execute()
    finally:
        for k in ("RUN_A", "RUN_B"):
            os.environ.pop(k, None)
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "observations whose active hypothesis differs most" in text and " mug " in text.split("differs most")[1].splitlines()[1]
    assert "missed: " in text and (file_runs / "good" / "compare_notebook.png").stat().st_size > 5000


def test_recording_holds_every_run_under_its_label(file_runs, tmp_path, capsys):
    from rerun.chunk import RrdReader

    assert main([str(file_runs / "good"), str(file_runs / "bad"), "--label", "good", "--label", "bad", "--out", str(tmp_path), "--recording"]) == 0
    assert "wrote " + str(tmp_path / "compare.rrd") in capsys.readouterr().out
    store = RrdReader(str(tmp_path / "compare.rrd")).stream().collect()
    for label in ("good", "bad"):  # runs without recordings: drawn from their tables, one error row per frame
        rows = pl.from_arrow(store.reader(index="frame", contents=f"/run/{label}/errors/**").to_arrow_table())
        assert rows["frame"].n_unique() == FRAMES
    assert main([str(file_runs / "good"), str(file_runs / "bad"), "--label", "a/b", "--label", "c", "--out", str(tmp_path / "x")]) == 2
    assert "--label 'a/b'" in capsys.readouterr().err
