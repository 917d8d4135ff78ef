"""One training sample: a rendered image, its boxes and their true poses (what `data` caches and
`scenes` renders)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Sample:
    image: np.ndarray  # (H, W, 3) uint8
    boxes: np.ndarray  # (R, 4)
    classes: np.ndarray  # (R,) index into the class list
    R: np.ndarray  # (R, 3, 3) ground-truth rotations (camera frame)
    t: np.ndarray  # (R, 3)
    K: np.ndarray  # (4,) fx fy cx cy
    names: list[str]
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no reading
