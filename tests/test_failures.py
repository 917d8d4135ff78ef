"""From a table row to the frame: python -m workbench.failures lists a run's ambiguity failures, each
with the command that opens the recording there, and that command moves a viewer to the frame
(issue: the analyst's view)."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import viewer
from incli import call

from workbench.analysis.failures import find_failures, open_in_viewer
from workbench.analysis.tables import backend_view


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The default job (the shipped MHPE, every default back end), shortened."""
    out = tmp_path_factory.mktemp("failures")
    from workbench import process

    p = call(process.main, "synthetic", "--frames", "30", "--out", out, "--name", "d")
    assert p.returncode == 0, p.stderr
    return out / "d"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "workbench.failures", *map(str, args)], capture_output=True, text=True, timeout=300)


def test_cli_lists_failures_with_the_command_that_opens_each(default_run):
    p = _cli(default_run, "--limit", "1000")
    assert p.returncode == 0, p.stderr
    rows = re.findall(r"^  frame +(\d+)  (\S+) .* open: python -m workbench\.failures (\S+) --open (\d+)$", p.stdout, re.M)
    assert rows and all(f == g and run == str(default_run) for f, _, run, g in rows)
    # the counts are the tables' own (computed here from choices.parquet, not from find_failures)
    view = backend_view(default_run, "max-mixture")
    act = view.group_by("frame", "object").agg(
        pl.col("hypothesis").filter(pl.col("active_online")).first().alias("a"),
        pl.col("hypothesis").filter(pl.col("active_final")).first().alias("b"),
    )
    n_switched = act.filter(pl.col("a") != pl.col("b")).height
    f = find_failures(default_run)
    assert f.switched.height == n_switched and f.switched["kind"].null_count() == 0  # every switch classified
    assert f"broken: {f.rows('broken').height} switches" in p.stdout and "equivalent:" not in p.stdout  # by default: what needs a look
    best = view.group_by("frame", "object").agg(pl.col("adds_m").min())
    assert f"missed: {best.filter(pl.col('adds_m') > 0.1).height} observations" in p.stdout  # 2 cm x the scene's scale 5
    chosen = view.filter(pl.col("active_final"))
    assert f"off_map: {chosen.filter(pl.col('mahalanobis') > 4.1).height} observations" in p.stdout  # chi(6 DoF), 99 %
    lowest = view.group_by("frame", "object").agg(pl.col("add_s_m").min().alias("least"))
    n_far = chosen.join(lowest, on=["frame", "object"]).filter(pl.col("add_s_m") - pl.col("least") > 0.1).height
    assert f"far: {n_far} observations" in p.stdout
    ch = pl.read_parquet(default_run / "choices.parquet").filter((pl.col("backend") == "max-mixture") & (pl.col("hypothesis") == -1))
    assert f"null: {ch.filter(pl.col('active_online') | pl.col('active_final')).height} observations" in p.stdout
    assert len(rows) == f.rows("broken").height + f.missed.height + f.far.height + f.null.height + f.off_map.height > 0
    written = pl.read_parquet(default_run / "failures.parquet")  # every row of every kind, with its class
    assert written.height == f.switched.height + f.missed.height + f.far.height + f.null.height + f.off_map.height
    assert set(written["kind"].unique()) <= {"equivalent", "recovered", "broken", "wandering", "missed", "far", "null", "off_map"}


def test_cli_errors_name_the_problem(tmp_path, default_run):
    p = _cli(tmp_path)
    assert p.returncode == 2 and "not a finished run folder (hypotheses.parquet is missing)" in p.stderr
    p = _cli(default_run, "--backend", "hybrid")
    assert p.returncode == 2 and "back end 'hybrid' did not run" in p.stderr and "--backend" in p.stderr
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1


def _small_run(folder):
    """The tables failures reads, by hand: one observation of two branches, max-mixture keeps #0."""
    import json

    folder.mkdir()
    key = {"frame": [0, 0], "object": ["mug", "mug"], "hypothesis": [0, 1]}
    pl.DataFrame({**key, "adds_m": [0.01, 0.5], "add_s_m": [0.01, 0.5]}).write_parquet(folder / "hypotheses.parquet")
    pl.DataFrame(
        {"backend": ["max-mixture"] * 2, **key, "active_online": [True, False], "active_final": [True, False], "mahalanobis": [0.1, 3.0]}
    ).write_parquet(folder / "choices.parquet")
    (folder / "summary.json").write_text(json.dumps({"backends": {"max-mixture": {}}, "object_scale": 1.0}))
    return folder


@pytest.mark.parametrize(
    "damage, says",
    [
        ("no folder", "no such folder; give failures a run folder written by python -m workbench.process"),
        ("corrupt table", "choices.parquet: not a readable parquet table"),
        ("no column", "hypotheses.parquet: no column add_s_m"),
        ("corrupt summary", "summary.json: not a readable run summary"),
    ],
)
def test_a_bad_run_folder_is_one_line_and_exit_code_2(tmp_path, capsys, damage, says):
    from workbench.failures import main

    run = _small_run(tmp_path / "r")
    assert main([str(run)]) == 0 and "1 observations" in capsys.readouterr().out  # the folder is fine before the damage
    if damage == "no folder":
        run = tmp_path / "nowhere"
    elif damage == "corrupt table":
        (run / "choices.parquet").write_bytes((run / "choices.parquet").read_bytes()[:100])
    elif damage == "no column":
        pl.read_parquet(run / "hypotheses.parquet").drop("add_s_m").write_parquet(run / "hypotheses.parquet")
    else:
        (run / "summary.json").write_text("{not json")
    assert main([str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and says in err, err


@pytest.mark.skipif(viewer.available() is not None, reason=f"no headless viewer: {viewer.available()}")
def test_open_moves_a_viewer_to_the_frame(default_run):
    frame = int(find_failures(default_run).frames()[-1])
    with viewer.headless_viewer() as (client, url):
        p = _cli(default_run, "--open", frame, "--url", url)
        assert p.returncode == 0, p.stderr
        # the viewer applies commands in its own frame loop: wait for the state, not a fixed time
        state = viewer.wait_for(client, lambda s: viewer.shown_time(s) == ("frame", frame))
        assert viewer.shown_time(state) == ("frame", frame), state
        assert open_in_viewer(default_run, 3, url) is not None
        again = viewer.wait_for(client, lambda s: viewer.shown_time(s) == ("frame", 3))
        assert again.active_recording == state.active_recording and viewer.shown_time(again) == ("frame", 3), again


def _switch_run(folder, online_final_errors, truth=True):
    """Tables by hand: one observation per row of (online ADD(-S), final ADD(-S)); branch 0 is kept
    online, branch 1 at the end (a switch); no truth: null errors."""
    import json

    folder.mkdir()
    rows, choices = [], []
    for frame, (e_on, e_fi) in enumerate(online_final_errors):
        for j, e in enumerate((e_on, e_fi)):
            rows.append({"frame": frame, "object": "can", "hypothesis": j, "adds_m": e if truth else None, "add_s_m": e if truth else None})
            choices.append(
                {
                    "backend": "max-mixture",
                    "frame": frame,
                    "object": "can",
                    "hypothesis": j,
                    "active_online": j == 0,
                    "active_final": j == 1,
                    "mahalanobis": 1.0,
                }
            )
    schema = {"frame": pl.Int64, "object": pl.String, "hypothesis": pl.Int64, "adds_m": pl.Float64, "add_s_m": pl.Float64}
    pl.DataFrame(rows, schema=schema).write_parquet(folder / "hypotheses.parquet")
    pl.DataFrame(choices).write_parquet(folder / "choices.parquet")
    (folder / "summary.json").write_text(json.dumps({"backends": {"max-mixture": {}}, "object_scale": 1.0}))
    return folder


def test_switches_are_classified_by_what_they_did(tmp_path):
    """A symmetric object switching between equivalent branches, a recovery, a break and a wander,
    each known by construction (close = 0.02 m at YCB-Video size): each classified so; only the
    break is listed by default, every kind with --all."""
    cases = [(0.010, 0.012), (0.050, 0.049), (0.30, 0.01), (0.01, 0.30), (0.20, 0.45)]
    want = ["equivalent", "equivalent", "recovered", "broken", "wandering"]
    run = _switch_run(tmp_path / "s", cases)
    f = find_failures(run)
    assert f.switched.sort("frame")["kind"].to_list() == want
    p = _cli(run)
    assert p.returncode == 0, p.stderr
    broken = p.stdout.split("\nbroken: ")[1].split("\n\n")[0]
    assert broken.startswith("1 switches") and re.findall(r"^  frame +(\d+)  can ", broken, re.M) == ["3"]
    assert not re.search(r"^(equivalent|recovered|wandering): ", p.stdout, re.M) and "not listed (--all lists them): 2 equivalent" in p.stdout
    assert "per class: can: " in p.stdout and "broken 1" in p.stdout
    every = _cli(run, "--all").stdout
    for kind, frames in (("equivalent", ["0", "1"]), ("recovered", ["2"]), ("broken", ["3"]), ("wandering", ["4"])):
        assert re.findall(r"^  frame +(\d+)  can ", every.split(f"\n{kind}: ")[1].split("\n\n")[0], re.M) == frames, kind
    written = pl.read_parquet(run / "failures.parquet")
    switches = written.filter(pl.col("kind").is_in(["equivalent", "recovered", "broken", "wandering"])).sort("frame")
    assert switches["kind"].to_list() == want and set(written["kind"]) == {*want, "missed", "far"}


def test_without_truth_the_switches_are_listed_unclassified_and_the_kinds_named_absent(tmp_path):
    run = _switch_run(tmp_path / "n", [(0.01, 0.3), (0.3, 0.01)], truth=False)
    p = _cli(run)
    assert p.returncode == 0, p.stderr
    assert "switched: 2 observations whose active branch changed" in p.stdout
    assert "absent without ground truth: equivalent, recovered, broken, wandering, missed, far" in p.stdout
    assert pl.read_parquet(run / "failures.parquet")["kind"].to_list() == ["switched", "switched"]


def _ambiguity_run(folder):
    """Tables by hand with known modes: a mug (ADD) whose five hypotheses form two modes (three near
    the truth, two turned 90 deg), and a can (ADD-S) whose five are turns about its axis (one mode
    under ADD-S, five under ADD); the best alternates between the mug's modes, the top weight is
    the best in two of four frames, max-mixture keeps hypothesis 0."""
    import json

    from workbench.analysis.tables import OBJECT_SCHEMA
    from workbench.core.geometry import matrix_to_quat, rotation_about

    folder.mkdir()
    rng = np.random.default_rng(0)
    mug = rng.uniform(-0.05, 0.05, (300, 3)) * [1.0, 0.6, 1.4]
    a = rng.uniform(0, 2 * np.pi, 300)
    can = np.c_[0.035 * np.cos(a), 0.035 * np.sin(a), rng.uniform(-0.05, 0.05, 300)]
    objects = [
        {"object": "mug", "diameter_m": 0.12, "adds": False, "points": mug.ravel().tolist()},
        {"object": "can", "diameter_m": 0.1, "adds": True, "points": can.ravel().tolist()},
    ]
    pl.DataFrame(objects, schema=OBJECT_SCHEMA).write_parquet(folder / "objects.parquet")
    z = np.array([0.0, 0.0, 1.0])
    mug_R = [np.eye(3), rotation_about(z, 0.01), rotation_about(z, -0.01), rotation_about(z, np.pi / 2), rotation_about(z, np.pi / 2 + 0.01)]
    can_R = [rotation_about(z, k * 1.2) for k in range(5)]
    rows, choices = [], []
    for frame in range(4):
        # the mug's best: mode A (hypothesis 0) in even frames, mode B (hypothesis 3) in odd ones
        mug_err = [0.005, 0.006, 0.006, 0.08, 0.081] if frame % 2 == 0 else [0.08, 0.081, 0.081, 0.005, 0.006]
        mug_w = [0.6, 0.1, 0.1, 0.1, 0.1] if frame < 2 else [0.1, 0.1, 0.1, 0.6, 0.1]  # top = best at frames 0 and 3
        for obj, Rs, errs, ws in (("mug", mug_R, mug_err, mug_w), ("can", can_R, [0.004] * 5, [0.2] * 5)):
            for j, R in enumerate(Rs):
                q = matrix_to_quat(R)
                rows.append(
                    {
                        "frame": frame,
                        "object": obj,
                        "hypothesis": j,
                        "qw": q[0],
                        "qx": q[1],
                        "qy": q[2],
                        "qz": q[3],
                        "tx": 0.0,
                        "ty": 0.0,
                        "tz": 0.6,
                        "weight": ws[j],
                        "adds_m": errs[j],
                        "add_s_m": errs[j],
                    }
                )
                choices.append(
                    {
                        "backend": "max-mixture",
                        "frame": frame,
                        "object": obj,
                        "hypothesis": j,
                        "active_online": j == 0,
                        "active_final": j == 0,
                        "mahalanobis": 1.0,
                    }
                )
    pl.DataFrame(rows).write_parquet(folder / "hypotheses.parquet")
    pl.DataFrame(choices).write_parquet(folder / "choices.parquet")
    (folder / "summary.json").write_text(json.dumps({"backends": ["max-mixture"], "object_scale": 1.0}))
    return folder


def test_the_by_class_report_counts_modes_under_each_classs_metric(tmp_path):
    from workbench.analysis.ambiguity import class_report

    run = _ambiguity_run(tmp_path / "a")
    r = class_report(run, find_failures(run))
    c = {row["object"]: row for row in r.classes.iter_rows(named=True)}
    assert c["mug"]["modes_mean"] == 2 and c["mug"]["multimodal"] == 1.0  # three near each other, two turned 90 deg
    assert c["can"]["modes_mean"] == 1 and c["can"]["modes_max"] == 1  # turns about its axis: one shape under ADD-S
    assert c["mug"]["best_changes"] == 1.0 and c["can"]["best_changes"] == 0.0  # the mug's best changes mode every frame
    assert c["mug"]["top_is_best"] == 0.5 and c["mug"]["mean_top_weight"] == pytest.approx(0.6)
    # kept: hypothesis 0, the best in even frames (excess 0), 0.075 m worse in odd ones: median of (0, 0.075, 0, 0.075)
    assert c["mug"]["kept_excess_median_m"] == pytest.approx(0.0375) and c["can"]["kept_excess_median_m"] == pytest.approx(0.0)
    assert c["mug"]["far"] == 2 and c["can"]["far"] == 0  # 0.075 m > 0.02 m, at frames 1 and 3
    p = _cli(run, "--by-class")
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("mug "))
    assert line.split()[1:5] == ["4", "2.000", "2", "1.000"], line
    written = pl.read_parquet(run / "ambiguity.parquet")
    assert written.sort("object")["modes_mean"].to_list() == [1.0, 2.0]
    assert (run / "plots" / "ambiguity.png").stat().st_size > 10_000
    # without the model points the modes are named absent, the rest stays
    (run / "objects.parquet").unlink()
    r = class_report(run, find_failures(run))
    assert "modes" in r.absent and r.classes["modes_mean"].null_count() == 2 and r.classes["top_is_best"].null_count() == 0


def test_the_by_class_report_of_the_default_job_agrees_with_the_failure_list(default_run):
    p = _cli(default_run, "--by-class")
    assert p.returncode == 0, p.stderr
    table = pl.read_parquet(default_run / "ambiguity.parquet")
    counts = find_failures(default_run).counts_by_class()
    for row in counts.iter_rows(named=True):
        mine = table.filter(pl.col("object") == row["object"]).row(0, named=True)
        assert all(mine[k] == row[k] for k in counts.columns if k != "object"), (mine, row)
    obs = backend_view(default_run, "max-mixture").select("frame", "object").unique()
    assert table["observations"].sum() == obs.height
    assert ((table["modes_mean"] >= 1) & (table["modes_max"] <= 5)).all() and (default_run / "plots" / "ambiguity.png").is_file()


def _marks(rrd):
    from rerun.chunk import RrdReader

    from workbench.core import entities as E

    store = RrdReader(str(rrd)).stream().collect()
    series = pl.from_arrow(store.reader(index="frame", contents=E.query(E.FAILURES, subtree=True)).to_arrow_table())
    logs = pl.from_arrow(store.reader(index="frame", contents=E.query(E.FAILURE_LOG, subtree=True)).to_arrow_table())
    return series, logs


def _world(rrd):
    from rerun.chunk import RrdReader

    return pl.from_arrow(RrdReader(str(rrd)).stream().collect().reader(index="frame", contents="/world/**").to_arrow_table())


def _check_marks(rrd, f):
    """The recording's failure series and log entries against the listing `f` (every kind)."""
    from workbench.core import entities as E

    series, logs = _marks(rrd)
    table = f.table()
    assert table.height and logs.height  # the default job has failures to mark
    want = table.group_by("frame", "kind").len()
    for frame, kind, n in want.iter_rows():
        col = f"/failures/{kind}:Scalars:scalars"
        assert series.filter(pl.col("frame") == frame)[col].to_list() == [[float(n)]], (frame, kind)
    assert series.select(pl.sum_horizontal(pl.col("^/failures/.*:Scalars:scalars$").list.first())).sum().item() == table.height
    for r in table.iter_rows(named=True):  # each failure's entry at its frame names its kind and object
        col = f"{E.query(E.failure_log(r['kind'], r['object']))}:TextLog:text"
        at = logs.filter(pl.col("frame") == r["frame"])[col].to_list()
        assert at == [[at[0][0]]] and at[0][0].startswith(f"{r['kind']}: {r['object']}"), (r, at)


def test_the_recording_marks_the_failures_at_the_frames_the_listing_gives(default_run):
    _check_marks(default_run / "recording.rrd", find_failures(default_run))


def _unmarked_copy(run, dest):
    """The run folder as a run before the marks would have left it: its recording without them, its layout without their plot."""
    import shutil

    import rerun as rr
    from rerun.chunk import RrdReader

    from workbench.recording import blueprint
    from workbench.recording.marks import MARKS_CONTENT

    shutil.copytree(run, dest)
    reader = RrdReader(str(run / "recording.rrd"))
    e = reader.recordings()[0]
    rec = rr.RecordingStream(e.application_id, recording_id=e.recording_id, send_properties=False)
    rec.save(str(dest / "recording.rrd"))
    rec.send_chunks(reader.stream().drop(content=MARKS_CONTENT))
    rec.send_blueprint(blueprint(("max-mixture", "averaging"), "max-mixture"))
    rec.flush()
    rec.disconnect()
    return dest


def test_mark_rewrites_an_older_recording_with_the_marks_and_a_layout_that_shows_them(default_run, tmp_path):
    old = _unmarked_copy(default_run, tmp_path / "old")
    series, logs = _marks(old / "recording.rrd")
    assert series.height == 0 and logs.height == 0
    before = _world(old / "recording.rrd")
    p = _cli(old, "--mark")
    assert p.returncode == 0, p.stderr
    assert (
        subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(old / "recording.rrd")], capture_output=True).returncode == 0
    )
    _check_marks(old / "recording.rrd", find_failures(old))
    assert _world(old / "recording.rrd").shape == before.shape  # the rest of the recording as it was
    assert _cli(old, "--mark").returncode == 0  # marking again replaces the marks, it does not add to them
    _check_marks(old / "recording.rrd", find_failures(old))
    if viewer.available() is None:  # the viewer shows both: the run's own views and the failures' plot, over the same frames
        with viewer.headless_viewer() as (client, _):
            client.open(str((old / "recording.rrd").resolve()))
            state = viewer.wait_for(client, lambda s: viewer.shown_time(s) is not None and len(s.views) >= 7)
            origins = {v.origin for v in state.views}
            assert {"/failures", "/world", "/log", "/errors/camera_translation_m"} <= origins, origins
            assert len(state.recordings) == 1, state.recordings


def test_without_truth_the_report_keeps_the_modes_and_the_marks_the_branch_changes(tmp_path):
    from workbench.analysis.ambiguity import TRUTH_COLUMNS, class_report
    from workbench.analysis.failures import failure_marks

    run = _ambiguity_run(tmp_path / "a")
    hyp = pl.read_parquet(run / "hypotheses.parquet")
    hyp.with_columns(pl.lit(None, pl.Float64).alias("adds_m"), pl.lit(None, pl.Float64).alias("add_s_m")).write_parquet(run / "hypotheses.parquet")
    r = class_report(run, find_failures(run))
    assert r.classes.sort("object")["modes_mean"].to_list() == [1.0, 2.0]  # the modes need no truth
    assert all(r.classes[c].null_count() == 2 and c in r.absent for c in TRUTH_COLUMNS)
    assert "far" in r.absent and "far" not in r.classes.columns and r.classes["off_map"].to_list() == [0, 0]
    sw = _switch_run(tmp_path / "n", [(0.01, 0.3), (0.3, 0.01)], truth=False)
    marks = failure_marks(find_failures(sw))
    assert marks.kinds == ("switched", "null", "off_map") and marks.counts[:, 0].tolist() == [1, 1]
    assert [e[1] for e in marks.entries] == ["switched", "switched", "absent"] and "missed" in marks.entries[-1][4]
