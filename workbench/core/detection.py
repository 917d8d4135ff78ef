"""Detection AP as the BOP toolkit scores it (`eval_bop22_coco.py`): pycocotools' COCOeval on
boxes, AP over IoU 0.50:0.95, AP50, AP75 (0-100), the mean over the classes with ground truth."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

from workbench.core.options import option

DETECTOR_BOXES = "detector"  # --boxes detector
DEFAULT_THRESHOLD = 0.3  # for a detector file without a fitted threshold


@dataclass
class DetectorParams:
    boxes: str | None = option(
        None,
        "--boxes",
        metavar="CSV|detector",
        help="'detector': each frame's boxes from the detector (any format; the default where a dataset has no boxes and "
        "a detector knows its objects)",
    )
    detector: Path | None = option(
        None,
        "--detector",
        type=Path,
        metavar="FILE",
        help="the detector (python -m workbench.train MODELS --detector; default: the shipped YCB-Video one)",
    )
    detector_threshold: float | None = option(
        None,
        "--detector-threshold",
        low=0.0,
        high=1.0,
        help="a class's best detection is kept where its score is at least this (default: the detector file's own: fitted on held-out "
        f"renders, the shipped one's on annotated real frames; else {DEFAULT_THRESHOLD})",
    )


def box_rows(det, ann) -> tuple[list[tuple], list[tuple]]:
    """A run's boxes as `coco_ap` takes them, from its detections.parquet (`det`, every detection)
    and annotations.parquet (`ann`, the dataset's own boxes; rows without one dropped), both polars
    frames: gts (frame, object, box) and dets (frame, object, box, score)."""
    from workbench.core.layout import BOX_COLUMNS, DETECTION_BOX_COLUMNS

    gts = [(f, o, tuple(b)) for f, o, *b in ann.select("frame", "object", *BOX_COLUMNS).drop_nulls().iter_rows()]
    dets = [(f, o, tuple(b[:4]), b[4]) for f, o, *b in det.select("frame", "object", *DETECTION_BOX_COLUMNS, "score").iter_rows()]
    return gts, dets


def coco_ap(gts: list[tuple], dets: list[tuple]) -> dict:
    """gts: (image, class, (x1, y1, x2, y2)); dets: (image, class, box, score); images and classes
    any hashable. Returns ap, ap50, ap75 and per_class AP (classes with ground truth only); NaN
    where there is no ground truth at all."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if not gts:
        return {"ap": float("nan"), "ap50": float("nan"), "ap75": float("nan"), "per_class": {}, "ground_truth": 0, "detections": len(dets)}
    images = {im: k + 1 for k, im in enumerate(sorted({g[0] for g in gts} | {d[0] for d in dets}, key=str))}
    cats = {c: k + 1 for k, c in enumerate(sorted({g[1] for g in gts} | {d[1] for d in dets}, key=str))}

    def xywh(b) -> list[float]:
        x1, y1, x2, y2 = map(float, b)
        return [x1, y1, max(0.0, x2 - x1), max(0.0, y2 - y1)]

    anns = [
        {"id": k + 1, "image_id": images[im], "category_id": cats[c], "bbox": xywh(b), "area": xywh(b)[2] * xywh(b)[3], "iscrowd": 0}
        for k, (im, c, b) in enumerate(gts)
    ]
    gt = COCO()
    gt.dataset = {"images": [{"id": v} for v in images.values()], "annotations": anns, "categories": [{"id": v} for v in cats.values()]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        res = [{"image_id": images[im], "category_id": cats[c], "bbox": xywh(b), "score": float(s)} for im, c, b, s in dets]
        dt = gt.loadRes(res) if res else COCO()
        if not res:
            dt.dataset = {"images": gt.dataset["images"], "annotations": [], "categories": gt.dataset["categories"]}
            dt.createIndex()
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"][:, :, :, 0, -1]  # IoU x recall x class, all areas, 100 detections
    per = {}
    for c, k in cats.items():
        p = prec[:, :, k - 1]
        if (p > -1).any():
            per[c] = float(100 * p[p > -1].mean())
    stats = [float(100 * max(0.0, s)) for s in ev.stats[:3]]
    return {"ap": stats[0], "ap50": stats[1], "ap75": stats[2], "per_class": per, "ground_truth": len(gts), "detections": len(dets)}


def best_per_class(dets: list[tuple[str, tuple, float]], threshold: float) -> list[tuple[str, tuple, float]]:
    """One box per class: the highest-scoring of each class at or above `threshold`."""
    best: dict[str, tuple[str, tuple, float]] = {}
    for c, b, s in dets:
        if s >= threshold and (c not in best or s > best[c][2]):
            best[c] = (c, b, s)
    return sorted(best.values(), key=lambda d: -d[2])
