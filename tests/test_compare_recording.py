"""The comparison recording (workbench.recording.comparison): two runs over the same frames in one
recording, each under run/<label>/, every entity and frame of its own recording kept; a run without
a recording shown from its tables; the layout drawn in a real browser; the viewer opening at the
frame where the runs differ most."""

import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import browser  # noqa: E402

from workbench.core import entities as E  # noqa: E402
from workbench.core.errors import InputError, RunFolderError, WorkbenchError  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.frontends.simulated import SimulatorConfig  # noqa: E402
from workbench.recording import ERROR_SERIES  # noqa: E402
from workbench.recording.comparison import (  # noqa: E402
    APP_ID,
    differ_most_frame,
    open_run,
    run_colors,
    write_comparison_recording,
)
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

FRAMES = 15


def _run(out, name, inclusion_rate=0.9, record=True):
    ds = SyntheticDataset(SyntheticConfig(frames=FRAMES, seed=1))  # one scene: the runs differ in their front end only
    res = run(
        RunSpec(
            ds, "simulated", SimulatorConfig(inclusion_rate=inclusion_rate), output=OutputSpec(out, name, progress=False, plots=False, record=record)
        )
    )
    return res.folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    return {"good": _run(out, "good"), "poor": _run(out, "poor", inclusion_rate=0.5)}


@pytest.fixture(scope="module")
def combined(runs, tmp_path_factory):
    return write_comparison_recording([("good", runs["good"]), ("poor", runs["poor"])], tmp_path_factory.mktemp("compare"))


def _contents(path: Path) -> dict[str, tuple[int, int, set[str], set[int]]]:
    """entity -> (rows, rows on the `frame` timeline, component columns, frames), read back as the viewer would load it."""
    from rerun.chunk import RrdReader

    out: dict[str, tuple[int, int, set[str], set[int]]] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        b = chunk.to_record_batch()
        rows, on_frame, comps, frames = out.get(chunk.entity_path, (0, 0, set(), set()))
        comps |= {n for n in b.schema.names if ":" in n}
        if "frame" in b.schema.names:
            frames |= set(b.column("frame").to_pylist())
            on_frame += b.num_rows
        out[chunk.entity_path] = (rows + b.num_rows, on_frame, comps, frames)
    return out


def _instances(path: Path, prefix: str, column: str) -> int:
    """How many instances of `column` the entities under prefix hold on the `frame` timeline."""
    from rerun.chunk import RrdReader

    n = 0
    for chunk in RrdReader(path).stream().filter(content=f"{prefix}/**", has_timeline="frame").to_chunks():
        b = chunk.to_record_batch()
        if column in b.schema.names:
            n += sum(len(v or []) for v in b.column(column).to_pylist())
    return n


def _under(contents: dict, label: str) -> dict:
    prefix = "/" + E.run_root(label)
    return {p[len(prefix) :]: v for p, v in contents.items() if p.startswith(prefix + "/")}


def test_each_run_under_its_root_with_every_entity_row_and_frame(runs, combined):
    from rerun.chunk import RrdReader

    assert combined.name == "compare.rrd"
    got = _contents(combined)
    for label, folder in runs.items():
        source = {p: v for p, v in _contents(folder / "recording.rrd").items() if p != "/__properties"}
        mine = _under(got, label)
        assert set(mine) == set(source), f"{label}: entities differ: {set(mine) ^ set(source)}"
        for p, want in source.items():
            assert mine[p] == want, f"{label}{p}: rows / components / frames differ"
        assert len(set().union(*(v[3] for v in mine.values()))) == FRAMES
    reader = RrdReader(combined)
    assert [r.application_id for r in reader.recordings()] == [APP_ID]  # one recording
    assert reader.blueprints(), "the comparison layout is in the file"
    sizes = sum((f / "recording.rrd").stat().st_size for f in runs.values())
    assert combined.stat().st_size <= 1.1 * sizes, f"{combined.stat().st_size} bytes > 1.1 x {sizes}"


def _panel_selection(path: Path):
    """The time selection of the file's blueprint time panel (min, max), or None."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        b = chunk.to_record_batch()
        if chunk.entity_path == "/time_panel" and "TimePanelBlueprint:time_selection" in b.schema.names:
            sel = b.column("TimePanelBlueprint:time_selection").to_pylist()[-1][0]
            return sel["min"], sel["max"]
    return None


def test_opens_where_the_runs_differ_most(runs, combined):
    good, poor = (open_run(label, f) for label, f in runs.items())
    frames = {label: pl.read_parquet(f / "frames.parquet").filter(pl.col("backend") == "max-mixture").sort("frame") for label, f in runs.items()}
    spread = np.abs(frames["good"]["camera_translation_m"].to_numpy() - frames["poor"]["camera_translation_m"].to_numpy())
    k = differ_most_frame([good, poor])
    assert k == int(frames["good"]["frame"][int(np.argmax(spread))]) and spread.max() > 0
    assert _panel_selection(combined) == (k, k)


def test_a_recording_without_tables(runs, tmp_path):
    import shutil

    for label in runs:  # the recordings alone: back ends and errors come from them
        (tmp_path / label).mkdir()
        shutil.copy(runs[label] / "recording.rrd", tmp_path / label)
    alone = [open_run(label, tmp_path / label) for label in runs]
    tables = [open_run(label, f) for label, f in runs.items()]
    assert [set(s.backends) for s in alone] == [set(s.backends) for s in tables] and alone[0].focus == "max-mixture"
    assert differ_most_frame(alone) == differ_most_frame(tables)


def test_a_run_without_recording_shows_from_its_tables(runs, tmp_path):
    folder = _run(tmp_path, "tables", record=False)
    assert not (folder / "recording.rrd").exists()
    out = write_comparison_recording([("good", runs["good"]), ("tables", folder)], tmp_path / "both.rrd", colors={"tables": (10, 20, 30)})
    mine = _under(_contents(out), "tables")
    table = pl.read_parquet(folder / "frames.parquet")
    for series in ERROR_SERIES:
        col = series.key  # frames.parquet names its columns after the series
        want = table.filter(pl.col(col).is_not_null() & pl.col(col).is_finite()).height
        got = sum(v[1] for p, v in mine.items() if p.startswith("/" + E.errors(series.key) + "/"))
        assert got == want, f"{series.key}: {got} rows of its series, {want} table rows"
    assert sum(v[1] for p, v in mine.items() if p.startswith("/" + E.errors("camera_translation_m") + "/")) == table.height
    hyps = pl.read_parquet(folder / "hypotheses.parquet")
    points = {p: v for p, v in mine.items() if p.startswith("/" + E.FRONTEND_HYPOTHESES + "/")}
    assert {p.rsplit("/", 1)[1] for p in points} == set(hyps["object"].unique().to_list())
    assert all(v[1] == FRAMES for v in points.values())  # a batch per frame, empty where the object has no hypotheses
    assert _instances(out, "/" + E.in_run("tables", E.FRONTEND_HYPOTHESES), "Points3D:positions") == hyps.height
    assert len(mine["/" + E.GT_CAMERA][3]) == FRAMES  # placed by the ground-truth camera (trajectories/ground_truth.tum)
    assert _under(_contents(out), "good")  # beside a run from its recording


def test_errors_name_the_run(runs, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RunFolderError, match=str(empty)):
        write_comparison_recording([("good", runs["good"]), ("empty", empty)], tmp_path / "x.rrd")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "recording.rrd").write_bytes(b"not a recording")
    with pytest.raises(RunFolderError, match="broken/recording.rrd"):
        write_comparison_recording([("broken", broken)], tmp_path / "x.rrd")
    with pytest.raises(InputError, match="twice"):
        write_comparison_recording([("a", runs["good"]), ("a", runs["poor"])], tmp_path / "x.rrd")
    with pytest.raises(InputError, match="letters"):
        write_comparison_recording([("a/b", runs["good"])], tmp_path / "x.rrd")
    assert issubclass(RunFolderError, WorkbenchError) and not list(tmp_path.glob("*.rrd")), "nothing written when it fails"


BROWSER = browser.available()
MIN_PIXELS = {"3d_active": 50, "image_active": 50, "image_inactive": 50, "series": 300}  # per run; measured ~150-500, ~300, ~900


@pytest.mark.skipif(BROWSER is not None, reason=f"no browser check: {BROWSER}")
def test_browser_draws_both_runs(combined, tmp_path):
    colors = list(run_colors(["good", "poor"]).values())
    least = {f"{k}_{i}": v for k, v in MIN_PIXELS.items() for i in range(2)}
    shot = browser.watch(combined, tmp_path / "compare.png", browser.at_least(least), measure=lambda png: browser.drawn_compare(png, colors))
    print(shot)
    short = {k: f"{shot.counts[k]} < {v}" for k, v in least.items() if shot.counts[k] < v}
    assert not short and not shot.crashed, f"pixels below the minimum: {short}; {shot}"


def test_native_viewer_opens_at_the_frame(combined):
    import viewer

    why = viewer.available()
    if why:
        pytest.skip(f"no headless viewer: {why}")
    k = _panel_selection(combined)[0]
    with viewer.headless_viewer() as (client, _):
        client.open(str(combined))
        state = viewer.wait_for(client, lambda s: viewer.shown_time(s) == ("frame", k), 120)
    assert viewer.shown_time(state) == ("frame", k), state
