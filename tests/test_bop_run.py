"""BOP in and out of a run: every run folder gets bop_results.csv, and a BOP results CSV read by
`--frontend bop` reproduces the run that wrote it (issue: one-file extensions, proven by BOP)."""

import json

import numpy as np
import pytest
from incli import call

from workbench.datasets.bop.results import read_bop_results

FRAMES = 12


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "synthetic-bop"
    from workbench import generate

    p = call(generate.main, "synthetic", "--format", "bop", "--frames", FRAMES, "--out", root)
    assert p.returncode == 0, p.stderr
    return root


def _process(root, out, name, *extra):
    from workbench import process

    p = call(
        process.main,
        root,
        "--scene",
        "0",
        "--odometry",
        root / "trajectories/odometry/000000.txt",
        "--backend",
        "max-mixture",
        "--no-record",
        "--no-plots",
        "--out",
        out,
        "--name",
        name,
        *extra,
    )
    assert p.returncode == 0, p.stderr
    return out / name, p.stdout


def test_bop_results_round_trip_through_a_run(bop_root, tmp_path):
    first, _ = _process(bop_root, tmp_path, "sim", "--frontend", "simulated")
    rows, counts = read_bop_results(first / "bop_results.csv")
    assert sum(v for k, v in counts.items() if k.startswith("dropped")) == 0, counts
    s1 = json.loads((first / "summary.json").read_text())
    assert s1["dataset"].startswith("bop") and s1["frames"] == FRAMES
    per_object = {}
    for r in rows:
        per_object[(r.im_id, r.obj_id)] = per_object.get((r.im_id, r.obj_id), 0) + 1
    assert set(per_object.values()) == {5} and {r.scene_id for r in rows} == {0}  # N = 5 per object and image
    assert {r.im_id for r in rows} <= set(range(FRAMES)) and len({r.im_id for r in rows}) >= FRAMES - 1
    # the CSV as the input of another run: same hypotheses, same weights, same result
    second, stdout = _process(bop_root, tmp_path, "bop", "--hypotheses", first / "bop_results.csv")  # --frontend bop recognised from the header
    s2 = json.loads((second / "summary.json").read_text())
    assert s2["frontend"] == "bop"
    back, _ = read_bop_results(second / "bop_results.csv")
    key = lambda r: (r.im_id, r.obj_id, -r.score, tuple(np.round(r.T_co[:3, 3], 6)))  # noqa: E731
    a, b = sorted(rows, key=key), sorted(back, key=key)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.scene_id, x.im_id, x.obj_id) == (y.scene_id, y.im_id, y.obj_id) and x.score == pytest.approx(y.score, rel=1e-9)
        assert np.allclose(x.T_co, y.T_co, atol=1e-9)
    m1, m2 = s1["backends"]["max-mixture"], s2["backends"]["max-mixture"]
    assert m2["ape_translation_rmse_m"] == pytest.approx(m1["ape_translation_rmse_m"], rel=1e-6)
