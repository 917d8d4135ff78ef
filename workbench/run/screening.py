"""Hypotheses no camera could have seen, dropped and counted before the back ends (summary.json
`hypotheses_dropped`)."""

from __future__ import annotations

import numpy as np

from workbench.core.records import IN_FRONT_M, PoseHypotheses

FAR_DIAMETERS = 1000.0  # a hypothesis this many object diameters away is not an estimate of a visible object


def screen_hypotheses(hyps: list[PoseHypotheses], K, models, dropped: dict[str, int]) -> list[PoseHypotheses]:
    """Drop hypotheses no camera could have seen: centre behind the camera, projecting more than
    an image width/height outside the image, or absurdly far; count them in `dropped` (summary.json)."""
    out = []
    for h in hyps:
        t = h.poses[:, :3, 3]
        z = t[:, 2]
        behind = ~(z > IN_FRONT_M)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * t[:, 0] / z + K.cx
            v = K.fy * t[:, 1] / z + K.cy
        outside = ~behind & ((u < -K.width) | (u > 2 * K.width) | (v < -K.height) | (v > 2 * K.height))
        diam = models[h.object].diameter if h.object in models else 1.0
        far = ~behind & ~outside & (np.linalg.norm(t, axis=1) > FAR_DIAMETERS * max(diam, 1e-3))
        keep = ~(behind | outside | far)
        dropped["behind_camera"] += int(behind.sum())
        dropped["outside_image"] += int(outside.sum())
        dropped["too_far"] += int(far.sum())
        if keep.all():
            out.append(h)
        elif keep.any():
            out.append(h.subset(keep))
    return out
