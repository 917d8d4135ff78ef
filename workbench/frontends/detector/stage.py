"""Boxes from the image in a run: `--boxes detector` (any format), or by default where a dataset
brings no boxes of its own (a TUM sequence without `--boxes`, a bag without a detections topic)
and a detector knows its models. The detector replaces the frame's boxes before the front end;
every detection, kept or not, goes to detections.parquet and the kept ones to the recording."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from workbench.core.detection import DEFAULT_THRESHOLD, DETECTOR_BOXES, DetectorParams, best_per_class
from workbench.core.records import Detection, Frame

SHIPPED_DETECTOR = Path(__file__).resolve().parent / "weights" / "detector-ycbv.pt"


class DetectorStage:
    """A detector file run on each frame: one box per class (its best above the threshold)."""

    def __init__(self, path: Path, threshold: float | None = None, classes: set[str] | None = None):
        import torch

        from workbench.frontends.detector.model import load_detector

        self.torch = torch
        self.path = Path(path)
        self.model, self.config, state = load_detector(self.path)
        fitted = state.get("threshold")
        self.threshold = float(threshold if threshold is not None else fitted if isinstance(fitted, float) else DEFAULT_THRESHOLD)
        self.known = set(self.config.classes) if classes is None else set(self.config.classes) & set(classes)
        self.rows: list[dict] = []
        self.sink: Callable[[dict], None] = self.rows.append  # where each detection's row goes (a run: its detections table)
        self.frames = 0
        self.kept = 0

    def detect(self, rgb: np.ndarray) -> list[tuple[str, tuple[float, float, float, float], float]]:
        """Every detection of an image (H, W, 3) uint8: (class, (x1, y1, x2, y2) in pixels, score)."""
        from workbench.frontends.detector.model import downscaled, image_tensor

        small, s = downscaled(rgb)
        with self.torch.inference_mode():
            out = self.model([image_tensor(small)])[0]
        names = self.config.classes
        return [
            (names[int(c) - 1], tuple(float(v) / s for v in b), float(p))
            for b, c, p in zip(out["boxes"].numpy(), out["labels"].numpy(), out["scores"].numpy())
        ]

    def __call__(self, frame: Frame) -> list[Detection]:
        if frame.rgb is None:
            return []
        self.frames += 1
        found = [d for d in self.detect(frame.rgb) if d[0] in self.known]
        kept = best_per_class(found, self.threshold)
        chosen = {(c, b) for c, b, _ in kept}
        for c, b, s in found:
            self.sink(
                {
                    "frame": frame.index,
                    "image_id": frame.image_id,
                    "object": c,
                    **dict(zip(("x1", "y1", "x2", "y2"), b)),
                    "score": s,
                    "kept": (c, b) in chosen,
                }
            )
        self.kept += len(kept)
        return [Detection(c, b, None, s) for c, b, s in kept]

    def describe(self) -> dict:
        return {"file": str(self.path), "threshold": self.threshold, "classes": sorted(self.known), "frames": self.frames, "boxes_kept": self.kept}


def detector_for(params: DetectorParams, models: dict, has_boxes: bool) -> tuple[DetectorStage | None, str | None]:
    """The run's detector and why it runs ("asked", or the default's reason), or (None, None)."""
    from workbench.datasets.base import DatasetError
    from workbench.frontends.detector.model import DetectorFileError

    asked = params.boxes == DETECTOR_BOXES or params.detector is not None
    if not asked and (has_boxes or not models):
        return None, None
    path = params.detector or SHIPPED_DETECTOR
    if not asked and not path.is_file():
        return None, None
    try:
        stage = DetectorStage(path, params.detector_threshold, set(models) or None)  # the file read once, here
    except DetectorFileError as exc:
        raise DatasetError(str(exc)) from None
    if not stage.known:  # the default runs only where the detector knows the dataset's objects; asked for, that is an error
        if not asked:
            return None, None
        raise DatasetError(f"--detector {path}: it knows none of the dataset's objects ({', '.join(sorted(models)[:5])})")
    return stage, "asked" if asked else "the dataset has no boxes of its own"
