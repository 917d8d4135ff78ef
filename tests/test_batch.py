"""python -m workbench.batch: whole datasets on Ray, merged tables, dataset summary (issue: batch on Ray)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench import process
from workbench.batch.__main__ import main
from workbench.batch.plan import BatchError, plan, select
from workbench.core.errors import WorkbenchError
from workbench.core.summary import METRICS, TIMING_FIELDS
from workbench.generate import generate_videos

FRAMES = 5
QUICK = ["--frontend", "simulated", "--no-record", "--no-plots"]
TIMING = set(TIMING_FIELDS)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("videos")
    assert generate_videos(root, [1, 2], FRAMES) == ["0000", "0001"]
    return root


pytestmark = pytest.mark.usefixtures("ray_instance")  # the in-process batches share one Ray (the command-line one starts its own)


def _batch(capfd, root: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    rc = main([str(root), "--videos", "all", "--out", str(out), "--name", "b", "--workers", "2", *extra, *QUICK])
    cap = capfd.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def batch(root, tmp_path_factory):
    """The command line itself, as a user runs it."""
    out = tmp_path_factory.mktemp("batch")
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "workbench.batch",
            str(root),
            "--videos",
            "0000-0001",
            "--odometry",
            str(root / "trajectories/odometry"),
            "--out",
            str(out),
            "--name",
            "b",
            "--workers",
            "2",
            *QUICK,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    return out / "b", p.returncode, p.stderr


def _strip(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in TIMING}
    out["backends"] = {b: {k: v for k, v in m.items() if k not in TIMING} for b, m in summary["backends"].items()}
    return out


def test_merged_tables_hold_every_video_and_read_lazily(batch):
    folder, rc, err = batch
    assert rc == 0, err
    assert "0000 done" in err and "0001 done" in err
    for table in ("hypotheses", "choices", "frames", "annotations"):
        q = pl.scan_parquet(folder / "tables" / table / "**" / "*.parquet", hive_partitioning=True)
        assert isinstance(q, pl.LazyFrame)
        assert q.collect_schema()["video"] == pl.String  # 0000 stays 0000, not the integer 0
        merged = q.collect()
        assert sorted(merged["video"].unique()) == ["0000", "0001"]
        for v in ("0000", "0001"):
            own = pl.read_parquet(folder / v / f"{table}.parquet")
            assert merged.filter(pl.col("video") == v).drop("video").equals(own), (table, v)
    assert (folder / "0000" / "batch.log").read_text().startswith("python -m workbench.process ")


def test_dataset_summary_equals_the_per_video_summaries(batch):
    folder, rc, _ = batch
    assert rc == 0
    ds = json.loads((folder / "dataset_summary.json").read_text())
    per = {v: json.loads((folder / v / "summary.json").read_text())["backends"] for v in ("0000", "0001")}
    assert ds["videos"] == ["0000", "0001"] and ds["left_out"] == {}
    table = pl.read_parquet(folder / "dataset_summary.parquet")
    for v, backends in per.items():
        for b, m in backends.items():
            assert ds["per_video"][v][b] == {k: m[k] for k in METRICS}
            row = table.filter((pl.col("video") == v) & (pl.col("backend") == b)).row(0, named=True)
            assert all(row[k] == m[k] for k in METRICS)
    for b in per["0000"]:
        for k in METRICS:
            vals = [per[v][b][k] for v in per if per[v][b][k] is not None]
            for how, f in (("median", np.median), ("mean", np.mean)):
                want = float(f(vals)) if vals else None
                assert ds[how][b][k] == pytest.approx(want), (how, b, k)
                got = table.filter((pl.col("video") == how) & (pl.col("backend") == b))[k].item()
                assert got == pytest.approx(want)


def test_a_video_runs_as_process_runs_it(batch, root, tmp_path, capfd):
    folder, _, _ = batch
    argv = [
        str(root),
        "--video",
        "0001",
        "--odometry",
        str(root / "trajectories/odometry/0001.txt"),
        "--out",
        str(tmp_path),
        "--name",
        "0001",
        *QUICK,
    ]
    assert process.main(argv) == 0
    capfd.readouterr()
    direct = json.loads((tmp_path / "0001" / "summary.json").read_text())
    assert _strip(json.loads((folder / "0001" / "summary.json").read_text())) == _strip(direct)
    assert pl.read_parquet(folder / "0001" / "hypotheses.parquet").equals(pl.read_parquet(tmp_path / "0001" / "hypotheses.parquet"))


def test_a_broken_video_fails_alone_and_a_rerun_resumes(root, tmp_path, capfd):
    odometry = tmp_path / "odometry"
    shutil.copytree(root / "trajectories/odometry", odometry)
    (odometry / "0001.txt").write_text("not a pose\n")
    rc, _, err = _batch(capfd, root, tmp_path, "--odometry", str(odometry))
    assert rc == 1, err
    assert f"0001: {odometry / '0001.txt'}:1" in err and "batch.log" in err  # which video, what failed, where its log is
    assert "0000 done" in err and (tmp_path / "b/0000/summary.json").is_file()
    merged = pl.scan_parquet(tmp_path / "b/tables/frames/**/*.parquet", hive_partitioning=True).collect()
    assert merged["video"].unique().to_list() == ["0000"]

    shutil.copy(root / "trajectories/odometry/0001.txt", odometry / "0001.txt")  # fixed: the rerun runs 0001 only
    rc, _, err = _batch(capfd, root, tmp_path, "--odometry", str(odometry))
    assert rc == 0, err
    assert "0000: already done" in err and "skipped" in err and "0001 done" in err and "0000 done" not in err
    merged = pl.scan_parquet(tmp_path / "b/tables/frames/**/*.parquet", hive_partitioning=True).collect()
    assert sorted(merged["video"].unique()) == ["0000", "0001"]


def test_a_rerun_with_other_options_runs_the_videos_again(root, tmp_path, capfd):
    odo = ["--odometry", str(root / "trajectories/odometry")]
    rc, _, err = _batch(capfd, root, tmp_path, *odo, "--backend", "averaging")
    assert rc == 0, err
    rc, _, err = _batch(capfd, root, tmp_path, *odo, "--backend", "max-mixture")
    assert rc == 0, err
    assert "already done" not in err and "0000: done with other options (was: --backend averaging" in err and "0001 done" in err
    for v in ("0000", "0001"):
        assert list(json.loads((tmp_path / "b" / v / "summary.json").read_text())["backends"]) == ["max-mixture"]
    rc, _, err = _batch(capfd, root, tmp_path, *odo, "--backend", "max-mixture")
    assert rc == 0 and "0000: already done" in err and "0001: already done" in err, err


def test_a_finished_batch_is_skipped_and_merged_again(batch, root, tmp_path, capfd):
    folder, _, _ = batch
    copy = tmp_path / "b"
    shutil.copytree(folder, copy)
    shutil.rmtree(copy / "tables")
    (copy / "dataset_summary.json").unlink()
    rc, out, err = _batch(capfd, root, tmp_path, "--odometry", str(root / "trajectories/odometry"))
    assert rc == 0, err
    assert "0000: already done" in err and "0001: already done" in err
    assert "[batch]" not in err  # nothing left to run: no Ray started
    assert (copy / "dataset_summary.json").is_file() and "median" in out
    assert pl.scan_parquet(copy / "tables/hypotheses/**/*.parquet", hive_partitioning=True).select(pl.col("video").n_unique()).collect().item() == 2


def test_the_dataset_failures_notebook_runs(batch):
    import nbformat
    from nbclient import NotebookClient

    folder, rc, _ = batch
    assert rc == 0
    repo = Path(__file__).resolve().parents[1]
    nb = nbformat.read(repo / "notebooks" / "dataset_failures.ipynb", as_version=4)
    os.environ["BATCH_FOLDER"] = str(folder)
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(repo / "notebooks")}}).execute()
    finally:
        os.environ.pop("BATCH_FOLDER", None)
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "videos ranked by ambiguity failures" in text and "objects ranked by ambiguity failures" in text
    assert "0000" in text and "0001" in text
    assert f"python -m workbench.failures {folder / '0000'}" in text or f"python -m workbench.failures {folder / '0001'}" in text
    assert (folder / "dataset_failures.png").stat().st_size > 5000


def test_video_selection(capsys):
    have = ["0000", "0048", "0050", "0051"]
    assert select("all", have, "--videos") == have
    assert select("0048-0050", have, "--videos") == ["0048", "0050"]  # 0049 is not there: said, not an error
    assert "--videos 0048-0050: 0049 not in the dataset; running the 2 that are" in capsys.readouterr().err
    assert select("0051,0000,48", have, "--videos") == ["0000", "0048", "0051"]
    with pytest.raises(BatchError, match="0049 is not in the dataset"):
        select("0049", have, "--videos")
    with pytest.raises(BatchError, match="none of the dataset's videos"):
        select("0100-0200", have, "--videos")
    with pytest.raises(BatchError, match="FIRST-LAST"):
        select("0050-0048", have, "--videos")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--video", "0000"], "give --videos"),
        (["--trajectory", "x.txt"], "give --trajectories DIR"),
        (["--save", "x.rrd"], "each run writes its own"),
        (["-n", "0"], "-n 0"),
        (["--scenes", "1"], "not allowed with argument --videos"),
    ],
)
def test_options_refused_before_any_work(root, tmp_path, extra, message, capsys):
    try:
        plan([str(root), "--videos", "all", "--out", str(tmp_path), *extra])
    except SystemExit:  # argparse's own refusals
        assert message in capsys.readouterr().err
    except WorkbenchError as exc:  # BatchError, or the run spec's own SpecError
        assert message in str(exc)
    else:
        pytest.fail(f"{extra} accepted")
    assert not (tmp_path / root.name).exists() or not any((tmp_path / root.name).iterdir())
