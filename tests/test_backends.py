import json

import gtsam
import numpy as np
import polars as pl
import pytest
from slam_runs import run_backends

from workbench.backend import (
    BACKENDS,
    Backend,
    BackendSpec,
    FinalChoice,
    default_backends,
)
from workbench.backend.archive import ObservationArchive
from workbench.backend.base import ObservationRecord
from workbench.backend.maxmix import MaxMixture
from workbench.backend.params import (
    BackendParams,
    HybridParams,
    Isam2Params,
    MaxMixtureParams,
    NoiseParams,
)
from workbench.backend.slam import FixedLagSolver, Isam2Solver, X, make_solver
from workbench.backend.strategies import make_backend
from workbench.core.geometry import inv
from workbench.core.records import BackendStep, FrameErrors
from workbench.core.summary import METRICS
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec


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
    assert np.array_equal(a["random"].cameras(), b["random"].cameras())  # the same seed, the same branches and trajectory
    assert [r.chosen for r in a["random"].observations()] == [r.chosen for r in b["random"].observations()]
    chosen = [r.chosen for r in a["single"].observations()]
    assert len(chosen) > 40 and set(chosen) == {0} and set(a["single"].final_active()) == {0}
    assert len({r.chosen for r in a["random"].observations()}) == 5  # random draws every branch
    assert not np.allclose(a["random"].cameras(), a["single"].cameras())


def test_run_folder_summary_matches_evo_on_tum_files(tmp_path):
    from evo.core import metrics
    from evo.tools import file_interface

    ds = SyntheticDataset(SyntheticConfig(frames=40, seed=2, render=False))
    res = run(RunSpec(ds, "simulated", output=OutputSpec(tmp_path, "r", record=False, progress=False)))
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["dataset"] == "synthetic" and summary["frames"] == 40 and summary["seed"] == 0
    assert set(summary["backends"]) == set(default_backends())
    gt = file_interface.read_tum_trajectory_file(str(tmp_path / "r/trajectories/ground_truth.tum"))
    for name, vals in summary["backends"].items():
        assert set(vals) == set(METRICS)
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
    from workbench.core.summary import read_summary, summary_json

    assert summary_json(res.summary) == summary and read_summary(tmp_path / "r" / "summary.json") == res.summary  # one typed record, both ways


def test_evo_command_line_agrees(tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    ds = SyntheticDataset(SyntheticConfig(frames=30, seed=1, render=False))
    run(RunSpec(ds, "simulated", backends=("max-mixture",), output=OutputSpec.quiet(tmp_path, "r")))
    evo_ape = Path(sys.executable).parent / "evo_ape"
    if not evo_ape.exists():
        evo_ape = shutil.which("evo_ape")
    out = subprocess.run(
        [str(evo_ape), "tum", str(tmp_path / "r/trajectories/ground_truth.tum"), str(tmp_path / "r/trajectories/max-mixture.tum"), "--no_warnings"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rmse = float(next(line.split()[1] for line in out.splitlines() if line.strip().startswith("rmse")))
    summary = json.loads((tmp_path / "r/summary.json").read_text())
    assert rmse == pytest.approx(summary["backends"]["max-mixture"]["ape_translation_rmse_m"], rel=1e-3)


# --- the Backend protocol, solver capabilities, per-back-end parameters


class DeadReckoning:
    """A `Backend` written from scratch (no SlamBase, no gtsam): the odometry composed, each
    object where the first hypothesis of its first view puts it, hypothesis 0 always "chosen",
    and made-up Mahalanobis distances, so a table that shows them can only have read them here."""

    def __init__(self):
        self.name = "dead-reckoning"
        self.seconds: list[float] = []
        self.faults: list[str] = []
        self.archive = ObservationArchive()
        self._cams: list[np.ndarray] = []
        self._lms: dict[str, np.ndarray] = {}
        self._recs: list[ObservationRecord] = []
        self._odo0 = None

    def step(self, frame, hypotheses, first_pose=None):
        if self._odo0 is None:
            self._odo0 = inv(frame.odometry_pose)
        T_wc = first_pose @ self._odo0 @ frame.odometry_pose
        for h in hypotheses:
            self._lms.setdefault(h.object, T_wc @ h.poses[0])
            self._recs.append(ObservationRecord(frame.index, len(self._cams), h.object, MaxMixture(h.poses, 0.01 * np.eye(6)), 0, 0, 0))
        if frame.index == 3:
            self.faults.append("frame 3: made up")
        self._cams.append(T_wc)
        self.seconds.append(0.001 * len(self._cams))
        return BackendStep(
            T_wc, dict(self._lms), {h.object: 0 for h in hypotheses}, {h.object: None for h in hypotheses}, False, [], FrameErrors(), self.seconds[-1]
        )

    def finish(self):
        pass

    def cameras(self):
        return np.stack(self._cams)

    def landmarks(self):
        return dict(self._lms)

    def observations(self):
        return iter(self._recs)

    def final_choices(self):
        for r in self._recs:
            n = r.mixture.n_hypotheses
            yield FinalChoice(r.frame, r.object, n, None, 0, n - 1, tuple(r.frame + j / 10 for j in range(n)))


@pytest.fixture
def dead_reckoning():
    BACKENDS.register("dead-reckoning", BackendSpec(lambda ctx: DeadReckoning(), (1, 2, 3), default=False))
    yield
    BACKENDS.unregister("dead-reckoning")


def test_a_backend_from_scratch_runs_through_the_pipeline(tmp_path, dead_reckoning):
    assert isinstance(DeadReckoning(), Backend)
    ds = SyntheticDataset(SyntheticConfig(frames=20, seed=2, render=False))
    res = run(RunSpec(ds, "simulated", backends=("dead-reckoning", "odometry"), output=OutputSpec.quiet(tmp_path, "r")))
    fake, odo = res.backends["dead-reckoning"], res.backends["odometry"]
    # odometry alone on iSAM2 is the composed odometry: the same trajectory and APE
    assert np.allclose(fake.cameras(), odo.cameras(), atol=1e-6)
    s = res.summary
    m, mo = s.backends["dead-reckoning"], s.backends["odometry"]
    assert m.ape_translation_rmse_m == pytest.approx(mo.ape_translation_rmse_m, abs=1e-6) and m.ape_translation_rmse_m > 0.01
    assert m.seconds_per_frame == pytest.approx(0.001 * 10.5)  # the mean of what it reported: 1..20 ms
    assert s.numerical_faults == {"dead-reckoning": ["frame 3: made up"]}
    ch = pl.read_parquet(tmp_path / "r" / "choices.parquet")
    assert set(ch["backend"]) == {"dead-reckoning"}  # odometry adds no observations
    n_obs = sum(1 for _ in fake.observations())
    assert ch.height == 5 * n_obs and n_obs > 40
    assert (ch["active_online"] == (ch["hypothesis"] == 0)).all() and (ch["active_final"] == (ch["hypothesis"] == 4)).all()
    assert np.allclose(ch["mahalanobis"].to_numpy(), ch["frame"].to_numpy() + ch["hypothesis"].to_numpy() / 10)
    fr = pl.read_parquet(tmp_path / "r" / "frames.parquet").filter(pl.col("backend") == "dead-reckoning").sort("frame")
    assert np.allclose(fr["seconds"].to_numpy(), 0.001 * np.arange(1, 21))


def test_built_in_backends_satisfy_the_protocol_and_report_their_choices():
    ds, bes, _ = run_backends(25, 1, ["max-mixture", "hybrid", "averaging"])
    for name, b in bes.items():
        assert isinstance(b, Backend) and b.name == name
        recs = list(b.observations())
        got = list(b.final_choices())
        assert len(got) == len(recs) > 40
        assert [(c.frame, c.object) for c in got] == [(r.frame, r.object) for r in recs]
        assert all(len(c.mahalanobis) == c.n_hypotheses == 5 and c.null_index is None for c in got)
        if name == "averaging":  # picks no component
            assert all(c.active_final is None and c.active_online is None for c in got)
        else:  # the chosen component fits the final estimate: a small distance, the smallest or near it
            d = np.array([c.mahalanobis[c.active_final] for c in got])
            assert np.median(d) < 3.0, np.median(d)
            excess = d - np.array([min(c.mahalanobis) for c in got])  # over the nearest component's
            assert np.mean(excess <= 0.5) > 0.8, (name, np.sort(excess)[-10:])
            assert [c.active_final for c in got] == b.final_active()


def test_solvers_say_what_they_can_do():
    p = Isam2Params(smoother="fixed-lag", lag=1.0)
    full, lag = make_solver(Isam2Params()), make_solver(p)
    assert isinstance(full, Isam2Solver) and (full.can_rebuild, full.marginalises) == (True, False)
    assert isinstance(lag, FixedLagSolver) and (lag.can_rebuild, lag.marginalises) == (False, True)
    with pytest.raises(RuntimeError, match="cannot be rebuilt"):
        lag.rebuild(gtsam.NonlinearFactorGraph(), gtsam.Values())
    with pytest.raises(ValueError, match="unknown smoother"):
        make_solver(Isam2Params(smoother="batch"))
    # what the flags mean for the back end: a marginalising one keeps the latest online estimate
    # only, archives what it is done with and knows which cameras left
    ds = SyntheticDataset(SyntheticConfig(frames=60, seed=0, render=False))
    fe = SimulatedFrontend(ds.models)
    slams = {
        k: make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), BackendParams(isam2=q))
        for k, q in (("full", Isam2Params()), ("lag", p))
    }
    for f in ds:
        h = fe(f)
        for s in slams.values():
            s.step(f, h, ds.camera_poses[0])
    full, lag = slams["full"], slams["lag"]
    assert len(full.online_cameras) == 60 and len(full.archive) == 0 and len(full._all) > 60
    assert len(lag.online_cameras) == 1 and len(lag.archive) > 50 and len(lag._all) == 0
    assert lag.solver.is_marginalised(X(0)) and not lag.solver.is_marginalised(X(59)) and not full.solver.is_marginalised(X(0))


def test_a_solver_that_cannot_rebuild_recovers_without_history():
    """The flag, not the type, decides: an Isam2Solver that says it cannot rebuild takes the
    fixed-lag path after a failed update (the camera alone; no factors kept)."""

    class NoHistory(Isam2Solver):
        can_rebuild = False
        calls = 0

        def update(self, graph, values, stamp, landmarks, remove):
            self.calls += 1
            if self.calls == 11:  # frame 10's update
                raise RuntimeError("Indeterminant linear system detected (made up)")
            return super().update(graph, values, stamp, landmarks, remove)

        def rebuild(self, graph, values):
            raise AssertionError("rebuilt a solver that cannot")

    ds = SyntheticDataset(SyntheticConfig(frames=20, seed=0, render=False))
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas())
    slam.solver = NoHistory(slam.params)
    fe = SimulatedFrontend(ds.models)
    for f in ds:
        slam.step(f, fe(f), ds.camera_poses[0])
    assert slam.solver.calls == 21  # 20 frames and the failed one's camera alone
    slam.finish()
    assert len(slam.faults) == 1 and "frame 10" in slam.faults[0]
    assert len(slam._all) == 0 and 10 not in {r.frame for r in slam.observations()}
    assert np.linalg.norm(slam.cameras()[-1][:3, 3] - ds.camera_poses[19][:3, 3]) < 0.3


def test_each_backend_gets_its_own_parameters():
    # the old SlamParams defaults, and the CLI's
    assert BackendParams() == BackendParams(
        NoiseParams(0.2, 0.03, 1e-4),
        Isam2Params(0.05, 1, 3, 30, "auto", 10.0, 1),
        HybridParams(5, window=3, reopen_gate=22.46, init_views=5, fix_threshold=0.99, relinearize_every=5, final_iterations=3, switch_window=30),
    )
    from workbench.run.cli import build_parser, spec_from_args

    spec = spec_from_args(build_parser().parse_args(["synthetic", "--backend", "hybrid", "--backend", "max-mixture"]))
    assert spec.isam2 == Isam2Params() and spec.backend_options == {"hybrid": HybridParams(), "max-mixture": MaxMixtureParams()}
    ds = SyntheticDataset(SyntheticConfig(frames=2, seed=0, render=False))
    p = BackendParams(NoiseParams(rotation_sigma=0.1), Isam2Params(switch_window=7), HybridParams(leaves=2, switch_window=4))
    mm, hy = (make_backend(n, ds.models, ds.odometry_noise.sigmas(), p) for n in ("max-mixture", "hybrid"))
    assert mm.params is p.isam2 and mm.params.switch_window == 7 and hy.params is p.hybrid and hy.params.switch_window == 4
    d = ds.models["mug"].diameter
    for b in (mm, hy):
        assert np.allclose(np.diag(b.strategy.covariance("mug")), [0.01] * 3 + [(0.03 * d) ** 2] * 3)


def test_swapped_components_are_the_factors_in_the_solver_and_fit_the_final_estimate():
    """Max-mixture's swap: each observation's factor in iSAM2 is its installed component as a
    between-factor (the replaced ones removed), and after the final re-checks the installed
    component is the one ahead at the final estimate."""
    ds = SyntheticDataset(SyntheticConfig(frames=80, seed=2, render=False))
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), options=MaxMixtureParams(factor="swap"))
    fe = SimulatedFrontend(ds.models)
    swapped = 0
    for f in ds:
        before = {id(r): r.component for r in slam.records}
        slam.step(f, fe(f), ds.camera_poses[0])
        swapped += sum(before.get(id(r), r.component) != r.component for r in slam.records)
    slam.finish()
    graph = slam.solver.isam.getFactorsUnsafe()
    live = [graph.at(i) for i in range(graph.size()) if graph.exists(i)]
    recs = list(slam.observations())
    assert swapped > 0 and len(live) == len(recs) + 80  # one factor per observation and one per camera (prior, odometry)
    for r in recs:
        f = graph.at(r.factor_index)
        assert isinstance(f, gtsam.BetweenFactorPose3) and f.keys() == [X(r.camera), slam.landmark_keys[r.object]]
        assert np.allclose(f.measured().matrix(), r.mixture.measurements[r.component].matrix())
    agree = np.mean([r.component == a for r, a in zip(recs, slam.final_active())])
    assert agree > 0.99, agree


def test_auto_smoother_is_full_isam2_for_a_short_run_and_fixed_lag_for_a_long_one(monkeypatch):
    from workbench.backend import params

    assert Isam2Params().for_length(params.LONG_RUN_FRAMES) == (
        Isam2Params(smoother="isam2"),
        f"auto: {params.LONG_RUN_FRAMES:,} frames <= {params.LONG_RUN_FRAMES:,}",
    )
    assert Isam2Params(smoother="isam2").for_length(10**6) == (Isam2Params(smoother="isam2"), None)  # asked for: kept
    monkeypatch.setattr(params, "LONG_RUN_FRAMES", 25)
    said: list[str] = []
    for frames, kind in ((25, "isam2"), (40, "fixed-lag")):
        ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=0, render=False))
        res = run(RunSpec(ds, "simulated", backends=("max-mixture",), output=OutputSpec.none()), said.append)
        assert res.summary.smoother.kind == kind and res.summary.smoother.chosen.startswith(f"auto: {frames} frames")
        slam = res.backends["max-mixture"]
        assert slam.solver.marginalises == (kind == "fixed-lag")
        assert slam._installs == (kind == "fixed-lag")  # --max-mixture-factor auto: swap on the fixed-lag smoother, custom on full iSAM2
        assert res.summary.options["isam2"]["smoother"] == "auto"  # what was asked stays on record
    assert [line for line in said if line.startswith("smoother:")] == [
        "smoother: fixed-lag over the last 10 s (auto: 40 frames > 25; --smoother isam2 for full smoothing, the paper's, slower per frame)"
    ]


def test_a_swap_found_again_at_the_end_installs_the_newer_finding():
    """Max-mixture's swap: a finding the last frame's re-check queued for an observation, then
    found otherwise by the final re-check, is replaced by the final one (before issue 41 the first,
    stale finding was installed: one final iteration kept it)."""
    ds = SyntheticDataset(SyntheticConfig(frames=40, seed=2, render=False))
    params = BackendParams(isam2=Isam2Params(final_iterations=1))
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), params, options=MaxMixtureParams(factor="swap"))
    fe = SimulatedFrontend(ds.models)
    for f in ds:
        slam.step(f, fe(f), ds.camera_poses[0])
    # an observation whose queued finding (standing in for the last frame's re-check's) the final estimate will not keep
    rec = next(
        r
        for r in slam.records
        if r.mixture.n_hypotheses >= 3
        and r.component == slam.active(r, slam.solver.pose(X(r.camera)), slam.solver.pose(slam.landmark_keys[r.object]))
    )
    stale = next(j for j in range(rec.mixture.n_hypotheses) if j != rec.component)
    slam._rechecked(rec, stale)
    slam.finish()
    cams, lms = slam.cameras(), slam.landmarks()
    assert rec.component != stale and rec.component == slam.active(rec, cams[rec.camera], lms[rec.object])


def test_the_final_switches_are_in_the_tables_the_failures_and_the_recording(tmp_path):
    """The box's early views favour a flipped look-alike; the truth alone arrives later, once the
    early views have left max-mixture's re-check window (5 observations): the final re-check
    switches them, and switches.parquet, `failures` and the recording's log say so, at the end."""
    from rerun.chunk import RrdReader
    from slam_runs import Mutated, late_evidence

    from workbench.analysis.failures import find_failures
    from workbench.core import entities as E

    mutate, seen = late_evidence()
    ds = SyntheticDataset(SyntheticConfig(frames=60, seed=3, render=False))
    fe = Mutated(SimulatedFrontend(ds.models), mutate)
    out = OutputSpec(out=tmp_path, name="r", plots=False, progress=False)
    res = run(RunSpec(ds, fe, backends=("max-mixture",), seed=3, isam2=Isam2Params(switch_window=5), output=out))
    folder = res.folder
    sw = pl.read_parquet(folder / "switches.parquet")
    final = sw.filter(pl.col("final") & (pl.col("object") == "box"))
    early = set(seen[:10])
    assert final.height >= 5 and set(final["observed_at"]) <= early, final
    assert (final["new"] == 1).all() and (final["frame"] == len(ds) - 1).all()
    f = find_failures(folder)
    at_end = f.switched.filter(pl.col("at_end").fill_null(False) & (pl.col("object") == "box"))
    assert set(at_end["frame"]) == set(final["observed_at"]) and (at_end["final"] == 1).all()
    texts = []  # every log row (a query by frame would show one row per frame)
    for chunk in RrdReader(str(folder / "recording.rrd")).stream():
        if str(chunk.entity_path) == f"/{E.LOG}":
            b = pl.from_arrow(chunk.to_record_batch())
            texts += [t for c in b.columns if c.endswith("TextLog:text") for v in b[c].drop_nulls().to_list() for t in v]
    said = [t for t in texts if t.startswith(f"at the end (frame {len(ds) - 1}): max-mixture: box (observed at frame")]
    assert len(said) == final.height, said
