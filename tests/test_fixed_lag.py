"""Bounded back-end cost: the fixed-lag smoother marginalises old cameras but keeps the landmarks, so
an object seen again long after its first view still gets its factor (issue: whole datasets)."""

import numpy as np
import polars as pl
import pytest

from workbench.analysis.tables import final_choices
from workbench.backend.archive import ObservationArchive
from workbench.backend.params import BackendParams, Isam2Params
from workbench.backend.slam import FixedLagSolver, X
from workbench.backend.strategies import make_backend
from workbench.core.metrics import trajectory_metrics
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend

FRAMES = 240
LAG = 1.0  # seconds: 10 frames of the built-in scene (10 fps)


def _run(smoother: str, archive: ObservationArchive | None = None, retire: bool = True, live: list | None = None):
    ds = SyntheticDataset(SyntheticConfig(frames=FRAMES, seed=4, render=False))
    fe = SimulatedFrontend(ds.models)
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas(), BackendParams(isam2=Isam2Params(smoother=smoother, lag=LAG)))
    if archive is not None:
        slam.archive = archive
    if not retire:
        slam._retire = lambda: None  # keep every observation live: the reference for the archive
    for f in ds:
        slam.step(f, fe(f), ds.camera_poses[0])
        if live is not None:
            live.append(len(slam.records))
    slam.finish()
    ape = trajectory_metrics(np.arange(FRAMES) / ds.cfg.fps, slam.cameras(), ds.camera_poses[:FRAMES])["ape_translation_rmse_m"]
    return ds, slam, ape


@pytest.fixture(scope="module")
def runs():
    return _run("fixed-lag"), _run("isam2")


def test_landmarks_stay_usable_after_their_first_view_leaves_the_window(runs):
    (ds, slam, ape), _ = runs
    assert isinstance(slam.solver, FixedLagSolver) and not slam.faults, slam.faults
    fps = ds.cfg.fps
    late = 0
    for obj in slam.landmark_keys:
        frames = sorted(r.frame for r in slam.observations() if r.object == obj)
        late += sum(f > frames[0] + 3 * LAG * fps for f in frames)  # observed again well after the first view was marginalised
    assert late > 100
    # old cameras left the window, the landmarks did not; the window stays about lag x rate
    window = slam.solver.smoother.calculateEstimate()
    assert X(0) not in set(window.keys()) and all(k in set(window.keys()) for k in slam.landmark_keys.values())
    assert window.size() <= LAG * fps + len(slam.landmark_keys) + 3
    assert len(slam.cameras()) == FRAMES  # marginalised cameras keep their last estimate
    gt = ds.gt_landmarks
    err = [np.linalg.norm(T[:3, 3] - gt[n][:3, 3]) for n, T in slam.landmarks().items()]
    assert max(err) < 0.1, err  # measured 0.006-0.019 m


def test_fixed_lag_accuracy_near_full_smoothing(runs):
    (_, _, ape_fl), (_, _, ape_full) = runs
    assert ape_fl < 1.5 * ape_full + 0.01, (ape_fl, ape_full)


def test_retired_observations_give_the_same_final_choices_from_disk(tmp_path):
    """Observations whose camera left the window and that no re-check will visit are archived
    (spilled to disk in chunks): the live set stays bounded and choices.parquet's rows are the
    ones a run keeping everything live computes."""
    live: list[int] = []
    spill = tmp_path / "archive"
    _, slam, _ = _run("fixed-lag", ObservationArchive(spill, chunk=50), live=live)
    _, ref, _ = _run("fixed-lag", retire=False)
    assert len(slam.archive) > 500 and len(list(spill.glob("chunk-*.npz"))) >= 10
    window = slam.params.switch_window * len(slam.landmark_keys)
    assert max(live) <= window + 3 * LAG * 10 * len(slam.landmark_keys), max(live)
    assert live[-1] <= live[FRAMES // 2] + 5  # flat, not growing with the sequence
    assert len(ref.records) > 4 * live[-1]
    got, want = (final_choices(s).sort("frame", "object", "hypothesis") for s in (slam, ref))
    assert got.height == want.height > 3000 and got.equals(want)
    assert got["active_final"].sum() == got.select(pl.col("frame"), pl.col("object")).unique().height  # one active component each
    slam.archive.remove_files()
    assert not spill.exists()


def test_a_fixed_lag_run_writes_every_observation_to_choices(tmp_path):
    """Through the pipeline: archived observations reach choices.parquet (same rows as a full
    iSAM2 run has, values at its own final estimate) and the archive leaves nothing behind."""
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    # what a killed earlier run into the same folder left: its parts must not join this run's tables
    stale = tmp_path / "fixed-lag" / "parts"
    (stale / "archive-max-mixture").mkdir(parents=True)
    (stale / "archive-max-mixture" / "chunk-000007.npz").write_bytes(b"left over")
    pl.DataFrame({"frame": [9999], "object": ["mug"], "hypothesis": [0]}).cast({"frame": pl.Int64, "hypothesis": pl.Int64}).write_parquet(
        stale / "hypotheses-009999.parquet"
    )
    out = {}
    for smoother in ("fixed-lag", "isam2"):
        ds = SyntheticDataset(SyntheticConfig(frames=100, seed=4, render=False))
        res = run(
            RunSpec(
                ds,
                "simulated",
                backends=("max-mixture", "averaging"),
                isam2=Isam2Params(smoother=smoother, lag=LAG),
                output=OutputSpec.quiet(tmp_path, smoother),
            )
        )
        out[smoother] = (res, pl.read_parquet(tmp_path / smoother / "choices.parquet"))
    (fl, got), (_, want) = out["fixed-lag"], out["isam2"]
    assert all(len(s.archive) > 250 for s in fl.backends.values())  # all but the last LAG seconds' observations retired
    key = ["backend", "frame", "object", "hypothesis"]
    assert got.select(key).equals(want.select(key)) and got.height > 2500
    mm = got.filter(pl.col("backend") == "max-mixture")
    assert mm["active_final"].sum() == mm.select("frame", "object").unique().height
    # the archived rows hold real values: the active components fit the final estimate as well as
    # full smoothing's do, and mostly the same components are active
    act = {n: t.filter((pl.col("backend") == "max-mixture") & pl.col("active_final")) for n, t in (("fl", got), ("full", want))}
    assert act["fl"]["mahalanobis"].median() < 1.5 * act["full"]["mahalanobis"].median() + 0.5
    assert act["fl"]["hypothesis"].eq(act["full"]["hypothesis"]).mean() > 0.9
    assert not stale.exists()
    assert pl.read_parquet(tmp_path / "fixed-lag" / "hypotheses.parquet")["frame"].max() == 99
