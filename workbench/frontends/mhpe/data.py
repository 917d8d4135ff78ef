"""Training and evaluation samples for MHPE: images with boxes, classes and ground-truth poses.

Built-in scene: fresh random scenes (object placements from new seeds), random viewpoints,
lighting and backgrounds, so the network does not overfit one trajectory. YCB-Video: the
annotated frames of a root.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.geometry import look_at
from workbench.objects import BUILTIN_NAMES
from workbench.records import CameraIntrinsics, Frame, ObjectModel


@dataclass
class Sample:
    image: np.ndarray  # (H, W, 3) uint8
    boxes: np.ndarray  # (R, 4)
    classes: np.ndarray  # (R,) index into the class list
    R: np.ndarray  # (R, 3, 3) ground-truth rotations (camera frame)
    t: np.ndarray  # (R, 3)
    K: np.ndarray  # (4,) fx fy cx cy
    names: list[str]


def sample_from_frame(frame: Frame, K: CameraIntrinsics, classes: list[str]) -> Sample | None:
    dets = [d for d in frame.detections if d.object in classes and d.object in frame.gt_object_poses]
    if frame.rgb is None or not dets:
        return None
    T = np.stack([frame.gt_object_poses[d.object] for d in dets])
    return Sample(
        frame.rgb, np.array([d.box for d in dets], dtype=np.float32), np.array([classes.index(d.object) for d in dets]),
        T[:, :3, :3], T[:, :3, 3], np.array([K.fx, K.fy, K.cx, K.cy], dtype=np.float32), [d.object for d in dets],
    )  # fmt: skip


class RandomScenes:
    """Endless, seeded stream of random views of random built-in scenes."""

    def __init__(self, seed: int, views_per_scene: int = 16, models_dir: Path | None = None):
        self.seed = seed
        self.views_per_scene = views_per_scene
        self.models_dir = models_dir
        base = SyntheticDataset(SyntheticConfig(frames=2, seed=seed, models_dir=models_dir, render=False))
        self.models: dict[str, ObjectModel] = base.models
        self.classes = list(base.models) if models_dir else list(BUILTIN_NAMES)
        self.intrinsics = base.intrinsics

    def samples(self, count: int, offset: int = 0) -> Iterator[Sample]:
        """`count` samples; the same (seed, offset) gives the same samples."""
        made = 0
        scene = offset // self.views_per_scene
        while made < count:
            rng = np.random.default_rng([self.seed, scene])
            ds = SyntheticDataset(SyntheticConfig(frames=2, seed=int(rng.integers(1 << 30)), models_dir=self.models_dir))
            for _ in range(self.views_per_scene):
                r, az, h = rng.uniform(3.5, 9.0), rng.uniform(0, 2 * np.pi), rng.uniform(0.4, 3.5)
                eye = np.array([r * np.cos(az), r * np.sin(az), h])
                T_wc = look_at(eye, rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 1.0]))
                light = {
                    "background": tuple(int(c) for c in rng.integers(0, 256, 3)),
                    "light_dir_c": rng.normal(size=3) + np.array([0, 0, 1.5]),
                    "ambient": float(rng.uniform(0.15, 0.6)),
                }
                s = sample_from_frame(ds.view(made, T_wc, lighting=light), ds.intrinsics, self.classes)
                if s is not None:
                    yield s
                    made += 1
                    if made >= count:
                        break
            ds.renderer().release()
            scene += 1


def ycbv_samples(root: Path, classes: list[str] | None = None) -> tuple[list[Sample], list[str], dict[str, ObjectModel]]:
    from workbench.datasets.ycbv import YcbvDataset

    root = Path(root)
    videos = sorted(p.name for p in (root / "data").iterdir() if p.is_dir())
    out, models = [], {}
    names = classes
    for v in videos:
        ds = YcbvDataset(root, v)
        models.update(ds.models)
        names = names or list(ds.classes)
        for f in ds:
            if isinstance(f, Frame):
                s = sample_from_frame(f, ds.intrinsics, names)
                if s is not None:
                    out.append(s)
    return out, names, models
