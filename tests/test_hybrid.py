"""The hybrid back end: one discrete mode per observation, solved by GTSAM's HybridSmoother."""

import json

import numpy as np
import polars as pl
import pytest
from slam_runs import run_backends

from workbench.analysis.tables import backend_view
from workbench.backend.maxmix import NullHypothesis
from workbench.core.records import PoseHypotheses
from workbench.core.summary import METRICS
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatorConfig
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec

# Every wrong hypothesis spurious (no symmetric look-alikes) and the near-truth one always there:
# each observation has exactly one right mode, the oracle's.
UNAMBIGUOUS = SimulatorConfig(inclusion_rate=1.0, spurious_fraction=1.0, seed=4)


def _modes(slam) -> dict:
    """(frame, object) -> final mode; records of different back ends need not be in the same order."""
    return {(r.frame, r.object): m for r, m in zip(slam.records, slam.final_active())}


def _run(frames, seed, names, sim, null=None, mutate=None):
    _, bes, m = run_backends(frames, seed, names, sim, null, mutate)
    return bes, {n: v["ape_translation_rmse_m"] for n, v in m.items()}


@pytest.fixture(scope="module")
def unambiguous():
    return _run(60, 3, ["hybrid", "max-mixture", "oracle", "odometry"], UNAMBIGUOUS)


def test_hybrid_picks_the_true_mode(unambiguous):
    bes, ape = unambiguous
    truth = {(r.frame, r.object): r.chosen for r in bes["oracle"].records}
    modes = _modes(bes["hybrid"])
    assert modes.keys() == truth.keys() and len(modes) > 200
    right = np.mean([modes[k] == truth[k] for k in truth])
    assert right > 0.97, right
    assert ape["hybrid"] < 1.2 * ape["oracle"] and ape["hybrid"] < 0.1 * ape["odometry"], ape


def test_hybrid_matches_max_mixture_where_modes_are_unambiguous(unambiguous):
    bes, ape = unambiguous
    hyb, mm = _modes(bes["hybrid"]), _modes(bes["max-mixture"])
    same = np.mean([hyb[k] == mm[k] for k in mm])
    assert same > 0.97, same
    assert ape["hybrid"] == pytest.approx(ape["max-mixture"], rel=0.2), ape


def test_hybrid_null_mode_takes_hypotheses_that_are_all_wrong():
    # every 4th view of the can (not its first) gets five hypotheses 1.5 m (2.5 diameters) off: with the
    # null component the hybrid explains them by the null mode (index N) instead of bending the map
    def corrupt(frame, hyps):
        out = []
        for h in hyps:
            if h.object == "can" and frame.index % 4 == 2:
                P = h.poses.copy()
                P[:, :3, 3] += np.array([0.0, 0.0, 3 * 0.5])
                h = PoseHypotheses(h.object, P)
            out.append(h)
        return out

    ds, bes, _ = run_backends(60, 3, ["hybrid"], UNAMBIGUOUS, NullHypothesis(), corrupt)
    hyb = bes["hybrid"]
    modes = hyb.final_active()
    bad = [m for r, m in zip(hyb.records, modes) if r.object == "can" and r.frame % 4 == 2]
    good = [m for r, m in zip(hyb.records, modes) if not (r.object == "can" and r.frame % 4 == 2)]
    assert len(bad) > 5 and np.mean([m == 5 for m in bad]) > 0.9, bad
    assert np.mean([m == 5 for m in good]) < 0.05
    # the map is not bent: the can stays where its true views put it, within a tenth of its diameter
    # (a quarter of its views are 1.5 m off: followed, they would pull it a good part of that)
    err = np.linalg.norm(hyb.landmarks()["can"][:3, 3] - ds.gt_landmarks["can"][:3, 3])
    assert err < 0.1 * ds.models["can"].diameter, err


def test_hybrid_in_a_run_writes_every_output(tmp_path):
    ds = SyntheticDataset(SyntheticConfig(frames=25, seed=1))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture", "hybrid"), output=OutputSpec(tmp_path, "r", progress=False)))
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert set(summary["backends"]["hybrid"]) == set(METRICS)
    assert summary["backends"]["hybrid"]["ape_translation_rmse_m"] < 0.2
    assert (tmp_path / "r" / "trajectories" / "hybrid.tum").read_text().count("\n") == 25
    hyp = backend_view(tmp_path / "r", "hybrid")
    per_obs = hyp.group_by("frame", "object").agg(pl.col("active_final").sum().alias("n"), pl.col("active_online").sum().alias("m"))
    assert per_obs.height > 50 and (per_obs["n"] == 1).all() and (per_obs["m"] == 1).all()  # one chosen mode each
    modes = res.backends["hybrid"].final_active()
    chosen = hyp.filter(pl.col("active_final")).sort("frame", "object")["hypothesis"].to_list()
    recs = sorted(zip(((r.frame, r.object) for r in res.backends["hybrid"].records), modes))
    assert chosen == [m for _, m in recs]

    from rerun.chunk import RrdReader

    store = RrdReader(str(tmp_path / "r" / "recording.rrd")).stream().collect()
    t = pl.from_arrow(store.reader(index="frame", contents="/errors/camera_translation_m/hybrid").to_arrow_table())
    assert t.height == 25
    h3 = pl.from_arrow(store.reader(index="frame", contents="/world/hybrid/camera/hypotheses/**").to_arrow_table())
    assert any(c.endswith(":Transform3D:translation") for c in h3.columns)


def _early_modes(bes, name, seen, early=10):
    """The final modes of the box's first `early` observations (frame order)."""
    slam = bes[name]
    first = set(seen[:early])
    return [m for r, m in zip(slam.records, slam.final_active()) if r.object == "box" and r.frame in first]


def test_the_hybrid_revisits_an_early_mode_that_later_views_contradict():
    """60 frames; the box's first 10 views favour a flipped look-alike (0.7 against the truth's
    0.3), every later view holds the truth alone: the hybrid re-opens the early committed modes
    that the estimate puts beyond the gate and ends with the true one. Committing each frame's
    modes for good (window 0, no gate: the hybrid before issue 41) keeps the wrong ones."""
    from slam_runs import late_evidence

    from workbench.backend.params import HybridParams

    mutate, seen = late_evidence()
    _, bes, ape = run_backends(60, 3, ["hybrid", "max-mixture"], UNAMBIGUOUS, mutate=mutate)
    late = _early_modes(bes, "hybrid", seen)
    assert len(late) == 10 and late == [1] * 10, late
    assert _early_modes(bes, "max-mixture", seen) == [1] * 10
    assert bes["hybrid"].reopened >= 1
    mutate, seen = late_evidence()
    _, old, _ = run_backends(60, 3, ["hybrid"], UNAMBIGUOUS, mutate=mutate, options={"hybrid": HybridParams(window=0, reopen_gate=0.0)})
    assert _early_modes(old, "hybrid", seen).count(0) >= 8, _early_modes(old, "hybrid", seen)
