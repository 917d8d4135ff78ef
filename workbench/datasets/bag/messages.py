"""Boxes (Detection2DArray) and hypotheses (Detection3DArray) out of their messages."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from workbench.core.records import Detection, PoseHypotheses

log = logging.getLogger("workbench.bag")


# --- boxes and hypotheses -------------------------------------------------------------------------


def _class_and_score(result: Any) -> tuple[str, float]:
    """vision_msgs 4.x: result.hypothesis.{class_id, score}; earlier layouts: result.{id, score}."""
    h = getattr(result, "hypothesis", None)
    if h is not None:
        return str(h.class_id), float(h.score)
    return str(result.id), float(result.score)


def _box_of(bbox: Any) -> tuple[float, float, float, float]:
    c = bbox.center
    p = getattr(c, "position", c)  # 4.x: center.position.x; earlier: center.x
    cx, cy, sx, sy = float(p.x), float(p.y), float(bbox.size_x), float(bbox.size_y)
    return cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2


def boxes_of(msg: Any, classes: set[str], size: tuple[int, int], counts: dict[str, int]) -> list[Detection]:
    """A Detection2DArray's boxes of known classes, clipped to the image; one per class (the first:
    the workbench tracks one instance per object); the rest counted in `counts`."""
    out: dict[str, Detection] = {}
    w, h = size
    for det in msg.detections:
        counts["boxes"] += 1
        try:
            results = [_class_and_score(r) for r in det.results]
            x1, y1, x2, y2 = _box_of(det.bbox)
        except Exception:
            counts["dropped_unreadable"] += 1
            continue
        if not results:
            counts["dropped_no_class"] += 1
            continue
        name, score = max(results, key=lambda r: r[1] if np.isfinite(r[1]) else -np.inf)
        x1, x2 = np.clip([x1, x2], 0, w) if np.all(np.isfinite([x1, x2])) else (0.0, 0.0)
        y1, y2 = np.clip([y1, y2], 0, h) if np.all(np.isfinite([y1, y2])) else (0.0, 0.0)
        if name not in classes:
            counts["dropped_unknown_class"] += 1
        elif not (x2 > x1 and y2 > y1):
            counts["dropped_empty_box"] += 1
        elif name in out:
            counts["dropped_second_instance"] += 1
        else:
            out[name] = Detection(name, (float(x1), float(y1), float(x2), float(y2)), score=score if np.isfinite(score) else None)
    return list(out.values())


HYPOTHESIS_COUNTS = ("rows", "dropped_nan", "dropped_zero_norm", "dropped_unknown_object", "dropped_second_instance", "normalised", "weights_floored")


def hypotheses_of(msg: Any, classes: set[str], counts: dict[str, int]) -> list[PoseHypotheses]:
    """A Detection3DArray's hypotheses: every result of one detection is one (pose T_co, score =
    weight, grouped by class_id); unusable results are dropped and counted in `counts`."""
    from workbench.core.geometry import quat_to_matrix
    from workbench.core.records import MIN_WEIGHT

    out: dict[str, tuple[list, list]] = {}
    seen: set[str] = set()
    for det in msg.detections:
        here: dict[str, tuple[list, list]] = {}
        for r in det.results:
            counts["rows"] += 1
            try:
                name, score = _class_and_score(r)
                p = r.pose.pose
                q = np.array([p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z], dtype=np.float64)
                t = np.array([p.position.x, p.position.y, p.position.z], dtype=np.float64)
            except Exception:
                counts["dropped_nan"] += 1
                continue
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and np.isfinite(score) and np.abs(t).max() < 1e6 and np.abs(q).max() < 1e6):
                counts["dropped_nan"] += 1
            elif np.linalg.norm(q) < 1e-8:
                counts["dropped_zero_norm"] += 1
            elif name not in classes:
                counts["dropped_unknown_object"] += 1
            elif name in seen:
                counts["dropped_second_instance"] += 1
            else:
                counts["normalised"] += int(abs(np.linalg.norm(q) - 1) > 1e-3)
                counts["weights_floored"] += int(score < MIN_WEIGHT)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = quat_to_matrix(q / np.linalg.norm(q)), t
                here.setdefault(name, ([], []))[0].append(T)
                here[name][1].append(max(score, MIN_WEIGHT))
        for name, v in here.items():
            out[name] = v
        seen |= set(here)
    return [PoseHypotheses(n, np.stack(poses), np.array(w)) for n, (poses, w) in out.items()]
