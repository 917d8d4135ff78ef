"""The MHPE front end's modes side by side on the same frames: speed and agreement with fp32.

    .venv/bin/python benchmarks/mhpe_engines.py [--repeats 15] [--frames 20] [--threads N] [--int8]

Modes (workbench/frontends/mhpe/engine.py): eager fp32, eager bf16 (where the CPU has it), ONNX
Runtime, OpenVINO f32 and OpenVINO bf16 (where the CPU has it). On the built-in scene's frame with the most objects, and on a real YCB-Video frame
(0050/000001) when the shipped YCB-Video model and ../shared's data are there: the whole front end
per frame (crops, network, decoding), median of interleaved repeats, frames per second, and each
mode's largest differences from fp32 over `--frames` frames of the built-in scene. "Without bf16"
is the fp32 rows: eager vs ONNX Runtime. Ends with what "auto" picks on the first frame.

--int8 (needs `pip install nncf==3.4.0`, not a dependency of the workbench): also the exported
file quantised to int8 by NNCF (the convolutions only, the MLPs kept in float: quantising them too
cost 5 deg), calibrated on built-in frames other than those compared (built-in scene only), in
the front end's OpenVINO slot, so the row times the same whole frame.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import SHARED  # noqa: E402


def timed(frontends: dict, frame, repeats: int) -> dict[str, float]:
    for fe in frontends.values():  # warm-up (and the first call exports or loads an engine)
        fe(frame)
        fe(frame)
    times = {m: [] for m in frontends}
    for _ in range(repeats):  # in turn: every mode sees the same machine load
        for m, fe in frontends.items():
            t0 = time.perf_counter()
            fe(frame)
            times[m].append(time.perf_counter() - t0)
    return {m: float(np.median(v)) for m, v in times.items()}


def int8_network(path: Path, threads: int, calibration: list):
    """The exported file quantised by NNCF, compiled by OpenVINO (this benchmark only)."""
    import logging

    import nncf
    import openvino as ov

    from workbench.frontends.mhpe.engine import OpenVinoNetwork

    nncf.set_log_level(logging.ERROR)  # its per-node notes
    model = nncf.quantize(
        ov.Core().read_model(str(path)),
        nncf.Dataset(calibration),
        subset_size=len(calibration),
        preset=nncf.QuantizationPreset.MIXED,
        ignored_scope=nncf.IgnoredScope(types=["MatMul"]),
    )
    return OpenVinoNetwork(model, threads)


def network_inputs(fe, frames: list) -> list[dict]:
    """The (x, geo) the front end's engine gets on each frame: NNCF's calibration data."""
    import torch

    m, out = fe.model, []
    with torch.inference_mode():
        for f in frames:
            img, boxes, bidx, cls, K, depth = fe._tensors(f, f.detections)
            x, _ = m.crop_input(*m.crop(img, boxes, bidx, depth if m.config.depth else None), cls)
            out.append({"x": x.numpy(), "geo": m.geometry(boxes, torch.tensor(img.shape[-1:-3:-1], dtype=boxes.dtype), cls, K).numpy()})
    return out


def int8_frontend(weights: Path, intrinsics, frame, calibration: list):
    import torch

    from workbench.frontends.mhpe.frontend import MHPEFrontend

    fe = MHPEFrontend(weights, intrinsics, engine="openvino")
    fe(frame)  # exports (or finds) the ONNX file
    fe._graph["openvino"] = int8_network(Path(fe._onnx["file"]), torch.get_num_threads(), network_inputs(fe, calibration))
    return fe


def compare(weights: Path, intrinsics, frames: list, repeats: int, label: str, calibration: list | None = None) -> None:
    from workbench.frontends.mhpe.engine import agrees, cpu_has_bf16, hypothesis_difference
    from workbench.frontends.mhpe.frontend import MHPEFrontend

    bf16 = cpu_has_bf16()
    modes = ["eager-fp32"] + (["eager-bf16"] if bf16 else []) + ["onnxruntime", "openvino"] + (["openvino-bf16"] if bf16 else [])
    fes = {m: MHPEFrontend(weights, intrinsics, engine=m) for m in modes}
    frame = max(frames, key=lambda f: len(f.detections))
    if calibration is not None:
        fes["openvino-int8"] = int8_frontend(weights, intrinsics, frame, calibration)
        modes.append("openvino-int8")
    t = timed(fes, frame, repeats)
    worst = {m: {} for m in modes[1:]}
    for f in frames:
        ref = fes["eager-fp32"](f)
        for m in modes[1:]:
            for k, v in hypothesis_difference(ref, fes[m](f)).items():
                worst[m][k] = max(worst[m].get(k, 0.0), v)
    print(f"\n{label}: timed on {frame.source} ({len(frame.detections)} objects); differences over {len(frames)} frames")
    print(f"{'mode':<13} {'ms/frame':>9} {'fps':>7} {'max rot (deg)':>14} {'max t (mm)':>11} {'max t / dist':>13} {'max weight':>11}  same as fp32")
    for m in modes:
        if fes[m].engine != m and m != "openvino-int8":
            print(f"{m:<13} fell back: {fes[m].fallback}")
            continue
        d = worst.get(m)
        diffs = (
            ""
            if d is None
            else f"{d['rotation_deg']:>14.2e} {d['translation_m'] * 1000:>11.3f} {d['translation_rel']:>13.1e} {d['weight']:>11.1e}  {'yes' if agrees(d) else 'NO'}"
        )
        print(f"{m:<13} {t[m] * 1000:>9.1f} {1 / t[m]:>7.1f} {diffs if d else ' ' * 14 + '   (reference)'}")
    auto = MHPEFrontend(weights, intrinsics)
    auto(frames[0])
    e = auto.describe()["engine"]
    print(f"auto picks {e['mode']} on {e['chosen_on']} ({', '.join(f'{k} {v:.1f}' for k, v in e['ms_per_frame'].items())} ms)")


def main() -> None:
    import torch

    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.mhpe.engine import MAX_ROTATION_DEG, MAX_TRANSLATION_REL, cache_dir, cpu_description
    from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS, SHIPPED_YCBV_WEIGHTS

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--frames", type=int, default=20, help="built-in frames the differences are taken over")
    ap.add_argument("--threads", type=int, default=None, help="torch's (and so ONNX Runtime's) thread count")
    ap.add_argument("--int8", action="store_true", help="also NNCF's int8 in OpenVINO (pip install nncf==3.4.0)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.int8:
        try:
            import nncf  # noqa: F401
        except ImportError:
            print("--int8: nncf is not installed (pip install nncf==3.4.0); without it")
            args.int8 = False
    import onnxruntime

    cpu = cpu_description()
    print(f"CPU: {cpu['name']}, {cpu['cores']} cores, flags: {' '.join(cpu['flags']) or 'none of avx2/avx512/amx'}")
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), onnxruntime {onnxruntime.__version__}; engine cache {cache_dir()}")
    print(f"tolerance: {MAX_ROTATION_DEG} deg rotation, {MAX_TRANSLATION_REL:.1%} of the distance in translation, every hypothesis")

    ds = SyntheticDataset(SyntheticConfig(frames=300))
    step = max(1, 300 // args.frames)
    calibration = [ds.frame(k) for k in range(step // 2, 300, step)][:40] if args.int8 else None  # not the compared frames
    compare(
        SHIPPED_WEIGHTS,
        ds.intrinsics,
        [ds.frame(k) for k in range(0, 300, step)][: args.frames],
        args.repeats,
        "built-in scene, shipped model",
        calibration,
    )

    video = SHARED / "data" / "0050"
    if not SHIPPED_YCBV_WEIGHTS.is_file() or not (video / "000001-color.png").is_file():
        print(f"\nYCB-Video: skipped ({SHIPPED_YCBV_WEIGHTS.name if not SHIPPED_YCBV_WEIGHTS.is_file() else video} not here)")
        return
    from workbench.datasets.ycbv import YcbvDataset

    yd = YcbvDataset(SHARED, "0050", frames=5)
    frames = [f for f in yd if hasattr(f, "detections") and f.detections]
    compare(SHIPPED_YCBV_WEIGHTS, yd.intrinsics, frames, args.repeats, "YCB-Video 0050, shipped YCB-Video model")


if __name__ == "__main__":
    main()
