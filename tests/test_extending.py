"""README "Extending" is true: a dataset format, a front end and a back end registered from a module
outside the package run through the CLI like the built-ins (issue: one-file extensions)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

from workbench.backend.strategies import make_backend
from workbench.core.errors import WorkbenchError
from workbench.datasets import open_dataset

PLUGINS = Path(__file__).resolve().parent / "plugins"


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=f"{PLUGINS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    return subprocess.run([sys.executable, "-m", "workbench.process", *map(str, args)], capture_output=True, text=True, env=env, timeout=600)


def test_plugin_dataset_frontend_and_backend_run_like_built_ins(tmp_path):
    p = _cli(
        "tiny",
        "--plugin",
        "toy_plugin",
        "--frontend",
        "truth-plus-decoys",
        "--backend",
        "heaviest",
        "--backend",
        "averaging",
        "--backend",
        "max-mixture",
        "--decoy-offset",
        "0.4",
        "--tiny-length",
        "24",
        "--out",
        tmp_path,
        "--name",
        "toy",
        "--no-plots",
    )
    assert p.returncode == 0, p.stderr
    run = tmp_path / "toy"
    s = json.loads((run / "summary.json").read_text())
    assert s["dataset"] == "tiny" and s["frames"] == 24 and s["frontend"] == "truth-plus-decoys"  # the format's own option reached it
    assert s["frontend_model"] == {"decoy_offset_m": 0.4}  # the plug-in's own option reached it from the command line
    hyp = pl.read_parquet(run / "hypotheses.parquet")
    h0, h1 = (hyp.filter(pl.col("hypothesis") == k).sort("frame", "object") for k in (0, 1))
    assert h1.height > 0 and (h1["tx"] - h0["tx"]).abs().max() == pytest.approx(0.4, abs=1e-6)
    ape = {b: m["ape_translation_rmse_m"] for b, m in s["backends"].items()}
    # the heaviest hypothesis is the truth: as good as max-mixture, far better than averaging in the decoys
    assert ape["heaviest"] < 0.5 * ape["averaging"] and ape["heaviest"] < 1.2 * ape["max-mixture"] + 0.01, ape
    ch = pl.read_parquet(run / "choices.parquet").filter(pl.col("backend") == "heaviest")
    assert ch.height > 0 and ch.filter(pl.col("active_online"))["hypothesis"].unique().to_list() == [0]
    from rerun.chunk import RrdReader

    store = RrdReader(str(run / "recording.rrd")).stream().collect()
    cam = pl.from_arrow(store.reader(index="frame", contents="/world/heaviest/camera").to_arrow_table())
    assert cam["frame"].n_unique() == 24


def test_a_plugins_option_is_checked_and_refused_where_it_does_not_run(tmp_path):
    p = _cli("tiny", "--plugin", "toy_plugin", "--frontend", "truth-plus-decoys", "--decoy-offset", "-1", "--out", tmp_path)
    assert p.returncode == 2 and "--decoy-offset -1.0: >= 0" in p.stderr, p.stderr
    p = _cli("tiny", "--plugin", "toy_plugin", "--frontend", "simulated", "--decoy-offset", "0.2", "--out", tmp_path)
    assert p.returncode == 2 and "--decoy-offset is for --frontend truth-plus-decoys, not --frontend simulated" in p.stderr, p.stderr
    p = _cli("tiny", "--plugin", "toy_plugin", "--tiny-length", "1", "--frontend", "simulated", "--out", tmp_path)
    assert p.returncode == 2 and "--tiny-length 1: >= 2" in p.stderr, p.stderr
    p = _cli("synthetic", "--plugin", "toy_plugin", "--tiny-length", "5", "--out", tmp_path)
    assert p.returncode == 2 and "--tiny-length is for --format tiny, not this dataset, of format synthetic" in p.stderr, p.stderr
    assert not any(tmp_path.iterdir())  # refused before any work


def test_unknown_names_list_the_known_ones(tmp_path):
    with pytest.raises(WorkbenchError, match="unknown back end 'nope'; known: max-mixture, averaging"):
        make_backend("nope", {}, [0.01] * 6)
    with pytest.raises(WorkbenchError, match="unknown dataset format 'nope'; known: synthetic, ycbv, bop"):
        open_dataset("synthetic", format="nope")
    p = _cli("synthetic", "--frontend", "nope", "--out", tmp_path)
    assert p.returncode == 2 and "invalid choice: 'nope'" in p.stderr and "mhpe" in p.stderr
    p = _cli("synthetic", "--plugin", "no_such_module", "--out", tmp_path)
    assert p.returncode == 2 and "--plugin no_such_module: cannot import it" in p.stderr


def test_a_front_end_written_to_the_protocol_and_nothing_more_runs_to_the_end(tmp_path):
    """The Frontend protocol (name, __call__, describe) is all the run reads of a front end: one
    with nothing else runs all its frames and writes its summary (it once raised AttributeError
    on `counts` after the last frame)."""
    import json

    import numpy as np

    from workbench.core.records import PoseHypotheses
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    class Minimal:
        name = "minimal"

        def __call__(self, frame):
            return [PoseHypotheses(o, T[None]) for o, T in frame.gt_object_poses.items()]

        def describe(self):
            return None

    ds = SyntheticDataset(SyntheticConfig(frames=5, seed=1, render=False))
    res = run(RunSpec(ds, Minimal(), backends=("max-mixture",), output=OutputSpec(tmp_path, "m", record=False, plots=False, progress=False)))
    summary = json.loads((res.folder / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["frontend"] == "minimal" and summary["hypotheses_file"] is None
    assert np.isfinite(summary["backends"]["max-mixture"]["ape_translation_rmse_m"])


@pytest.mark.parametrize("where", ["finish", "summary"])
def test_a_back_end_that_raises_at_its_finish_ends_the_run_with_a_valid_recording(tmp_path, monkeypatch, where):
    """An exception in a back end's finish() or in the summary ends the run with that exception, a
    recording `rerun rrd verify` accepts, and no writer process left behind."""
    import multiprocessing
    import subprocess
    import sys
    from pathlib import Path

    from workbench.backend.slam import Isam2Slam
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.run import pipeline
    from workbench.run.spec import OutputSpec, RunSpec

    class Boom(RuntimeError):
        pass

    def boom(*a, **k):
        raise Boom(where)

    monkeypatch.setattr(Isam2Slam if where == "finish" else pipeline, "finish" if where == "finish" else "run_summary", boom)
    ds = SyntheticDataset(SyntheticConfig(frames=4, seed=1))
    with pytest.raises(Boom):
        pipeline.run(RunSpec(ds, "simulated", backends=("max-mixture",), output=OutputSpec(tmp_path, "b", plots=False, progress=False)))
    assert not [p for p in multiprocessing.active_children() if p.name == "rrd-writer"]
    rec = tmp_path / "b" / "recording.rrd"
    v = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rec)], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr[-1000:]
