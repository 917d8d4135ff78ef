"""python -m workbench.evaluate on bad input: one line naming what failed and what to do, exit code 2."""

import json

import polars as pl
import pytest

from workbench.evaluate import main


def _small_run(folder):
    """The two tables evaluate reads, by hand: one mug of two branches, the second 1 cm off."""
    folder.mkdir()
    pl.DataFrame({"frame": [0, 0], "object": ["mug", "mug"], "hypothesis": [0, 1], "add_m": [0.3, 0.01], "adds_m": [0.2, 0.01]}).write_parquet(
        folder / "hypotheses.parquet"
    )
    pl.DataFrame({"frame": [0], "object": ["mug"], "has_hypotheses": [True]}).write_parquet(folder / "annotations.parquet")
    return folder


def _error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    "damage, says",
    [
        ("no folder", "no such folder; give evaluate a run folder written by python -m workbench.process"),
        ("not a run", "not a finished run folder (annotations.parquet is missing); give evaluate a folder written by python -m workbench.process"),
        ("corrupt table", "hypotheses.parquet: not a readable parquet table"),
        ("no column", "annotations.parquet: no column object"),
    ],
)
def test_a_bad_run_folder_is_one_line_and_exit_code_2(tmp_path, capsys, damage, says):
    run = _small_run(tmp_path / "r")
    assert main([str(run)]) == 0 and json.loads((run / "evaluation.json").read_text())["add_auc"]["mug"] == pytest.approx(90.0)
    capsys.readouterr()
    if damage == "no folder":
        run = tmp_path / "nowhere"
    elif damage == "not a run":
        (run / "annotations.parquet").unlink()
    elif damage == "corrupt table":
        (run / "hypotheses.parquet").write_bytes(b"PAR1 not a table")
    else:
        pl.read_parquet(run / "annotations.parquet").drop("object").write_parquet(run / "annotations.parquet")
    assert main([str(run)]) == 2
    err = _error(capsys)
    assert says in err and "python -m workbench.process" in err  # what failed, and what to do: (re)run the command that writes the folder


def test_a_threshold_that_is_not_positive_is_one_line(tmp_path, capsys):
    assert main([str(_small_run(tmp_path / "r")), "--threshold", "0"]) == 2
    assert "threshold must be > 0 m, got 0.0" in _error(capsys)


def test_a_run_is_scored_from_its_folder_the_same_as_from_its_rebuilt_dataset(tmp_path, monkeypatch):
    """annotations.parquet holds the true poses and cameras: MSSD / MSPD need no frame of the
    dataset read again, and give what reading it again gives."""
    import workbench.analysis.evaluate as ev
    from workbench.analysis.tables import CAMERA_COLUMNS, GT_POSE_COLUMNS
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    res = run(
        RunSpec(
            SyntheticDataset(SyntheticConfig(frames=15, seed=3, render=False)),
            "simulated",
            backends=("max-mixture",),
            seed=3,
            output=OutputSpec.quiet(tmp_path, "r"),
        )
    )
    ann = pl.read_parquet(res.folder / "annotations.parquet")
    assert ann.height > 0 and ann.select(GT_POSE_COLUMNS + CAMERA_COLUMNS).null_count().sum_horizontal().item() == 0

    def no_frames(*a, **k):
        raise AssertionError("the dataset's frames were read again")

    with monkeypatch.context() as m:
        m.setattr(ev, "ground_truth", no_frames)
        stored = ev.evaluate(res.folder)
    assert stored["bop"]["unavailable"] is None and 0 < stored["mssd_recall"]["All"] <= 1
    ann.drop(GT_POSE_COLUMNS + CAMERA_COLUMNS).write_parquet(res.folder / "annotations.parquet")  # as older runs wrote it
    rebuilt = ev.evaluate(res.folder)
    for key in ("mssd_recall", "mspd_recall", "add_s_auc"):
        assert stored[key] == pytest.approx(rebuilt[key]), key
