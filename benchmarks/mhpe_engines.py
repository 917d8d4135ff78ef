"""The MHPE front end's modes side by side on the same frames: speed and agreement with fp32.

    .venv/bin/python benchmarks/mhpe_engines.py [--repeats 15] [--frames 20] [--threads N]

Modes (workbench/frontends/mhpe/engine.py): eager fp32, eager bf16 (where the CPU has it) and
ONNX Runtime. On the built-in scene's frame with the most objects, and on a real YCB-Video frame
(0050/000001) when the shipped YCB-Video model and ../shared's data are there: the whole front end
per frame (crops, network, decoding), median of interleaved repeats, frames per second, and each
mode's largest differences from fp32 over `--frames` frames of the built-in scene. "Without bf16"
is the fp32 rows: eager vs ONNX Runtime. Ends with what "auto" picks on the first frame.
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


def compare(weights: Path, intrinsics, frames: list, repeats: int, label: str) -> None:
    from workbench.frontends.mhpe.engine import agrees, cpu_has_bf16, hypothesis_difference
    from workbench.frontends.mhpe.frontend import MHPEFrontend

    modes = ["eager-fp32"] + (["eager-bf16"] if cpu_has_bf16() else []) + ["onnxruntime"]
    fes = {m: MHPEFrontend(weights, intrinsics, engine=m) for m in modes}
    frame = max(frames, key=lambda f: len(f.detections))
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
        if fes[m].engine != m:
            print(f"{m:<13} fell back: {fes[m].fallback}")
            continue
        d = worst.get(m)
        diffs = "" if d is None else f"{d['rotation_deg']:>14.2e} {d['translation_m'] * 1000:>11.3f} {d['translation_rel']:>13.1e} {d['weight']:>11.1e}  {'yes' if agrees(d) else 'NO'}"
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
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    import onnxruntime

    cpu = cpu_description()
    print(f"CPU: {cpu['name']}, {cpu['cores']} cores, flags: {' '.join(cpu['flags']) or 'none of avx2/avx512/amx'}")
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), onnxruntime {onnxruntime.__version__}; engine cache {cache_dir()}")
    print(f"tolerance: {MAX_ROTATION_DEG} deg rotation, {MAX_TRANSLATION_REL:.1%} of the distance in translation, every hypothesis")

    ds = SyntheticDataset(SyntheticConfig(frames=300))
    step = max(1, 300 // args.frames)
    compare(SHIPPED_WEIGHTS, ds.intrinsics, [ds.frame(k) for k in range(0, 300, step)][: args.frames], args.repeats, "built-in scene, shipped model")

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
