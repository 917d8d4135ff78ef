import json

import numpy as np
import pytest

from slam_runs import run_backends

from workbench.backend import default_backends
from workbench.backend.params import BackendParams, HybridParams, Isam2Params, NoiseParams
from workbench.backend.strategies import make_backend
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.pipeline import SUMMARY_KEYS, RunConfig, run


def _run_all(frames, seed, names):
    return run_backends(frames, seed, names)


@pytest.mark.parametrize("seed", [0, 1])
def test_max_mixture_beats_random_and_averaging(seed):
    _, bes, m = _run_all(300, seed, ["max-mixture", "averaging", "random", "odometry"])
    ape = {n: v["ape_translation_rmse_m"] for n, v in m.items()}
    assert ape["max-mixture"] < 0.7 * ape["averaging"], ape
    assert ape["max-mixture"] < 0.5 * ape["random"], ape
    assert ape["max-mixture"] < 0.1 * ape["odometry"], ape
    # the max-mixture used more than one branch: ambiguity was resolved, not ignored
    act = bes["max-mixture"].final_active()
    assert len(act) > 500 and set(act) == {0, 1, 2, 3, 4}


def test_random_is_seeded_and_single_uses_branch_zero():
    _, a, ma = _run_all(30, 5, ["random", "single"])
    _, b, mb = _run_all(30, 5, ["random", "single"])
    assert ma == mb
    assert not np.allclose(a["random"].cameras(), a["single"].cameras())


def test_run_folder_summary_matches_evo_on_tum_files(tmp_path):
    from evo.core import metrics
    from evo.tools import file_interface

    ds = SyntheticDataset(SyntheticConfig(frames=40, seed=2, render=False))
    res = run(ds, RunConfig(out=tmp_path, name="r", record=False, progress=False))
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["dataset"] == "synthetic" and summary["frames"] == 40 and summary["seed"] == 0
    assert set(summary["backends"]) == set(default_backends())
    gt = file_interface.read_tum_trajectory_file(str(tmp_path / "r/trajectories/ground_truth.tum"))
    for name, vals in summary["backends"].items():
        assert set(vals) == set(SUMMARY_KEYS)
        est = file_interface.read_tum_trajectory_file(str(tmp_path / f"r/trajectories/{name}.tum"))
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((gt, est))
        assert vals["ape_translation_rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-4, abs=1e-6)
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
        rpe.process_data((gt, est))
        assert vals["rpe_translation_rmse_m"] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-4, abs=1e-6)
    for p in ("camera_error_running_mean.png", "landmark_error.png", "top_view.png"):
        assert (tmp_path / "r" / "plots" / p).stat().st_size > 10_000
    assert summary["backends"]["odometry"]["landmark_translation_mean_m"] is None
    assert res.summary == summary


def test_evo_command_line_agrees(tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    ds = SyntheticDataset(SyntheticConfig(frames=30, seed=1, render=False))
    run(ds, RunConfig(out=tmp_path, name="r", backends=("max-mixture",), record=False, plots=False, progress=False))
    evo_ape = Path(sys.executable).parent / "evo_ape"
    if not evo_ape.exists():
        evo_ape = shutil.which("evo_ape")
    out = subprocess.run(
        [str(evo_ape), "tum", str(tmp_path / "r/trajectories/ground_truth.tum"), str(tmp_path / "r/trajectories/max-mixture.tum"), "--no_warnings"],
        capture_output=True, text=True, check=True,
    ).stdout
    rmse = float(next(line.split()[1] for line in out.splitlines() if line.strip().startswith("rmse")))
    summary = json.loads((tmp_path / "r/summary.json").read_text())
    assert rmse == pytest.approx(summary["backends"]["max-mixture"]["ape_translation_rmse_m"], rel=1e-3)


def test_each_backend_gets_its_own_parameters():
    # the old SlamParams defaults, and the CLI's
    assert BackendParams() == BackendParams(NoiseParams(0.2, 0.03, 1e-4), Isam2Params(0.05, 1, 3, 30, "isam2", 10.0, 1), HybridParams(5, 5, 0.99, 10, 3, 30))
    from workbench.process import build_parser

    args = build_parser().parse_args(["synthetic"])
    assert (args.hybrid_leaves, args.lag, args.smoother, args.keyframe_every) == (5, 10.0, "isam2", 1)
    ds = SyntheticDataset(SyntheticConfig(frames=2, seed=0, render=False))
    p = BackendParams(NoiseParams(rotation_sigma=0.1), Isam2Params(switch_window=7), HybridParams(leaves=2, switch_window=4))
    mm, hy = (make_backend(n, ds.models, ds.odometry_noise.sigmas(), p) for n in ("max-mixture", "hybrid"))
    assert mm.params is p.isam2 and mm.params.switch_window == 7 and hy.params is p.hybrid and hy.params.switch_window == 4
    d = ds.models["mug"].diameter
    for b in (mm, hy):
        assert np.allclose(np.diag(b.strategy.covariance("mug")), [0.01] * 3 + [(0.03 * d) ** 2] * 3)
