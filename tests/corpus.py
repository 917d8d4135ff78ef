"""The bad-input corpus, built on the fly (no binaries in git) from a small generated dataset.

Each case damages a copy of the dataset (or writes a bad side file) and says what a user must
get: "skip" (the run goes on, the frame is skipped and counted with a reason), "warn" (the run
goes on, the problem is reported and counted), "error" (the run stops before any work, exit 2,
one line naming the file). Used by tests/test_hardening.py and benchmarks/bad_inputs.py.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import scipy.io


@dataclass
class Case:
    name: str
    expect: str  # skip | warn | error
    fragment: str  # what the message must contain
    damage: Callable[[Path, Path], list[str]]  # (dataset copy, scratch dir) -> extra CLI args


V = "0000"


def _d(root: Path) -> Path:
    return root / "data" / V


def _tr(root: Path) -> list[str]:
    return ["--trajectory", str(root / "trajectories/ground_truth/0000.txt"), "--odometry", str(root / "trajectories/odometry/0000.txt")]


def _meta(root: Path, fid: int, edit: Callable[[dict], dict]) -> None:
    p = _d(root) / f"{fid:06d}-meta.mat"
    m = {k: v for k, v in scipy.io.loadmat(str(p)).items() if not k.startswith("__")}
    scipy.io.savemat(str(p), edit(m))


def _truncate(path: Path, n: int = 300) -> None:
    path.write_bytes(path.read_bytes()[:n])


def _hyp_file(scratch: Path, edit: Callable[[pl.DataFrame], pl.DataFrame]) -> list[str]:
    rows = [
        {"frame": f, "object": "mug", "hypothesis": j, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "tx": 0.0, "ty": 0.0, "tz": 4.0}
        for f in range(6)
        for j in range(3)
    ]
    p = scratch / "hyps.parquet"
    edit(pl.DataFrame(rows)).write_parquet(p)
    return ["--frontend", "file", "--hypotheses", str(p)]


def _with_row(df: pl.DataFrame, **vals) -> pl.DataFrame:
    return df.with_columns(*[pl.when(pl.int_range(pl.len()) == 0).then(pl.lit(v)).otherwise(pl.col(k)).alias(k) for k, v in vals.items()])


def _other_n_checkpoint(scratch: Path) -> list[str]:
    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet, save_checkpoint

    p = scratch / "n1.ckpt"
    save_checkpoint(p, MHPENet(MHPEConfig(1, ["mug", "can", "box", "bowl", "clamp"], [1.0] * 5)))
    return ["--weights", str(p), "-n", "5"]


def _set_line(f: Path, index: int, text: str) -> None:
    lines = f.read_text().splitlines()
    lines[index] = text
    f.write_text("\n".join(lines) + "\n")


def _bad_tum_line(root: Path, scratch: Path) -> list[str]:
    _set_line(root / "trajectories/odometry/0000.txt", 2, "0.2 1.0 2.0")
    return _tr(root)


def _short_tum(root: Path, scratch: Path) -> list[str]:
    f = root / "trajectories/odometry/0000.txt"
    f.write_text("\n".join(f.read_text().splitlines()[:3]) + "\n")
    return _tr(root)


def _nan_tum(root: Path, scratch: Path) -> list[str]:
    _set_line(root / "trajectories/ground_truth/0000.txt", 1, "0.1 nan 0 0 0 0 0 1")
    return _tr(root)


def _write(path: Path, text: str) -> None:
    path.write_text(text)


def _depth_8bit(root: Path, scratch: Path) -> list[str]:
    import cv2

    p = _d(root) / "000003-depth.png"
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), (d // 256).astype(np.uint8))  # the classic export mistake: 8-bit depth
    return _tr(root)


def _dup_stamp(root: Path, scratch: Path) -> list[str]:
    f = root / "trajectories/odometry/0000.txt"
    lines = f.read_text().splitlines()
    parts = lines[3].split()
    parts[0] = lines[2].split()[0]
    lines[3] = " ".join(parts)
    f.write_text("\n".join(lines) + "\n")
    return _tr(root)


def _nan_points(root: Path, scratch: Path) -> list[str]:
    f = root / "models/mug/points.xyz"
    lines = f.read_text().splitlines()
    lines[5] = "nan 0 0"
    f.write_text("\n".join(lines) + "\n")
    return _tr(root)


def _out_file(root: Path, scratch: Path) -> list[str]:
    (scratch / "afile").write_text("not a folder")
    return _tr(root) + ["--out", str(scratch / "afile")]


CASES = [
    Case("truncated color PNG", "skip", "000002-color.png is not a readable image", lambda r, s: (_truncate(_d(r) / "000002-color.png"), _tr(r))[1]),
    Case(
        "empty (0-byte) color PNG",
        "skip",
        "000003-color.png is not a readable image",
        lambda r, s: ((_d(r) / "000003-color.png").write_bytes(b""), _tr(r))[1],
    ),
    Case(
        "corrupt depth PNG",
        "skip",
        "000002-depth.png is not a readable image",
        lambda r, s: ((_d(r) / "000002-depth.png").write_bytes(np.random.default_rng(0).bytes(5000)), _tr(r))[1],
    ),
    Case(
        "depth of the wrong size",
        "skip",
        "expected a 640x480",
        lambda r, s: (__import__("cv2").imwrite(str(_d(r) / "000004-depth.png"), np.zeros((240, 320), np.uint16)), _tr(r))[1],
    ),
    Case("missing meta.mat", "skip", "000005-meta.mat is missing", lambda r, s: ((_d(r) / "000005-meta.mat").unlink(), _tr(r))[1]),
    Case(
        "meta.mat without poses",
        "skip",
        "has no 'poses'",
        lambda r, s: (_meta(r, 2, lambda m: {k: v for k, v in m.items() if k != "poses"}), _tr(r))[1],
    ),
    Case(
        "pose count does not match cls_indexes",
        "skip",
        "expected 3x4x",
        lambda r, s: (_meta(r, 3, lambda m: m | {"poses": m["poses"][:, :, :1]}), _tr(r))[1],
    ),
    Case(
        "meta.mat that is not a .mat file",
        "skip",
        "not a readable .mat file",
        lambda r, s: ((_d(r) / "000004-meta.mat").write_bytes(b"MATLAB junk"), _tr(r))[1],
    ),
    Case(
        "unknown class in -box.txt",
        "warn",
        "unknown class 'teapot'",
        lambda r, s: (_write(_d(r) / "000002-box.txt", (_d(r) / "000002-box.txt").read_text() + "teapot 1 2 30 40\n"), _tr(r))[1],
    ),
    Case(
        "box outside the image",
        "warn",
        "outside the 640x480 image",
        lambda r, s: (_write(_d(r) / "000003-box.txt", (_d(r) / "000003-box.txt").read_text() + "mug 700 500 800 600\n"), _tr(r))[1],
    ),
    Case("box of zero area", "warn", "empty or outside", lambda r, s: (_write(_d(r) / "000003-box.txt", "mug 100 100 100 150\n"), _tr(r))[1]),
    Case("box line that is not numbers", "warn", "box is not 4 numbers", lambda r, s: (_write(_d(r) / "000004-box.txt", "mug a b c d\n"), _tr(r))[1]),
    Case("empty frame (no boxes)", "ok", "", lambda r, s: (_write(_d(r) / "000002-box.txt", ""), _tr(r))[1]),
    Case("dataset path that is not a dataset", "error", "not a dataset", lambda r, s: (shutil.rmtree(r / "data"), [])[1]),
    Case("dataset path that does not exist", "error", "no such dataset", lambda r, s: (shutil.rmtree(r), [])[1]),
    Case("missing video", "error", "video 0007 not found", lambda r, s: ["--video", "0007"]),
    Case(
        "missing model (no points, no mesh)",
        "error",
        "neither points.xyz nor a mesh",
        lambda r, s: ((r / "models/mug/points.xyz").unlink(), (r / "models/mug/textured_simple.obj").unlink(missing_ok=True), [])[2],
    ),
    Case("TUM file with a malformed line", "error", "0000.txt:3: expected 8 numbers", _bad_tum_line),
    Case("TUM odometry with missing frames", "error", "has 3 poses but the sequence has 6 frames", _short_tum),
    Case("TUM file with NaN", "error", "0000.txt:2: NaN", _nan_tum),
    Case("hypotheses with a NaN quaternion", "warn", "dropped_nan", lambda r, s: _tr(r) + _hyp_file(s, lambda d: _with_row(d, qw=float("nan")))),
    Case("hypotheses with a zero-norm quaternion", "warn", "dropped_zero_norm", lambda r, s: _tr(r) + _hyp_file(s, lambda d: _with_row(d, qw=0.0))),
    Case("hypotheses with a non-unit quaternion", "warn", "normalised", lambda r, s: _tr(r) + _hyp_file(s, lambda d: _with_row(d, qw=3.0))),
    Case(
        "hypotheses with wrong column types",
        "error",
        "'tz' must be numeric",
        lambda r, s: _tr(r) + _hyp_file(s, lambda d: d.with_columns(pl.col("tz").cast(pl.String))),
    ),
    Case(
        "hypotheses file that does not exist",
        "error",
        "hypotheses file does not exist",
        lambda r, s: _tr(r) + ["--frontend", "file", "--hypotheses", str(s / "none.parquet")],
    ),
    Case("checkpoint of another N", "error", "expected N = 5", lambda r, s: _tr(r) + _other_n_checkpoint(s)),
    # round two: silent corruption, output faults, resource bounds
    Case("8-bit depth PNG", "skip", "expected a 16-bit depth PNG", _depth_8bit),
    Case(
        "depth scale off (factor_depth 10 for mm data)",
        "warn",
        "check the depth scale",
        lambda r, s: (_meta(r, 2, lambda m: m | {"factor_depth": np.array([[10.0]])}), _tr(r))[1],
    ),
    Case(
        "colour image of the wrong size",
        "skip",
        "expected 640x480",
        lambda r, s: (__import__("cv2").imwrite(str(_d(r) / "000005-color.png"), np.zeros((100, 120, 3), np.uint8)), _tr(r))[1],
    ),
    Case(
        "degenerate intrinsics (fx = 0)",
        "skip",
        "positive focal lengths",
        lambda r, s: (_meta(r, 4, lambda m: m | {"intrinsic_matrix": np.diag([0.0, 500.0, 1.0])}), _tr(r))[1],
    ),
    Case(
        "rotation that is not a rotation in meta.mat",
        "skip",
        "not a rotation matrix",
        lambda r, s: (_meta(r, 3, lambda m: m | {"poses": m["poses"] * 2.0}), _tr(r))[1],
    ),
    Case("model points with NaN", "error", "points.xyz: model points must be", _nan_points),
    Case("odometry with a duplicated timestamp", "error", "timestamps must increase", _dup_stamp),
    Case(
        "hypothesis weight of 0",
        "error",
        "weights must be > 0",
        lambda r, s: _tr(r) + _hyp_file(s, lambda d: d.with_columns(pl.lit(1.0).alias("weight")).pipe(lambda x: _with_row(x, weight=0.0))),
    ),
    Case("hypotheses with a duplicated key", "error", "rows share a key", lambda r, s: _tr(r) + _hyp_file(s, lambda d: pl.concat([d, d[:1]]))),
    Case("hypotheses behind the camera", "warn", "behind_camera", lambda r, s: _tr(r) + _hyp_file(s, lambda d: _with_row(d, tz=-4.0))),
    Case("hypotheses far outside the image", "warn", "outside_image", lambda r, s: _tr(r) + _hyp_file(s, lambda d: _with_row(d, tx=500.0))),
    Case("--out is a file", "error", "is a file, not a folder", _out_file),
    Case("--out not writable", "error", "cannot write to", lambda r, s: _tr(r) + ["--out", "/proc/workbench-out"]),
    Case("-n 0", "error", "-n 0: the number of hypotheses", lambda r, s: _tr(r) + ["-n", "0"]),
    Case("-n 1000", "error", "-n 1000: the number of hypotheses", lambda r, s: _tr(r) + ["-n", "1000"]),
    Case("--frames far beyond the video", "ok", "", lambda r, s: ["--frames", "100000", "--odometry", str(r / "trajectories/odometry/0000.txt")]),
]


def make_base(path: Path) -> Path:
    from workbench.datasets.synthetic import SyntheticConfig
    from workbench.generate import generate

    generate(SyntheticConfig(frames=6, seed=5), path, progress=False)
    return path


def run_case(case: Case, base: Path, work: Path) -> dict:
    """Run one case through the command line in-process; classify what happened."""
    from workbench.process import main

    root = work / "data"
    scratch = work / "scratch"
    shutil.copytree(base, root)
    scratch.mkdir()
    extra = case.damage(root, scratch)
    out_args = [] if "--out" in extra else ["--out", str(work / "out")]
    args = [str(root), "--video", V, *extra, *out_args, "--name", "r", "--backend", "max-mixture", "--no-record", "--no-plots"]
    if "--video" in extra:
        args.remove("--video"), args.remove(V)
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main(args)
    except SystemExit as exc:  # argparse
        code = exc.code
    except Exception as exc:  # a crash: exactly what the corpus must never see
        return {"case": case.name, "outcome": "crash", "detail": f"{type(exc).__name__}: {exc}"}
    summary_file = work / "out" / "r" / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else None
    stderr = err.getvalue().strip()
    if code == 2:
        outcome = "error"
        detail = stderr
        ok = len(stderr.splitlines()) == 1 and case.fragment in stderr and "Traceback" not in stderr
    elif code == 0 and summary is not None:
        reasons = " ".join(summary["skipped_frames"]["reasons"])
        counts = {k: v for k, v in (summary.get("hypotheses_file") or {}).items() if v and k != "rows"}
        counts |= {k: v for k, v in (summary.get("hypotheses_dropped") or {}).items() if v}
        warns = " ".join(summary.get("warnings", [])) + " " + json.dumps(counts)
        if summary["skipped_frames"]["count"]:
            outcome, detail = "skip", reasons
        elif case.fragment and case.fragment in warns:
            outcome, detail = "warn", warns
        else:
            outcome, detail = "ok", ""
        text = reasons if outcome == "skip" else warns
        ok = outcome == case.expect and (case.fragment in text)
    else:
        return {"case": case.name, "outcome": "crash", "detail": f"exit {code}: {stderr[-300:]}"}
    return {"case": case.name, "outcome": outcome, "expected": case.expect, "handled": bool(ok and outcome == case.expect), "detail": detail[:300]}
