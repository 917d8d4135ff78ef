"""The default layout in a real browser: Rerun's web viewer in headless Chromium draws the
hypotheses in the image and 3D views and the error series (tests/browser.py measures the pixels)."""

import pickle
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import browser  # noqa: E402

from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.recording import writer as recording_writer  # noqa: E402
from workbench.run.pipeline import run  # noqa: E402
from workbench.run.spec import OutputSpec, RunSpec  # noqa: E402

pytestmark = pytest.mark.skipif(browser.available() is not None, reason=f"no browser check: {browser.available()}")

MIN_PIXELS = browser.MIN_PIXELS
HYPOTHESES = ("3d_active", "image_active")


def _record(out, name, in_process=False):
    ds = SyntheticDataset(SyntheticConfig(frames=25, seed=1))
    res = run(RunSpec(ds, "simulated", output=OutputSpec(out, name, progress=False, plots=False, record_in_process=in_process)))
    return res.folder / "recording.rrd"


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """A correct run (25 frames, every default back end); its folder."""
    return _record(tmp_path_factory.mktemp("browser"), "ok").parent


@pytest.fixture(scope="module")
def watched(good_run):
    """A correct recording, watched until everything it should draw is drawn, legends included;
    (the shot, what each plot's legend should name)."""
    return browser.watch_default(good_run, good_run.parent / "ok.png")


@pytest.fixture(scope="module")
def good(watched):
    return watched[0]


def test_viewer_draws_hypotheses_and_errors(good):
    print(good)
    short = {k: f"{good.counts[k]} < {least}" for k, least in MIN_PIXELS.items() if good.counts[k] < least}
    assert not short and not good.crashed, f"pixels below the minimum: {short}; {good}"


def test_every_plot_legend_names_every_series_it_draws(watched):
    """At the browser's 1600x1000, each plot of the default layout has a legend entry (its dot) for
    every series the run logged to it: the six default back ends in the camera plots, five in the
    landmark plot (odometry has no landmarks), each object in the active-branch plot, each failure
    kind in the failures plot (stacked in the right column, the error plots showed three of six)."""
    shot, colors = watched
    sizes = {plot: len(names) for plot, names in colors.items()}
    assert sizes == {"translation_error": 6, "rotation_error": 6, "landmark_error": 5, "active": 5, "failures": 8}, sizes
    missing = browser.legends_missing(shot.png, colors)
    assert not missing and shot.met, f"series drawn but not in their plot's legend: {missing}; {shot}"


def test_check_fails_when_arrays_lose_their_nested_non_null_flags(good, tmp_path, monkeypatch):
    # pyarrow arrays that go through pickle lose the nullability of nested fields; the viewer then
    # draws no Points3D / Points2D, and nothing reports an error. The writer builds its archetypes
    # itself (no Arrow array crosses its pipe), so the check's failure is made on purpose: every
    # logged batch goes through pickle, in a writer inside this process.
    from rerun._baseclasses import ComponentDescriptor, DescribedComponentBatch

    class Batch:
        def __init__(self, array):
            self.array = array

        def as_arrow_array(self):
            return self.array

    def pickled(rec, entity, archetype, static=False):
        batches = []
        for c in archetype.as_component_batches():
            d = c.component_descriptor()
            arr = pickle.loads(pickle.dumps(c.as_arrow_array()))
            batches.append(
                DescribedComponentBatch(Batch(arr), ComponentDescriptor(d.component, archetype=d.archetype, component_type=d.component_type))
            )
        rec.log(entity, batches, static=static)

    monkeypatch.setattr(recording_writer, "_emit", pickled)
    rec = _record(tmp_path, "broken", in_process=True)
    assert good.met, f"the correct recording did not draw in time, so absence cannot be judged: {good}"
    # Absence is judged once the page has drawn its error series (the recording is loaded) and then
    # had three times as long as the correct recording needed from its series to everything (at
    # least 5 screenshots' worth) on this machine; stops if hypotheses show.
    series_at: list[float] = []
    good_series_s = next(t for t, c in good.history if c["translation_error_series"] >= MIN_PIXELS["translation_error_series"])
    good_drawn_s = next(t for t, c in good.history if browser.at_least(MIN_PIXELS)(c))  # its legends are not judged here
    grace_s = max(3 * (good_drawn_s - good_series_s), 10.0)

    def judged(c):
        now = time.monotonic()
        if c["translation_error_series"] >= MIN_PIXELS["translation_error_series"] and not series_at:
            series_at.append(now)
        return any(c[k] >= MIN_PIXELS[k] for k in HYPOTHESES) or bool(series_at and now - series_at[0] >= grace_s)

    shot = browser.watch(rec, tmp_path / "broken.png", judged)
    print(shot)
    assert all(c[k] < MIN_PIXELS[k] for _, c in shot.history for k in HYPOTHESES), f"hypotheses drawn from a broken recording: {shot}"
    assert series_at and shot.met, f"the viewer never drew the error series of the broken recording: {shot}"
