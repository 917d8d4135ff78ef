"""One run per run folder: a second run into a folder in use is refused, never merged (issue 25)."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import polars as pl
import pytest

from workbench import evaluate, failures, process
from workbench.batch.__main__ import main as batch_main
from workbench.batch.execute import run_video
from workbench.batch.merge import MergeRefused, merge
from workbench.batch.plan import plan
from workbench.core import runlock
from workbench.core.layout import RunFolder
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.generate import generate_videos
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec

RERUN = str(Path(sys.executable).parent / "rerun")
QUICK = ["--frontend", "simulated", "--no-plots"]
TABLES = ("hypotheses", "choices", "frames", "annotations")
TIMING = ("seconds",)  # the only column of the tables that differs between equal runs


def _process(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "workbench.process", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw
    )


def _wait(condition, proc, what: str, timeout: float = 300):
    """Wait for a condition of a running process (never a fixed sleep: the machine may be slow)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if condition():
            return
        assert proc.poll() is None, (what, proc.communicate())
        time.sleep(0.05)
    raise TimeoutError(what)


def _parts(folder: Path) -> list[int]:
    return sorted(int(f.stem.split("-")[1]) for f in (folder / "parts").glob("hypotheses-*.parquet"))


def _table(folder: Path, table: str) -> pl.DataFrame:
    return pl.read_parquet(RunFolder(folder).root / f"{table}.parquet").drop(TIMING, strict=False)


def _assert_same_tables(a: Path, b: Path) -> None:
    for t in TABLES:
        assert _table(a, t).equals(_table(b, t)), t


@contextmanager
def _held_elsewhere(folder: Path):
    """The run folder's lock, held by another process (as a run there would), until the block ends."""
    code = (
        "import sys; from workbench.core import runlock; from workbench.core.layout import RunFolder; "
        "lock = runlock.acquire(RunFolder(sys.argv[1]).lock, 'a test holding the folder', lambda h: 'busy'); print('held', flush=True); sys.stdin.read()"
    )
    p = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        yield p.pid
    finally:
        p.stdin.close()
        p.wait(timeout=60)


def test_a_second_run_into_a_folder_in_use_is_refused_and_the_first_is_whole(tmp_path, capfd):
    """The issue's two terminals: the same --name, the second with --seed 5."""
    args = ["synthetic", "--frames", 40, *QUICK, "--no-record", "--out", tmp_path]
    first = _process(*args, "--name", "same")
    folder = tmp_path / "same"
    try:
        _wait(lambda: len(_parts(folder)) >= 2, first, "the first run's table parts")
        first.send_signal(signal.SIGSTOP)  # holds the lock, mid-run, for as long as the second takes
        before = _parts(folder)
        second = subprocess.run(
            [sys.executable, "-m", "workbench.process", *map(str, args), "--name", "same", "--seed", "5"], capture_output=True, text=True, timeout=300
        )
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in second.stderr, second.stderr
        assert lines[0].startswith(f"error: {folder} is in use by another run (pid {first.pid}, python -m workbench.process synthetic"), lines[0]
        assert "choose another --name" in lines[0] and "started " in lines[0]
        assert _parts(folder) == before  # the second touched nothing: not a part removed or added
    finally:
        first.send_signal(signal.SIGCONT)
    out, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["seed"] == 0 and summary["frames"] == 40 and not (folder / "parts").exists()
    hyp = pl.read_parquet(folder / "hypotheses.parquet")
    assert hyp["frame"].unique().sort().to_list() == list(range(40))
    assert process.main([*map(str, args), "--name", "alone"]) == 0  # the same run, alone
    capfd.readouterr()
    _assert_same_tables(folder, tmp_path / "alone")
    assert hyp.height == pl.read_parquet(tmp_path / "alone" / "hypotheses.parquet").height


def test_a_sigkilled_run_leaves_no_stale_lock(tmp_path):
    p = _process("synthetic", "--frames", 400, *QUICK, "--backend", "max-mixture", "--no-record", "--out", tmp_path, "--name", "k")
    folder = tmp_path / "k"
    _wait(lambda: len(_parts(folder)) >= 3, p, "the run's table parts")
    assert runlock.running(folder).pid == p.pid
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert runlock.running(folder) is None  # the kernel let go with the process
    assert RunFolder(folder).lock.is_file()  # the file stays: it is not what locks
    res = run(
        RunSpec(
            SyntheticDataset(SyntheticConfig(frames=10, seed=2)),
            "simulated",
            backends=("max-mixture",),
            seed=2,
            output=OutputSpec.quiet(tmp_path, "k"),
        )
    )
    assert res.summary.frames == 10 and not (folder / "parts").exists()  # the killed run's parts removed, not merged
    assert pl.read_parquet(folder / "hypotheses.parquet")["frame"].unique().sort().to_list() == list(range(10))
    assert runlock.running(folder) is None


def _recorded_frames(path: Path) -> set[int]:
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().collect()
    t = pl.from_arrow(store.reader(index="frame", contents="/errors/camera_translation_m/max-mixture").to_arrow_table())
    return set(t["frame"].to_list())


def test_a_killed_runs_recording_writer_keeps_the_folder_until_it_has_closed_the_recording(tmp_path, capfd):
    """The writer outlives a killed run to close recording.rrd; a new run waits for it (not a stale
    lock: the writer is stopped here, so that the wait is certain), then runs, and its recording is its own."""
    args = ["synthetic", *QUICK, "--backend", "max-mixture", "--out", tmp_path]
    p = _process(*args, "--frames", 400, "--name", "k")
    folder = tmp_path / "k"
    _wait(lambda: len(_parts(folder)) >= 3, p, "the run's table parts")
    writer = runlock.running(folder).writer
    assert writer is not None
    os.kill(writer, signal.SIGSTOP)
    try:
        p.send_signal(signal.SIGKILL)
        p.wait()
        holder = runlock.running(folder)
        assert holder is not None and holder.pid == p.pid and holder.ended()
        assert f"the recording writer (pid {writer}) of a run that has ended (pid {p.pid}" in holder.describe()
        new = _process(*args, "--frames", 20, "--name", "k")
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(new.stderr), daemon=True)
        reader.start()
        _wait(lambda: any("waiting" in ln for ln in lines), new, "the new run's note that it waits")
        note = next(ln for ln in lines if "waiting" in ln)
        assert note.startswith(f"note: {folder}: waiting") and f"recording writer (pid {writer})" in note, note
        assert not (folder / "summary.json").exists() and len(_parts(folder)) >= 3  # nothing done yet
    finally:
        os.kill(writer, signal.SIGCONT)
    new.wait(timeout=600)
    reader.join(timeout=60)
    assert new.returncode == 0, "".join(lines)[-3000:]
    assert any("removed" in ln and "table parts left by an earlier run" in ln for ln in lines)
    assert json.loads((folder / "summary.json").read_text())["frames"] == 20
    assert subprocess.run([RERUN, "rrd", "verify", str(folder / "recording.rrd")], capture_output=True).returncode == 0
    assert _recorded_frames(folder / "recording.rrd") == set(range(20))  # the new run's frames only, not the killed one's
    assert process.main([*map(str, args), "--frames", "20", "--name", "alone", "--no-record"]) == 0
    capfd.readouterr()
    _assert_same_tables(folder, tmp_path / "alone")


def test_evaluate_and_failures_refuse_a_folder_whose_run_is_going(tmp_path, capsys):
    folder = tmp_path / "r"
    run(
        RunSpec(
            SyntheticDataset(SyntheticConfig(frames=12, seed=1)),
            "simulated",
            backends=("max-mixture",),
            seed=1,
            output=OutputSpec.quiet(tmp_path, "r"),
        )
    )
    with _held_elsewhere(folder) as pid:
        for main in (evaluate.main, failures.main):
            assert main([str(folder)]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"error: {folder}: its run is still going (another run (pid {pid}"), err
            assert "wait for it to finish" in err[0]
        assert not RunFolder(folder).evaluation.exists()
    assert evaluate.main([str(folder)]) == 0 and failures.main([str(folder)]) == 0  # finished: read as before
    capsys.readouterr()


# --- batches -------------------------------------------------------------------------------

FRAMES = 5
BATCH_QUICK = ["--frontend", "simulated", "--no-record", "--no-plots"]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("videos")
    assert generate_videos(root, [1, 2], FRAMES) == ["0000", "0001"]
    return root


@pytest.fixture(scope="module")
def lone(root, tmp_path_factory) -> Path:
    """What a single batch writes: each video as process runs it, merged (test_batch holds a batch to that)."""
    folder = tmp_path_factory.mktemp("lone") / "b"
    for v in ("0000", "0001"):
        argv = [str(root), "--video", v, "--odometry", str(root / f"trajectories/odometry/{v}.txt"), "--out", str(folder), "--name", v, *BATCH_QUICK]
        assert process.main(argv) == 0
    assert merge(folder)["videos"] == ["0000", "0001"]
    return folder


def _batch_argv(root: Path, out: Path, *extra: str) -> list[str]:
    return [str(root), "--videos", "all", "--odometry", str(root / "trajectories/odometry"), "--out", str(out), "--name", "b", *extra, *BATCH_QUICK]


def _merged(folder: Path, table: str) -> pl.DataFrame:
    q = pl.scan_parquet(folder / "tables" / table / "**" / "*.parquet", hive_partitioning=True)
    return q.collect().drop(TIMING, strict=False).sort("video", maintain_order=True)


@pytest.mark.usefixtures("ray_instance")  # the two in-process batches share one Ray
def test_a_video_in_use_is_reported_not_run_and_the_merge_waits_for_it(root, lone, tmp_path, capfd):
    folder = tmp_path / "b"
    with _held_elsewhere(folder / "0001") as pid:
        rc = batch_main(_batch_argv(root, tmp_path, "--workers", "1"))
        err = capfd.readouterr().err
        assert rc == 3, err
        assert f"0001: in use by another run (pid {pid}, a test holding the folder" in err and "not run by this batch" in err
        assert "0000 done" in err and "0001 done" not in err and "FAILED" not in err
        assert "not merged while a video of it is running (0001: in use by another run" in err and "incomplete: 0001 was in use" in err
        assert not (folder / "tables").exists() and not (folder / "0001" / "batch.log").exists()
        with pytest.raises(MergeRefused, match="0001: in use by another run"):
            merge(folder)
        # a batch's task meeting the lock (the batch's own look came before): in use, not run
        b = plan(_batch_argv(root, tmp_path))
        out = run_video(*b.task("0001"))
        assert out.status == "in use" and f"pid {pid}" in out.error and not (folder / "0001" / "batch.log").exists()
    rc = batch_main(_batch_argv(root, tmp_path, "--workers", "1"))
    err = capfd.readouterr().err
    assert rc == 0, err
    assert "0000: already done" in err and "0001 done" in err and "0000 done" not in err
    for t in TABLES:
        assert _merged(folder, t).equals(_merged(lone, t)), t
    # finished meanwhile by another batch: looked at again under the lock, not run again
    log = (folder / "0001" / "batch.log").read_text()
    b = plan(_batch_argv(root, tmp_path))
    out = run_video(*b.task("0001"))
    assert out.status == "skipped" and (folder / "0001" / "batch.log").read_text() == log


def test_two_concurrent_batches_run_each_video_once_and_merge_as_one(root, lone, tmp_path):
    cmd = [sys.executable, "-m", "workbench.batch", *_batch_argv(root, tmp_path, "--workers", "1")]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=900) for p in procs]
    rcs = [p.returncode for p in procs]
    errs = [err for _, err in results]
    assert set(rcs) <= {0, 3} and 0 in rcs, errs  # the batch that finishes last merges everything
    for v in ("0000", "0001"):
        assert sum(err.count(f"{v} done in") for err in errs) == 1, errs  # run once, by one of them
        for err in errs:  # and the other says why it did not
            assert (
                f"{v} done in" in err
                or f"{v}: in use by another run" in err
                or f"{v}: finished by another run meanwhile" in err
                or f"{v}: already done" in err
            ), err
        assert (tmp_path / "b" / v / "batch.log").read_text().count("python -m workbench.process ") == 1
    for t in TABLES:
        assert _merged(tmp_path / "b", t).equals(_merged(lone, t)), t
    merged = json.loads((tmp_path / "b" / "dataset_summary.json").read_text())
    want = json.loads((lone / "dataset_summary.json").read_text())
    strip = lambda s: {v: {b: {k: x for k, x in m.items() if k != "seconds_per_frame"} for b, m in bs.items()} for v, bs in s["per_video"].items()}  # noqa: E731
    assert merged["videos"] == ["0000", "0001"] and merged["left_out"] == {} and strip(merged) == strip(want)
