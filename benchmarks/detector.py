"""The detector (issue 42) on the 60 shared real frames and its speed.

    .venv/bin/python benchmarks/detector.py [--detector FILE] [--videos 0000 0002 0050] [--repeats 15] [--threshold T]

Runs each video twice through `process` (the shipped YCB-Video MHPE, max-mixture on ORB-SLAM3
odometry): with the dataset's annotated boxes and with `--boxes detector`; pools the runs as
`mhpe_real.py` does and prints the detections' AP / AP50 / AP75 (pycocotools) against the
annotated boxes, per class and overall, and the best-of-five and top-weight ADD / ADD-S AUC with
annotated and with detected boxes side by side (a missed object counts as a failure). Then the
detector alone on a 640x480 real frame: median milliseconds and frames per second on this
machine's threads. Runs go to benchmarks/out/detector/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from benchmarks.mhpe_real import DATA, pooled, run_video  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "detector"


def speed(path: Path, repeats: int) -> dict:
    import torch

    from workbench.datasets.ycbv import YcbvDataset
    from workbench.frontends.detector.stage import DetectorStage

    frame = next(iter(YcbvDataset(DATA, "0050", frames=1)))
    stage = DetectorStage(path)
    stage.detect(frame.rgb)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        stage.detect(frame.rgb)
        times.append(time.perf_counter() - t)
    ms = 1000 * float(np.median(times))
    return {"threads": torch.get_num_threads(), "median_ms": ms, "frames_per_s": 1000.0 / ms}


def main() -> int:
    from workbench.analysis.evaluate import evaluate
    from workbench.frontends.detector.stage import SHIPPED_DETECTOR

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", type=Path, default=SHIPPED_DETECTOR)
    ap.add_argument("--videos", nargs="+", default=["0000", "0002", "0050"])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--threshold", type=float, help="process --detector-threshold (default: the detector file's own)")
    a = ap.parse_args()
    print(machine())
    report: dict = {"machine": machine(), "detector": str(a.detector), "videos": a.videos}
    detected = ("--boxes", "detector", "--detector", str(a.detector))
    detected += ("--detector-threshold", str(a.threshold)) if a.threshold is not None else ()
    for key, extra in (("annotated", ()), ("detected", detected)):
        runs = [run_video(v, None, False, a.out / key, extra) for v in a.videos]
        r = evaluate(pooled(runs, a.out / f"pooled-{key}"), threshold=0.1)
        cal = r["calibration"]["top_weight_auc"]
        report[key] = {
            "best_of_5_add": r["add_auc"]["All"],
            "best_of_5_adds": r["adds_auc"]["All"],
            "top_weight_add": cal["add"]["All"],
            "top_weight_adds": cal["adds"]["All"],
            "objects": r["objects"],
        }
        if key == "detected":
            import polars as pl

            det = pl.concat([pl.read_parquet(f / "detections.parquet").with_columns(pl.col("frame") + 10_000 * k) for k, f in enumerate(runs)])
            det.write_parquet(a.out / "pooled-detected" / "detections.parquet")
            from workbench.analysis.evaluate import detection_scores
            from workbench.core.layout import RunFolder

            report["detection"] = detection_scores(
                RunFolder(a.out / "pooled-detected"), pl.read_parquet(a.out / "pooled-detected" / "annotations.parquet")
            )
        print(f"{key} boxes: best of 5 ADD {report[key]['best_of_5_add']:.1f} / ADD-S {report[key]['best_of_5_adds']:.1f}, "
              f"top weight ADD {report[key]['top_weight_add']:.1f} / ADD-S {report[key]['top_weight_adds']:.1f}")  # fmt: skip
    d = report["detection"]
    print(
        f"detection: AP {d['ap']:.1f}, AP50 {d['ap50']:.1f}, AP75 {d['ap75']:.1f}; annotated objects without hypotheses: {d['annotated_without_hypotheses']}"
    )
    for c, v in sorted(d["per_class"].items()):
        print(f"  {c:<24} AP {v:5.1f}")
    det, ann = report["detected"], report["annotated"]
    print(
        f"detected / annotated: best-of-5 ADD {det['best_of_5_add'] / ann['best_of_5_add']:.2f}, ADD-S {det['best_of_5_adds'] / ann['best_of_5_adds']:.2f}"
    )
    report["speed"] = speed(a.detector, a.repeats)
    print(
        f"detector on a 640x480 frame: {report['speed']['median_ms']:.1f} ms ({report['speed']['frames_per_s']:.1f} frames/s, {report['speed']['threads']} threads)"
    )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "report.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
