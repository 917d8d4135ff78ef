"""The MHPE front end's engines (issue 22, item 2): ONNX Runtime gives eager fp32's hypotheses,
the export is cached and reused, a missing engine falls back with one line, and "auto" picks only
a mode that agrees with fp32 within the stated tolerance. Nothing here depends on the machine's
speed (benchmarks/mhpe_engines.py measures that)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from workbench.core.geometry import make_pose
from workbench.core.records import PoseHypotheses
from workbench.frontends.mhpe import engine as eng
from workbench.frontends.mhpe.engine import MAX_ROTATION_DEG, MAX_TRANSLATION_REL, agrees, cpu_has_bf16, hypothesis_difference
from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS, MHPEFrontend


@pytest.fixture(autouse=True)
def _one_timing_round(monkeypatch):
    monkeypatch.setattr(eng, "TIMING_REPEATS", 1)  # what is timed does not matter here, only what is picked


@pytest.fixture(scope="module")
def scene():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    ds = SyntheticDataset(SyntheticConfig(frames=3))
    return ds, [ds.frame(i) for i in range(3)]


def _rotz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_the_tolerance_tells_a_rounding_from_another_pose():
    base = np.stack([make_pose(_rotz(10.0 * j), [0.3, -0.2, 2.0]) for j in range(5)])
    ref = [PoseHypotheses("mug", base)]
    for deg, ok in ((0.5 * MAX_ROTATION_DEG, True), (1.5 * MAX_ROTATION_DEG, False), (30.0, False)):
        moved = base.copy()
        moved[3, :3, :3] = moved[3, :3, :3] @ _rotz(deg)
        d = hypothesis_difference(ref, [PoseHypotheses("mug", moved)])
        assert d["rotation_deg"] == pytest.approx(deg, abs=1e-6) and agrees(d) is ok
    dist = np.linalg.norm(base[0, :3, 3])
    for rel, ok in ((0.5 * MAX_TRANSLATION_REL, True), (2 * MAX_TRANSLATION_REL, False)):
        moved = base.copy()
        moved[0, 0, 3] += rel * dist
        d = hypothesis_difference(ref, [PoseHypotheses("mug", moved)])
        assert d["translation_m"] == pytest.approx(rel * dist) and agrees(d) is ok
    assert not agrees(hypothesis_difference(ref, [PoseHypotheses("can", base)]))  # not the same objects


SESSION_ROUNDING_DEG, SESSION_ROUNDING_REL = 1e-3, 1e-6  # far below the engine tolerance (1 deg, 0.2 %), far above float rounding


def test_onnxruntime_gives_fp32s_hypotheses_and_exports_once(scene, tmp_path):
    ds, frames = scene
    ref = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="eager-fp32", cache=tmp_path)
    ort = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="onnxruntime", cache=tmp_path)
    for f in frames:
        a, b = ref(f), ort(f)
        assert len(a) >= 3
        d = hypothesis_difference(a, b)
        assert agrees(d), d
        # float rounding only, far inside the tolerance (measured: 4e-5 deg, 1e-7)
        assert d["rotation_deg"] < 0.01 and d["translation_rel"] < 1e-5 and d["weight"] < 1e-4, d
    e = ort.describe()["engine"]
    assert e["mode"] == "onnxruntime" and e["fallback"] is None and e["onnx"]["exported_now"] is True
    path = Path(e["onnx"]["file"])
    assert path.parent == tmp_path and ort.sha256 in path.name and path.stat().st_size > 1e6
    stamp = path.stat().st_mtime_ns

    again = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="onnxruntime", cache=tmp_path)
    d = hypothesis_difference(ort(frames[0]), again(frames[0]))
    # the same file, the same numbers up to float rounding: an engine's threads and kernels may round
    # differently from one session to the next (1.7e-6 deg seen on a CPU without AMX)
    assert d["rotation_deg"] < SESSION_ROUNDING_DEG and d["translation_rel"] < SESSION_ROUNDING_REL, d
    assert again.describe()["engine"]["onnx"]["exported_now"] is False and path.stat().st_mtime_ns == stamp
    assert sorted(tmp_path.iterdir()) == [path]  # no temporary file left beside it


def test_openvino_gives_fp32s_hypotheses_and_a_missing_one_says_its_pin(scene, tmp_path, monkeypatch, caplog):
    ds, frames = scene
    ref = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="eager-fp32", cache=tmp_path)
    ov = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="openvino", cache=tmp_path)
    for f in frames:
        d = hypothesis_difference(ref(f), ov(f))
        assert d["rotation_deg"] < 0.01 and d["translation_rel"] < 1e-5 and d["weight"] < 1e-4, d  # f32: rounding only
    e = ov.describe()["engine"]
    assert e["mode"] == "openvino" and e["fallback"] is None and e["onnx"]["openvino"] and Path(e["onnx"]["file"]).parent == tmp_path

    monkeypatch.setitem(sys.modules, "openvino", None)
    with caplog.at_level(logging.WARNING, logger="workbench.mhpe"):
        fe = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="openvino", cache=tmp_path)
        fe(frames[0])
    assert len(caplog.records) == 1 and f"pip install {eng.OPENVINO_PIN}" in caplog.records[0].getMessage()
    assert fe.engine in ("eager-fp32", "eager-bf16") and "openvino is not installed" in fe.describe()["engine"]["fallback"]


def test_a_damaged_cached_export_is_exported_again_for_every_engine(scene, tmp_path):
    ds, frames = scene
    fe = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, cache=tmp_path)
    path = eng.onnx_file(fe.sha256, tmp_path)
    path.write_bytes(b"not an onnx file")  # a cut-off copy, a full disk at the last export
    fe(frames[0])
    e = fe.describe()["engine"]
    assert e["fallback"] is None and e["onnx"]["exported_now"] is True and path.stat().st_size > 1e6
    assert {"onnxruntime", "openvino"} <= set(e["ms_per_frame"])  # both measured on the new file
    assert e["max_difference_from_fp32"]["onnxruntime"]["rotation_deg"] < 0.01 and e["max_difference_from_fp32"]["openvino"]["rotation_deg"] < 0.01


def test_a_missing_engine_falls_back_with_one_line(scene, tmp_path, monkeypatch, caplog):
    import onnxruntime

    ds, frames = scene
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` raises ImportError
    for requested in ("onnxruntime", "auto"):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="workbench.mhpe"):
            fe = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine=requested, cache=tmp_path)
            out = fe(frames[0])
            fe(frames[1])
        warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
        assert len(warnings) == 1 and "\n" not in warnings[0], warnings
        assert "onnxruntime is not installed" in warnings[0] and f"pip install {eng.ONNXRUNTIME_PIN}" in warnings[0]
        e = fe.describe()["engine"]
        assert e["requested"] == requested and "onnxruntime is not installed" in e["fallback"] and len(out) >= 3
        if requested == "onnxruntime":  # forced: the torch modes, nothing exported
            assert e["mode"] in ("eager-fp32", "eager-bf16") and e["onnx"] is None and not list(tmp_path.glob("*.onnx"))
        else:  # auto: the other modes, OpenVINO's among them, measured without it
            assert e["mode"] != "onnxruntime" and "onnxruntime" not in e["ms_per_frame"] and "openvino" in e["ms_per_frame"]

    # onnxruntime there, and no `onnx` to export with (nothing cached yet): the same, naming onnx
    monkeypatch.setitem(sys.modules, "onnxruntime", onnxruntime)
    monkeypatch.setitem(sys.modules, "onnx", None)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="workbench.mhpe"):
        fe = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="onnxruntime", cache=tmp_path / "empty")
        fe(frames[0])
    assert len(caplog.records) == 1 and f"pip install {eng.ONNX_PIN}" in caplog.records[0].getMessage()
    assert fe.engine != "onnxruntime" and "onnx package" in fe.describe()["engine"]["fallback"]


def test_auto_picks_the_fastest_mode_that_agrees_with_fp32(scene, tmp_path, monkeypatch):
    ds, frames = scene
    fe = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, cache=tmp_path)
    assert fe.engine is None  # chosen on the first frame with detections
    fe(frames[0])
    e = fe.describe()["engine"]
    measured = {"eager-fp32", "onnxruntime", "openvino"} | ({"eager-bf16", "openvino-bf16"} if cpu_has_bf16() else set())
    assert set(e["ms_per_frame"]) == measured and all(t > 0 for t in e["ms_per_frame"].values())
    assert set(e["max_difference_from_fp32"]) == measured - {"eager-fp32"}
    ok = ["eager-fp32"] + [m for m, d in e["max_difference_from_fp32"].items() if agrees(d)]
    assert e["mode"] == min(ok, key=e["ms_per_frame"].get) and e["fallback"] is None
    assert e["max_difference_from_fp32"]["onnxruntime"]["rotation_deg"] < 0.01
    assert e["max_difference_from_fp32"]["openvino"]["rotation_deg"] < 0.01  # f32: float rounding only
    assert e["chosen_on"].startswith("frame 0") and e["tolerance"] == {"rotation_deg": MAX_ROTATION_DEG, "translation_rel": MAX_TRANSLATION_REL}
    ref = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine="eager-fp32", cache=tmp_path)
    for f in frames:  # the chosen mode, on frames it was not chosen on
        assert agrees(hypothesis_difference(ref(f), fe(f)))
    # the next run on this machine keeps the mode measured here (so its hypotheses are the same), measuring nothing
    timed = []
    monkeypatch.setattr(MHPEFrontend, "_run", lambda self, *a, _r=MHPEFrontend._run: timed.append(1) or _r(self, *a))
    again = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, cache=tmp_path)
    kept = again(frames[0])
    assert again.engine == fe.engine and "kept for this machine" in again.describe()["engine"]["chosen_on"] and len(timed) == 1
    d = hypothesis_difference(fe(frames[0]), kept)
    assert d["rotation_deg"] < 1e-3 and d["translation_rel"] < 1e-6, d  # the same hypotheses: float rounding at most
    monkeypatch.undo()
    monkeypatch.setattr(eng, "TIMING_REPEATS", 1)
    monkeypatch.setattr(eng, "read_choice", lambda *a: None)  # below: measured afresh

    # an engine that gets the poses wrong is measured and never picked, however fast
    real = eng.OrtNetwork.__call__

    def wrong(self, x, geo):
        rot, trans, weight = real(self, x, geo)
        return rot.roll(1, dims=1), trans, weight  # quaternion components shifted: other rotations

    monkeypatch.setattr(eng.OrtNetwork, "__call__", wrong)
    bad = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, cache=tmp_path)
    bad(frames[0])
    e = bad.describe()["engine"]
    assert e["max_difference_from_fp32"]["onnxruntime"]["rotation_deg"] > 10 * MAX_ROTATION_DEG
    assert "onnxruntime" in e["ms_per_frame"] and bad.engine != "onnxruntime"


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("WORKBENCH_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert eng.cache_dir() == tmp_path / "xdg" / "workbench" / "mhpe"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # ignored, as the XDG spec says
    assert eng.cache_dir() == Path.home() / ".cache" / "workbench" / "mhpe"
    monkeypatch.setenv("WORKBENCH_CACHE", str(tmp_path / "wb"))
    assert eng.cache_dir() == tmp_path / "wb" / "mhpe"
    with pytest.raises(ValueError, match="unknown MHPE engine"):
        MHPEFrontend(SHIPPED_WEIGHTS, None, engine="tensorrt")
