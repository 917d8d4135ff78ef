"""Bad-input corpus, numerical faults, kill safety, determinism (issue: hardening)."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
import polars as pl
import pytest
from corpus import CASES, make_base, run_case

from workbench.backend.strategies import make_backend
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec

RERUN = str(Path(sys.executable).parent / "rerun")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_base(tmp_path_factory.mktemp("corpus") / "base")


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_corpus(case, base, tmp_path):
    r = run_case(case, base, tmp_path)
    assert r["outcome"] != "crash", r
    assert r["outcome"] == case.expect, r
    assert r["handled"], r


def test_degenerate_first_observation_is_delayed():
    ds = SyntheticDataset(SyntheticConfig(frames=12, seed=0, render=False))
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas())
    strat = slam.strategy
    real = strat.observation

    def degenerate_once(kc, ko, hyps, frame):
        obs = real(kc, ko, hyps, frame)
        if frame.index < 3 and hyps.object == "mug":
            # an error that does not depend on the landmark: it would leave it indeterminate
            obs.factor = gtsam.CustomFactor(
                gtsam.noiseModel.Unit.Create(1),
                [kc, ko],
                lambda this, v, H: (H.__setitem__(0, np.zeros((1, 6))), H.__setitem__(1, np.zeros((1, 6))))[0] if H is not None else np.zeros(1),
            )
        return obs

    strat.observation = degenerate_once
    fe = SimulatedFrontend(ds.models)
    for f in ds:
        slam.step(f, fe(f), ds.camera_poses[0])
    slam.finish()
    assert any("mug" in m and "delayed" in m for m in slam.faults)
    assert "mug" in slam.landmarks()  # initialised later from a proper view
    first_mug = min(r.frame for r in slam.records if r.object == "mug")
    assert first_mug >= 3


def test_isam2_exception_is_caught_and_recovered(monkeypatch):
    ds = SyntheticDataset(SyntheticConfig(frames=30, seed=0, render=False))
    slam = make_backend("max-mixture", ds.models, ds.odometry_noise.sigmas())
    fe = SimulatedFrontend(ds.models)
    frames = list(ds)
    for f in frames[:10]:
        slam.step(f, fe(f), ds.camera_poses[0])
    real_update = slam.solver.isam.update
    calls = {"n": 0}

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("Indeterminant linear system detected while working near variable 7566047373982433280 (Symbol: l0).")
        return real_update(*a, **k)

    monkeypatch.setattr(
        slam.solver, "isam", type("Wrapped", (), {"update": staticmethod(failing), "__getattr__": lambda s, n: getattr(real_update.__self__, n)})()
    )
    for f in frames[10:]:
        slam.step(f, fe(f), ds.camera_poses[0])
    slam.finish()
    assert len(slam.faults) == 1 and "iSAM2 update failed" in slam.faults[0] and "frame 10" in slam.faults[0]
    err = np.linalg.norm(slam.cameras()[-1][:3, 3] - ds.camera_poses[-1][:3, 3])
    assert err < 0.3 and len(slam.frame_indices) == 30


def _process(*args):
    return subprocess.Popen([sys.executable, "-m", "workbench.process", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_parts(folder: Path, n: int, proc, timeout=300):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if len(list((folder / "parts").glob("hypotheses-*.parquet"))) >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    raise TimeoutError


def _wait_unlocked(folder: Path, timeout: float = 300) -> None:
    """Wait until nothing holds the run folder: the recording's writer outlives a killed run to close the file."""
    from workbench.core import runlock

    t0 = time.monotonic()
    while runlock.running(folder) is not None:
        assert time.monotonic() - t0 < timeout, f"{folder} still held {timeout:.0f} s after its run was killed: {runlock.running(folder).describe()}"
        time.sleep(0.1)


def _recorded_frames(path: Path) -> set[int]:
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().collect()
    t = pl.from_arrow(store.reader(index="frame", contents="/errors/camera_translation_m/max-mixture").to_arrow_table())
    return set(t["frame"].to_list())


def test_sigkill_keeps_a_valid_recording_and_the_tables_so_far(tmp_path):
    p = _process("synthetic", "--frames", 400, "--out", tmp_path, "--name", "k", "--backend", "max-mixture")
    folder = tmp_path / "k"
    _wait_parts(folder, 15, p)
    p.send_signal(signal.SIGKILL)
    p.wait()
    _wait_unlocked(folder)
    done = sorted(int(f.stem.split("-")[1]) for f in (folder / "parts").glob("hypotheses-*.parquet"))
    assert done == list(range(len(done))) and len(done) >= 15
    v = subprocess.run([RERUN, "rrd", "verify", str(folder / "recording.rrd")], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr
    rec = _recorded_frames(folder / "recording.rrd")
    assert set(done) <= rec, f"frames finished but not in the recording: {sorted(set(done) - rec)}"
    from workbench.analysis.tables import read_parts

    parts, choices = read_parts(folder), read_parts(folder, "choices")
    assert parts["frame"].n_unique() == len(done) and choices.filter(pl.col("active_online"))["frame"].n_unique() == len(done)
    (tmp_path / "kill.json").write_text(json.dumps({"finished": len(done), "recorded": len(rec & set(done))}))


def test_a_writer_that_dies_mid_run_makes_the_run_exit_non_zero(tmp_path):
    """The recording writer process killed mid-run: the run finishes every frame and table, says in
    summary.json and on stderr that recording.rrd is incomplete, and exits with code 4."""
    import os

    p = _process("synthetic", "--frames", 60, "--frontend", "simulated", "--out", tmp_path, "--name", "w", "--backend", "max-mixture", "--no-plots")
    folder = tmp_path / "w"
    _wait_parts(folder, 5, p)
    writer = json.loads((folder / "run.lock").read_text())["writer"]
    assert isinstance(writer, int) and writer != p.pid
    os.kill(writer, signal.SIGKILL)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 4, err[-2000:]
    assert "recording writer process" in err and "incomplete" in err and "Traceback" not in err
    s = json.loads((folder / "summary.json").read_text())
    assert "incomplete" in s["recording_incomplete"] and s["frames"] == 60
    for table in ("hypotheses", "choices", "frames"):  # every table has every frame
        assert pl.read_parquet(folder / f"{table}.parquet")["frame"].n_unique() == 60, table


def test_sigint_finishes_the_frame_and_writes_everything(tmp_path):
    p = _process("synthetic", "--frames", 400, "--out", tmp_path, "--name", "i", "--backend", "max-mixture", "--backend", "random")
    folder = tmp_path / "i"
    _wait_parts(folder, 10, p)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "interrupted" in out and "Traceback" not in err
    s = json.loads((folder / "summary.json").read_text())
    assert s["interrupted"] and 10 <= s["frames"] < 400
    hyp = pl.read_parquet(folder / "hypotheses.parquet")
    assert hyp["frame"].n_unique() == s["frames"] and not (folder / "parts").exists()
    assert subprocess.run([RERUN, "rrd", "verify", str(folder / "recording.rrd")], capture_output=True).returncode == 0
    assert len(_recorded_frames(folder / "recording.rrd")) == s["frames"]
    assert (folder / "trajectories" / "max-mixture.tum").is_file()


def test_same_seed_same_numbers_and_tables(tmp_path):
    res = []
    for name in ("a", "b"):
        ds = SyntheticDataset(SyntheticConfig(frames=30, seed=4, render=False))  # the simulator needs no images
        res.append(run(RunSpec(ds, "simulated", seed=4, output=OutputSpec.quiet(tmp_path, name))))
    strip = lambda s: {b: {k: v for k, v in m.values().items() if k != "seconds_per_frame"} for b, m in s.backends.items()}  # noqa: E731
    assert strip(res[0].summary) == strip(res[1].summary)
    for t in ("hypotheses.parquet", "choices.parquet", "frames.parquet", "annotations.parquet"):
        a = pl.read_parquet(tmp_path / "a" / t).drop("seconds", strict=False)
        b = pl.read_parquet(tmp_path / "b" / t).drop("seconds", strict=False)
        assert a.equals(b), t
    ds = SyntheticDataset(SyntheticConfig(frames=30, seed=5, render=False))
    other = run(RunSpec(ds, "simulated", seed=5, output=OutputSpec.quiet(tmp_path, "c")))
    assert strip(other.summary) != strip(res[0].summary)


def test_a_filling_disk_stops_the_run_cleanly_and_keeps_what_was_written(tmp_path):
    """A per-file size limit (`ulimit -f`, 6 MB) that the recording reaches mid-run: the run stops
    with one clear line and exit code 3, and everything of the frames it finished reads back."""
    cmd = (
        f"ulimit -f 6000; exec {sys.executable} -m workbench.process synthetic --frames 150 --frontend simulated "
        f"--backend max-mixture --out {tmp_path} --name r"
    )
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=600)
    assert p.returncode == 3, p.stderr[-2000:]
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "stopped after" in err[0] and "ulimit -f" in err[0], p.stderr[-2000:]
    folder = tmp_path / "r"
    summary = json.loads((folder / "summary.json").read_text())
    done = summary["frames"]
    assert 5 <= done < 150 and "size limit" in summary["stopped"]
    assert subprocess.run([RERUN, "rrd", "verify", str(folder / "recording.rrd")], capture_output=True).returncode == 0
    from rerun.chunk import RrdReader

    store = RrdReader(str(folder / "recording.rrd")).stream().collect()
    img = pl.from_arrow(store.reader(index="frame", contents="/world/ground_truth/camera/image/**").to_arrow_table())
    assert img["frame"].n_unique() == done  # frames recovered = frames written
    for table in ("hypotheses", "choices", "frames"):
        assert pl.read_parquet(folder / f"{table}.parquet")["frame"].n_unique() == done, table
    assert len((folder / "trajectories/max-mixture.tum").read_text().splitlines()) == done


def test_output_folder_problems_are_one_line_errors_before_any_work(tmp_path, capsys):
    from workbench import process

    (tmp_path / "f").write_text("x")
    missing = tmp_path / "no-such-dataset"  # refused before the dataset is opened: its own error would come first otherwise
    for out, msg in ((tmp_path / "f", "is a file, not a folder"), (Path("/proc/workbench-test"), "cannot write to")):
        for data in ("synthetic", missing):
            capsys.readouterr()
            rc = process.main([str(data), "--frames", "300", "--out", str(out)])
            err = capsys.readouterr().err
            assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_a_full_disk_stops_the_run_cleanly(tmp_path):
    """A real small filesystem (a 12 MB tmpfs) that fills up mid-run."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(disk)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root); the ulimit -f test covers the per-file limit")
    try:
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "workbench.process",
                "synthetic",
                "--frames",
                "200",
                "--frontend",
                "simulated",
                "--backend",
                "max-mixture",
                "--out",
                str(disk),
                "--name",
                "r",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert p.returncode == 3 and "the disk is nearly full" in p.stderr, p.stderr[-2000:]
        folder = disk / "r"
        done = json.loads((folder / "summary.json").read_text())["frames"]
        assert 5 <= done < 200
        assert subprocess.run([RERUN, "rrd", "verify", str(folder / "recording.rrd")], capture_output=True).returncode == 0
        assert pl.read_parquet(folder / "hypotheses.parquet")["frame"].n_unique() == done
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)
