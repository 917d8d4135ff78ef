"""From a table row to the frame: python -m workbench.failures lists a run's ambiguity failures, each
with the command that opens the recording there, and that command moves a viewer to the frame
(issue: the analyst's view)."""

import re
import subprocess
import sys

import polars as pl
import pytest
import viewer

from workbench.failures import find_failures, open_in_viewer
from workbench.stats import backend_view


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The default job (the shipped MHPE, every default back end), shortened."""
    out = tmp_path_factory.mktemp("failures")
    p = subprocess.run([sys.executable, "-m", "workbench.process", "synthetic", "--frames", "30", "--out", str(out), "--name", "d"], capture_output=True, text=True)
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
    act = view.group_by("frame", "object").agg(pl.col("hypothesis").filter(pl.col("active_online")).first().alias("a"),
                                               pl.col("hypothesis").filter(pl.col("active_final")).first().alias("b"))  # fmt: skip
    n_switched = act.filter(pl.col("a") != pl.col("b")).height
    assert f"switched: {n_switched} observations" in p.stdout
    best = view.group_by("frame", "object").agg(pl.col("adds_m").min())
    assert f"missed: {best.filter(pl.col('adds_m') > 0.1).height} observations" in p.stdout  # 2 cm x the scene's scale 5
    f = find_failures(default_run)
    assert len(rows) == f.switched.height + f.missed.height + f.far.height + f.null.height > 0


def test_cli_errors_name_the_problem(tmp_path, default_run):
    p = _cli(tmp_path)
    assert p.returncode == 2 and "hypotheses.parquet: missing" in p.stderr
    p = _cli(default_run, "--backend", "hybrid")
    assert p.returncode == 2 and "back end 'hybrid' did not run" in p.stderr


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
