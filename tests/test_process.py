"""The command line end to end: run folder, recording read back, errors for bad inputs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench.core.records import SkippedFrame
from workbench.datasets.synthetic import SyntheticConfig
from workbench.datasets.ycbv import YcbvDataset
from workbench.generate import generate


def _process(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "workbench.process", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    generate(SyntheticConfig(frames=12, seed=4), root, progress=False)
    return root


def _read_recording(path: Path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().collect()


def test_default_run_writes_folder_and_recording(tmp_path):
    p = _process("synthetic", "--frames", 15, "--out", tmp_path, "--name", "run")
    assert p.returncode == 0, p.stderr
    folder = tmp_path / "run"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["frames"] == 15 and summary["frontend"] == "mhpe"  # the shipped model, by default
    assert "max-mixture" in p.stdout and "recording.rrd" in p.stdout
    store = _read_recording(folder / "recording.rrd")
    df = pl.from_arrow(store.reader(index="frame", contents="/world/ground_truth/camera/**").to_arrow_table())
    assert df["frame"].n_unique() == 15
    cols = " ".join(df.columns)
    for part in ("image/rgb:EncodedImage", "depth/depth:EncodedDepthImage", "image/boxes:Boxes2D", "camera:Transform3D"):
        assert part in cols, part
    assert "Pinhole" in str(store.summary())  # logged once, static
    # the logged per-frame error of a back end equals the one recomputed from its online estimate
    err = pl.from_arrow(store.reader(index="frame", contents="/errors/camera_translation_m/max-mixture").to_arrow_table())
    assert err.height == 15

    def translations(entity):
        t = pl.from_arrow(store.reader(index="frame", contents=entity).to_arrow_table()).sort("frame")
        col = next(c for c in t.columns if c.endswith(":Transform3D:translation"))
        return dict(zip(t["frame"].to_list(), (np.asarray(v[0], dtype=np.float64) for v in t[col])))

    online, truth = translations("/world/max-mixture/camera"), translations("/world/ground_truth/camera")
    logged = dict(zip(err["frame"].to_list(), (v[0] for v in err[next(c for c in err.columns if c.endswith("Scalars:scalars"))])))
    assert set(online) == set(truth) == set(logged) == set(range(15))
    recomputed = {k: float(np.linalg.norm(online[k] - truth[k])) for k in logged}
    assert logged == pytest.approx(recomputed, abs=1e-5) and max(recomputed.values()) > 1e-3  # float32 poses in the recording
    verify = subprocess.run(
        [str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(folder / "recording.rrd")], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr


def test_generated_dataset_round_trip(generated):
    from workbench.datasets.synthetic import SyntheticDataset

    src = SyntheticDataset(SyntheticConfig(frames=12, seed=4))
    ds = YcbvDataset(
        generated, "0000", trajectory=generated / "trajectories/ground_truth/0000.txt", odometry=generated / "trajectories/odometry/0000.txt"
    )
    assert ds.intrinsics.fx == src.intrinsics.fx and ds.intrinsics.width == 640
    assert set(ds.models) <= set(src.models)
    for a, b in zip(src, ds):
        assert np.allclose(a.gt_camera_pose, b.gt_camera_pose, atol=1e-6)
        assert np.allclose(a.odometry_pose, b.odometry_pose, atol=1e-6)
        assert np.array_equal(a.rgb, b.rgb)
        assert np.abs(a.depth - b.depth).max() < 6e-4  # millimetre quantisation
        assert [d.object for d in a.detections] == [d.object for d in b.detections]
        for da, db in zip(a.detections, b.detections):
            assert np.allclose(da.box, db.box, atol=0.01)
            assert np.allclose(a.gt_object_poses[da.object], b.gt_object_poses[db.object], atol=1e-6)
    for name, T in ds.gt_landmarks.items():
        assert np.allclose(T, src.gt_landmarks[name], atol=1e-6)


def test_not_a_dataset_and_missing_video(tmp_path, generated):
    p = _process(tmp_path)
    assert p.returncode == 2 and "not a dataset" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = _process(tmp_path / "nope")
    assert p.returncode == 2 and "no such dataset" in p.stderr
    p = _process(generated, "--video", "0099")
    assert p.returncode == 2 and "0099" in p.stderr and "0000" in p.stderr and "Traceback" not in p.stderr


def test_bad_frames_are_skipped_and_reported(tmp_path, generated):
    import shutil

    root = tmp_path / "bad"
    shutil.copytree(generated, root)
    d = root / "data" / "0000"
    (d / "000003-color.png").write_bytes((d / "000003-color.png").read_bytes()[:200])  # truncated
    (d / "000005-meta.mat").write_bytes(b"not a mat file")  # corrupt
    (d / "000007-depth.png").unlink()  # missing
    frames = list(YcbvDataset(root, "0000"))
    skipped = [f for f in frames if isinstance(f, SkippedFrame)]
    assert [s.index for s in skipped] == [2, 4, 6]
    assert "000003-color.png" in skipped[0].reason and "corrupt or truncated" in skipped[0].reason
    assert "000005-meta.mat" in skipped[1].reason and "000007-depth.png is missing" in skipped[2].reason
    tr = root / "trajectories"
    p = _process(
        root,
        "--video",
        "0000",
        "--trajectory",
        tr / "ground_truth/0000.txt",
        "--odometry",
        tr / "odometry/0000.txt",
        "--out",
        tmp_path,
        "--name",
        "r",
        "--backend",
        "max-mixture",
    )
    assert p.returncode == 0, p.stderr
    summary = json.loads((tmp_path / "r/summary.json").read_text())
    assert summary["skipped_frames"]["count"] == 3 and summary["frames"] == 9
    assert any("000005-meta.mat" in r for r in summary["skipped_frames"]["reasons"])
    assert "skipped" in p.stdout + p.stderr


def test_bad_trajectory_file_is_a_clear_error(tmp_path, generated):
    bad = tmp_path / "bad.txt"
    lines = (generated / "trajectories/odometry/0000.txt").read_text().splitlines()
    bad.write_text("\n".join(lines[:3] + ["0.3 1 2 three 0 0 0 1"] + lines[4:]) + "\n")
    p = _process(generated, "--video", "0000", "--odometry", bad)
    assert p.returncode == 2 and "bad.txt:4" in p.stderr and "Traceback" not in p.stderr
    short = tmp_path / "short.txt"
    short.write_text("\n".join(lines[:5]) + "\n")
    p = _process(generated, "--video", "0000", "--trajectory", generated / "trajectories/ground_truth/0000.txt", "--odometry", short)
    assert p.returncode == 2 and "short.txt" in p.stderr and "5 poses" in p.stderr


def test_real_video_without_odometry_records_frames(tmp_path, ycbv_root):
    p = _process(ycbv_root, "--video", "0050", "--frames", 5, "--out", tmp_path, "--name", "y", "--no-rgbd-odometry", "--mhpe-engine", "eager-fp32")
    assert p.returncode == 0, p.stderr
    assert "no odometry for ycbv/0050" in p.stdout + p.stderr  # says why the back ends did not run
    store = _read_recording(tmp_path / "y/recording.rrd")
    df = pl.from_arrow(store.reader(index="frame", contents="/world/ground_truth/camera/image/**").to_arrow_table())
    assert df["frame"].n_unique() == 5
