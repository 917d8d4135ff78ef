"""The default layout in a real browser: Rerun's web viewer in headless Chromium draws the
hypotheses in the image and 3D views and the error series (tests/browser.py measures the pixels)."""

import pickle
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import browser  # noqa: E402

from workbench import rrd  # noqa: E402
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset  # noqa: E402
from workbench.pipeline import RunConfig, run  # noqa: E402

pytestmark = pytest.mark.skipif(browser.available() is not None, reason=f"no browser check: {browser.available()}")

# What a correct recording draws at frame 0 (measured: ~800, ~340, ~260, ~1,600 pixels).
MIN_PIXELS = {"3d_active": 200, "image_active": 100, "image_inactive": 100, "translation_error_series": 500}


def _shoot(tmp_path, name, in_process=False):
    ds = SyntheticDataset(SyntheticConfig(frames=25, seed=1))
    res = run(ds, RunConfig(out=tmp_path, name=name, frontend="simulated", progress=False, plots=False, record_in_process=in_process))
    png = tmp_path / f"{name}.png"
    console = browser.screenshot(res.folder / "recording.rrd", png)
    return browser.drawn(png), console


def test_viewer_draws_hypotheses_and_errors(tmp_path):
    got, console = _shoot(tmp_path, "ok")
    assert not any("Rerun has crashed" in ln for ln in console)
    for key, least in MIN_PIXELS.items():
        assert got[key] >= least, (key, got)


def test_check_fails_when_arrays_lose_their_nested_non_null_flags(tmp_path, monkeypatch):
    # The bug found in review: pyarrow arrays that went through pickle lose the nullability of
    # nested fields; the viewer then draws no Points3D / Points2D, and nothing reports an error.
    # The writer builds its archetypes itself now (nothing crosses a pickle), so the bug is made
    # on purpose: every logged batch goes through pickle, in a writer inside this process.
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
            batches.append(DescribedComponentBatch(Batch(arr), ComponentDescriptor(d.component, archetype=d.archetype, component_type=d.component_type)))
        rec.log(entity, batches, static=static)

    monkeypatch.setattr(rrd, "_emit", pickled)
    got, _ = _shoot(tmp_path, "broken", in_process=True)
    assert got["3d_active"] < MIN_PIXELS["3d_active"] and got["image_active"] < MIN_PIXELS["image_active"], got
