"""From a table row to the frame: python -m workbench.failures lists a run's ambiguity failures, each
with the command that opens the recording there, and that command moves a viewer to the frame
(issue: the analyst's view)."""

import re
import subprocess
import sys

import polars as pl
import pytest
import viewer
from incli import call

from workbench.failures import find_failures, open_in_viewer
from workbench.tables import backend_view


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
            choices.append({"backend": "max-mixture", "frame": frame, "object": "can", "hypothesis": j, "active_online": j == 0, "active_final": j == 1,
                            "mahalanobis": 1.0})  # fmt: skip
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
