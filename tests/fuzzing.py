"""Property-based fuzzing of every reader of user files (hypothesis library).

Property, for every reader: an input either loads to valid records or raises the workbench's own
error type (workbench.core.errors.WorkbenchError) with a message naming the file. Any other exception
is a crash. Used by tests/test_fuzz.py (a bounded number of examples per reader) and by
benchmarks/fuzz.py (a larger run, with counts).
"""

from __future__ import annotations

import functools
import io
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from hypothesis import strategies as st

from workbench.core.errors import WorkbenchError

W, H = 64, 48  # small images: the readers' checks do not depend on the size
CLASSES = ["mug", "can", "box"]
NASTY_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-320, 0.0, -0.0, 1e20, -7.5]
NASTY_TEXT = ["", " ", "nan", "inf", "-inf", "1e999", "0x10", "１２", "é", "🦆", "\x00", "\t", ",", "'", '"', "NULL", "-", "1,5", "9" * 400]


# --- byte- and line-level damage ----------------------------------------------------------


@st.composite
def damaged_bytes(draw, data: bytes) -> bytes:
    """Truncated, bytes flipped, bytes inserted, or untouched."""
    kind = draw(st.sampled_from(["none", "truncate", "flip", "insert", "empty"]))
    if kind == "none" or not data:
        return data
    if kind == "empty":
        return b""
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    b = bytearray(data)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] = draw(st.integers(0, 255))
        return bytes(b)
    i = draw(st.integers(0, len(b)))
    return bytes(b[:i]) + draw(st.binary(min_size=1, max_size=64)) + bytes(b[i:])


@st.composite
def damaged_lines(draw, lines: list[str]) -> str:
    """Lines replaced by nasty tokens, fields dropped or added, lines duplicated, shuffled."""
    lines = list(lines)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["token", "drop_field", "add_field", "dup", "swap", "blank", "unicode"]))
        i = draw(st.integers(0, len(lines) - 1))
        parts = lines[i].split()
        if op == "token" and parts:
            parts[draw(st.integers(0, len(parts) - 1))] = draw(st.sampled_from(NASTY_TEXT + [repr(f) for f in NASTY_FLOATS]))
            lines[i] = " ".join(parts)
        elif op == "drop_field" and parts:
            del parts[draw(st.integers(0, len(parts) - 1))]
            lines[i] = " ".join(parts)
        elif op == "add_field":
            lines[i] = lines[i] + " " + draw(st.sampled_from(NASTY_TEXT + ["1.0"]))
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap" and len(lines) > 1:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "blank":
            lines[i] = ""
        elif op == "unicode":
            lines[i] = draw(st.text(max_size=40))
    return "\n".join(lines) + "\n"


# --- readers, their valid inputs, and what "valid records" means ---------------------------


@dataclass
class Reader:
    name: str
    filename: str
    strategy: Callable[[], st.SearchStrategy]  # -> bytes to write to `filename`
    load: Callable[[Path], object]
    check: Callable[[object], None]  # asserts the loaded records are valid
    valid: Callable[[], bytes]  # an undamaged input: the reference for what a load costs here


def _rigid_ok(T: np.ndarray) -> None:
    assert T.shape == (4, 4) and np.all(np.isfinite(T)), T
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and abs(np.linalg.det(R) - 1) < 1e-5


def _tum_lines() -> list[str]:
    return [f"{0.1 * k:.1f} {k} 0 1.5 0 0 {math.sin(k / 10):.6f} {math.cos(k / 10):.6f}" for k in range(6)]


def _tum_load(p: Path):
    from workbench.datasets.tum import read_tum

    return read_tum(p)


def _tum_check(r) -> None:
    stamps, poses = r
    assert len(stamps) == len(poses) >= 1 and np.all(np.isfinite(stamps)) and np.all(np.diff(stamps) > 0)
    for T in poses:
        _rigid_ok(T)


def _box_lines() -> list[str]:
    return ["mug 3 4 30 40", "can 10.5 2 60 47", "box 0 0 64 48"]


def _box_load(p: Path):
    from workbench.datasets.ycbv import read_boxes

    warnings: list[str] = []
    return read_boxes(p, CLASSES, W, H, warnings), warnings


def _box_check(r) -> None:
    dets, warnings = r
    for d in dets:
        x1, y1, x2, y2 = d.box
        assert d.object in CLASSES and np.all(np.isfinite(d.box)) and 0 <= x1 < x2 <= W and 0 <= y1 < y2 <= H, d
    assert all(isinstance(w, str) for w in warnings)


def _hyp_rows():
    import polars as pl

    rows = [
        {"frame": f, "object": o, "hypothesis": j, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "tx": 0.1 * j, "ty": 0.0, "tz": 3.0, "weight": 1.0 + j}
        for f in range(2)
        for o in ("mug", "can")
        for j in range(3)
    ]
    return pl.DataFrame(rows)


def _table_bytes(df, fmt: str) -> bytes:
    buf = io.BytesIO()
    (df.write_parquet if fmt == "parquet" else df.write_csv)(buf)
    return buf.getvalue()


@st.composite
def _hyp_table(draw, fmt: str):
    import polars as pl

    df = _hyp_rows()
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["value", "drop_col", "add_col", "str_col", "dup_row", "name", "int_col", "null"]))
        col = draw(st.sampled_from(df.columns)) if df.columns else None
        i = draw(st.integers(0, max(0, df.height - 1)))
        if op == "value" and col and df.height and df.schema[col].is_numeric():
            v = draw(st.sampled_from(NASTY_FLOATS))
            df = df.with_columns(pl.when(pl.int_range(pl.len()) == i).then(pl.lit(v)).otherwise(pl.col(col).cast(pl.Float64)).alias(col))
        elif op == "drop_col" and col:
            df = df.drop(col)
        elif op == "add_col":
            df = df.with_columns(pl.lit(draw(st.sampled_from(NASTY_TEXT))).alias(draw(st.sampled_from(["extra", "backend", "é", ""]))))
        elif op == "str_col" and col:
            df = df.with_columns(pl.col(col).cast(pl.String))
        elif op == "int_col" and col and df.schema[col].is_numeric():
            df = df.with_columns(pl.col(col).cast(pl.Float64, strict=False).fill_nan(0).cast(pl.Int64, strict=False))
        elif op == "dup_row" and df.height:
            df = pl.concat([df, df[i : i + 1]])
        elif op == "name" and "object" in df.columns and df.height:
            df = df.with_columns(
                pl.when(pl.int_range(pl.len()) == i)
                .then(pl.lit(draw(st.text(max_size=12))))
                .otherwise(pl.col("object").cast(pl.String))
                .alias("object")
            )
        elif op == "null" and col and df.height:
            df = df.with_columns(pl.when(pl.int_range(pl.len()) == i).then(None).otherwise(pl.col(col)).alias(col))
    return draw(damaged_bytes(_table_bytes(df, fmt)))


def _hyp_load(p: Path):
    from workbench.frontends.file import read_hypotheses

    return read_hypotheses(p, {"mug", "can"})


def _hyp_check(r) -> None:
    by_frame, counts = r
    for hyps in by_frame.values():
        for h in hyps:
            assert h.n >= 1
            for T in h.poses:
                _rigid_ok(T)
            if h.weights is not None:
                assert np.all(np.isfinite(h.weights)) and np.all(h.weights > 0) and abs(h.weights.sum() - 1) < 1e-9
    assert all(isinstance(v, int) and v >= 0 for v in counts.values())


def _meta_dict() -> dict:
    T = np.zeros((3, 4, 2))
    T[:, :3, 0] = T[:, :3, 1] = np.eye(3)
    T[2, 3, :] = 1.0
    return {
        "cls_indexes": np.array([[1], [3]]),
        "poses": T,
        "factor_depth": np.array([[10000.0]]),
        "intrinsic_matrix": np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]]),
        "rotation_translation_matrix": np.hstack([np.eye(3), np.zeros((3, 1))]),
    }


def _mat_bytes(m: dict) -> bytes:
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, m)
    return buf.getvalue()


@st.composite
def _meta_bytes(draw):
    m = _meta_dict()
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(m)))
        op = draw(st.sampled_from(["drop", "nan", "string", "shape", "huge", "neg"]))
        if op == "drop":
            m.pop(key, None)
        elif key in m and op == "string":
            m[key] = np.array(draw(st.sampled_from(NASTY_TEXT[1:])) or "x")
        elif key in m and op == "shape":
            m[key] = np.asarray(m[key]).ravel()[: draw(st.integers(0, 6))]
        elif key in m and np.asarray(m[key]).dtype.kind in "fiu":
            a = np.asarray(m[key], dtype=float).copy()
            if a.size:
                a.flat[draw(st.integers(0, a.size - 1))] = {"nan": math.nan, "huge": 1e300, "neg": -3.0}[op]
            m[key] = a
    return draw(damaged_bytes(_mat_bytes(m)))


def _meta_load(p: Path):
    from workbench.datasets.ycbv import read_meta

    return read_meta(p, len(CLASSES))


def _meta_check(m) -> None:
    assert len(m["cls_indexes"]) == len(m["poses"]) and all(1 <= c <= len(CLASSES) for c in m["cls_indexes"])
    for T in m["poses"] + ([m["T_cw"]] if "T_cw" in m else []):
        _rigid_ok(T)
    if "factor_depth" in m:
        assert np.isfinite(m["factor_depth"]) and m["factor_depth"] > 0
    if "K" in m:
        K = m["K"]
        assert K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0


@st.composite
def _png(draw, kind: str):
    dtype = draw(st.sampled_from([np.uint16, np.uint8])) if kind == "depth" else np.uint8
    shape = draw(st.sampled_from([(H, W), (H, W, 3), (H // 2, W), (H, W, 4)])) if draw(st.booleans()) else ((H, W) if kind == "depth" else (H, W, 3))
    return draw(damaged_bytes(_png_bytes(dtype, shape, draw(st.integers(0, 99)))))


def _png_bytes(dtype, shape, seed: int) -> bytes:
    import cv2

    img = np.random.default_rng(seed).integers(0, 4000 if dtype == np.uint16 else 255, shape).astype(dtype)
    return cv2.imencode(".png", img)[1].tobytes()


def _color_load(p: Path):
    from workbench.datasets.images import read_color

    return read_color(p, W, H)


def _color_check(img) -> None:
    assert img.shape == (H, W, 3) and img.dtype == np.uint8


def _depth_load(p: Path):
    from workbench.datasets.images import read_depth

    return read_depth(p, W, H, 10000.0)


def _depth_check(r) -> None:
    d, warnings = r
    assert d.shape == (H, W) and d.dtype == np.float32 and np.all(np.isfinite(d)) and np.all(d >= 0)


def _xyz_lines() -> list[str]:
    return [f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in np.random.default_rng(0).normal(0, 0.05, (8, 3))]


def _xyz_load(p: Path):
    from workbench.core.objects import load_model_folder

    folder = p.parent / "obj"
    folder.mkdir(exist_ok=True)
    p.replace(folder / "points.xyz")
    return load_model_folder(folder, "mug", load_mesh=False)


def _xyz_check(m) -> None:
    assert len(m.points) >= 1 and np.all(np.isfinite(m.points)) and m.points.shape[1] == 3 and np.isfinite(m.diameter)


def _rgb_list_lines() -> list[str]:
    return ["# color images", "# timestamp filename"] + [
        f"{1305031102.175304 + k / 30:.6f} rgb/{1305031102.175304 + k / 30:.6f}.png" for k in range(5)
    ]


def _rgb_list_load(p: Path):
    from workbench.datasets.tum_rgbd import read_list

    return read_list(p)


def _rgb_list_check(r) -> None:
    stamps, names = r
    assert len(stamps) == len(names) >= 1 and np.all(np.isfinite(stamps)) and np.all(np.diff(stamps) > 0)
    assert all(isinstance(n, str) and n and not any(c.isspace() for c in n) for n in names)


CKPT_FORMATS = ["workbench-mhpe-weights-2", "workbench-mhpe-2", "other", 3]


def _ckpt_cfg() -> dict:
    return {
        "n_hypotheses": 5,
        "classes": ["mug"],
        "diameters": [0.5],
        "trunk": "resnet18",
        "input": "crop",
        "crop_size": 96,
        "depth": True,
        "allocentric": True,
        "weight_branch": True,
    }


def _ckpt_file(cfg: dict, fmt) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save({"format": fmt, "model_config": cfg, "model": {"w": torch.zeros(2)}}, buf)
    return buf.getvalue()


@st.composite
def _ckpt_bytes(draw):
    cfg = _ckpt_cfg()
    for _ in range(draw(st.integers(0, 3))):
        k = draw(st.sampled_from(sorted(cfg) + ["unknown_field"]))
        cfg[k] = draw(st.sampled_from([None, "x", -1, 0, 1e9, [], {}, True, 2.5, ["a", 3]]))
    return draw(damaged_bytes(_ckpt_file(cfg, draw(st.sampled_from(CKPT_FORMATS)))))


def _ckpt_load(p: Path):
    from workbench.frontends.mhpe.model import MHPEConfig, read_model_file

    state = read_model_file(p)
    return MHPEConfig.from_dict(state.get("model_config"), str(p))


def _ckpt_check(cfg) -> None:
    assert isinstance(cfg.n_hypotheses, int) and cfg.n_hypotheses >= 1 and all(isinstance(c, str) for c in cfg.classes)
    assert len(cfg.diameters) == len(cfg.classes) and all(d > 0 for d in cfg.diameters)


@functools.lru_cache(maxsize=2)
def _bag_bytes(fmt: str) -> bytes:
    """A small bag (3 frames of W x H) with every topic the bag reader reads, as the writer writes it."""
    from workbench.core.records import CameraIntrinsics, Detection, Frame, PoseHypotheses
    from workbench.datasets.bag_writer import write_bag

    rng = np.random.default_rng(0)
    K = CameraIntrinsics(50.0, 50.0, W / 2, H / 2, W, H)
    T = np.eye(4)
    T[2, 3] = 1.0
    frames = [
        Frame(
            index=k,
            timestamp=0.1 * k,
            rgb=rng.integers(0, 255, (H, W, 3)).astype(np.uint8),
            depth=rng.uniform(0.5, 3.0, (H, W)).astype(np.float32),
            detections=[Detection("mug", (3.0, 4.0, 30.0, 40.0))],
            gt_camera_pose=np.eye(4),
            odometry_pose=np.eye(4),
            intrinsics=K,
        )
        for k in range(3)
    ]
    hyps = lambda frame: [PoseHypotheses("mug", np.stack([T, T]), np.array([0.7, 0.3]))]  # noqa: E731
    with tempfile.TemporaryDirectory() as d:
        path = write_bag(Path(d) / "run", frames, K, fmt, landmarks={"mug": T}, hypotheses=hyps)
        return (path / "run.mcap" if fmt == "mcap" else path).read_bytes()


def _bag_load(p: Path):
    from workbench.datasets import open_dataset
    from workbench.datasets.bag import BagOptions

    return list(open_dataset(str(p), format_options=BagOptions(groundtruth_frame="camera_gt")))


def _bag_check(items) -> None:
    from workbench.core.records import Frame, SkippedFrame

    stamps = []
    for it in items:
        assert isinstance(it, (Frame, SkippedFrame)), it
        if isinstance(it, SkippedFrame):
            assert isinstance(it.reason, str) and it.reason
            continue
        assert it.rgb.shape == (H, W, 3) and it.rgb.dtype == np.uint8
        assert it.depth.shape == (H, W) and it.depth.dtype == np.float32 and np.all(np.isfinite(it.depth)) and np.all(it.depth >= 0)
        assert it.image_id == round(it.timestamp * 1e9) and it.intrinsics.fx > 0 and it.intrinsics.fy > 0
        for T in [it.odometry_pose, it.gt_camera_pose, *it.gt_object_poses.values()]:
            if T is not None:
                _rigid_ok(T)
        stamps.append(it.image_id)
    assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps


def _text(lines: list[str]) -> bytes:
    return ("\n".join(lines) + "\n").encode()


READERS = [
    Reader(
        "TUM trajectory",
        "traj.txt",
        lambda: damaged_lines(_tum_lines()).map(str.encode).flatmap(damaged_bytes),
        _tum_load,
        _tum_check,
        lambda: _text(_tum_lines()),
    ),
    Reader(
        "YCB-Video -box.txt",
        "000001-box.txt",
        lambda: damaged_lines(_box_lines()).map(str.encode).flatmap(damaged_bytes),
        _box_load,
        _box_check,
        lambda: _text(_box_lines()),
    ),
    Reader("hypotheses CSV", "hyps.csv", lambda: _hyp_table("csv"), _hyp_load, _hyp_check, lambda: _table_bytes(_hyp_rows(), "csv")),
    Reader("hypotheses parquet", "hyps.parquet", lambda: _hyp_table("parquet"), _hyp_load, _hyp_check, lambda: _table_bytes(_hyp_rows(), "parquet")),
    Reader("YCB-Video -meta.mat", "000001-meta.mat", _meta_bytes, _meta_load, _meta_check, lambda: _mat_bytes(_meta_dict())),
    Reader("colour PNG", "000001-color.png", lambda: _png("color"), _color_load, _color_check, lambda: _png_bytes(np.uint8, (H, W, 3), 0)),
    Reader("depth PNG", "000001-depth.png", lambda: _png("depth"), _depth_load, _depth_check, lambda: _png_bytes(np.uint16, (H, W), 0)),
    Reader(
        "model points.xyz",
        "points.xyz",
        lambda: damaged_lines(_xyz_lines()).map(str.encode).flatmap(damaged_bytes),
        _xyz_load,
        _xyz_check,
        lambda: _text(_xyz_lines()),
    ),
    Reader(
        "TUM RGB-D rgb.txt",
        "rgb.txt",
        lambda: damaged_lines(_rgb_list_lines()).map(str.encode).flatmap(damaged_bytes),
        _rgb_list_load,
        _rgb_list_check,
        lambda: _text(_rgb_list_lines()),
    ),
    Reader("MHPE weights file", "model.pt", _ckpt_bytes, _ckpt_load, _ckpt_check, lambda: _ckpt_file(_ckpt_cfg(), CKPT_FORMATS[0])),
    Reader("MCAP bag", "run.mcap", lambda: damaged_bytes(_bag_bytes("mcap")), _bag_load, _bag_check, lambda: _bag_bytes("mcap")),
    Reader("ROS 1 bag", "run.bag", lambda: damaged_bytes(_bag_bytes("rosbag1")), _bag_load, _bag_check, lambda: _bag_bytes("rosbag1")),
]


class Crash(AssertionError):
    pass


# A damaged input that takes longer than SLOW_FACTOR references to load or refuse counts as a hang.
# The reference is measured on this machine, in this process: the slower of the reader's first load
# of its valid input (its imports, a helper process) and starting a Python that imports numpy and
# scipy (what a respawned .mat helper costs), so the limit follows the machine's speed and load.
SLOW_FACTOR = 20
_reference_s: dict[str, float] = {}


def _time_load(reader: Reader, data: bytes):
    import time

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / reader.filename
        p.write_bytes(data)
        t0 = time.perf_counter()
        result = reader.load(p)
        return time.perf_counter() - t0, result


def reference_s(reader: Reader) -> float:
    if "python" not in _reference_s:
        import subprocess
        import sys
        import time

        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import numpy, scipy.io"], check=True)
        _reference_s["python"] = time.perf_counter() - t0
    if reader.name not in _reference_s:
        seconds, result = _time_load(reader, reader.valid())
        reader.check(result)  # the reference input is one the reader accepts
        _reference_s[reader.name] = max(seconds, _reference_s["python"])
    return _reference_s[reader.name]


def try_input(reader: Reader, data: bytes) -> str:
    """'loaded' or 'refused'; raises Crash on any other exception, an invalid result or a hang."""
    import time

    slow_s = SLOW_FACTOR * reference_s(reader)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / reader.filename
        p.write_bytes(data)
        t0 = time.perf_counter()
        try:
            result = reader.load(p)
        except WorkbenchError as exc:
            msg = str(exc)
            if p.name not in msg:
                raise Crash(f"{reader.name}: error does not name the file: {msg!r}") from None
            return "refused"
        except Exception as exc:
            raise Crash(f"{reader.name}: {type(exc).__name__}: {exc}") from exc
        finally:
            if time.perf_counter() - t0 > slow_s:
                raise Crash(
                    f"{reader.name}: took {time.perf_counter() - t0:.1f} s on a {len(data)}-byte input, over {SLOW_FACTOR} x this machine's "
                    f"reference {reference_s(reader):.2f} s (a hang)"
                )
        try:
            reader.check(result)
        except AssertionError as exc:
            raise Crash(f"{reader.name}: loaded invalid records: {exc}") from None
        return "loaded"
