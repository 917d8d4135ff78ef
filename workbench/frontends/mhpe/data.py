"""Training and evaluation samples for MHPE: images with boxes, classes and ground-truth poses.

Built-in scene: fresh random scenes (object placements from new seeds), random viewpoints,
lighting and backgrounds, so the network does not overfit one trajectory. YCB-Video: the
annotated frames of a root.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from workbench.core.geometry import look_at
from workbench.core.objects import BUILTIN_NAMES
from workbench.core.records import CameraIntrinsics, Detection, Frame, ObjectModel
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.mhpe.sample import Sample


def frame_of_sample(s: Sample, index: int = 0) -> Frame:
    """A Frame that shows a front end what a Sample holds (image, depth, boxes), without its truth."""
    return Frame(index, rgb=s.image, depth=s.depth, detections=[Detection(n, tuple(map(float, b))) for n, b in zip(s.names, s.boxes)])


def sample_from_frame(frame: Frame, K: CameraIntrinsics, classes: list[str]) -> Sample | None:
    dets = [d for d in frame.detections if d.object in classes and d.object in frame.gt_object_poses]
    if frame.rgb is None or not dets:
        return None
    T = np.stack([frame.gt_object_poses[d.object] for d in dets])
    return Sample(
        frame.rgb,
        np.array([d.box for d in dets], dtype=np.float32),
        np.array([classes.index(d.object) for d in dets]),
        T[:, :3, :3],
        T[:, :3, 3],
        np.array([K.fx, K.fy, K.cx, K.cy], dtype=np.float32),
        [d.object for d in dets],
        frame.depth,
    )


def scene_seed(stream: int, scene: int) -> int:
    """The layout seed of scene `scene` of stream `stream`: 2^30 + stream * 2^20 + scene, so
    training and evaluation streams never share a scene with each other or with a run of
    `process synthetic --seed S` (S < 2^30)."""
    if not 0 <= scene < 1 << 20 or not 0 <= stream < 1 << 10:
        raise ValueError(f"scene {scene} of stream {stream}: streams are 0-1023 and scenes 0-{(1 << 20) - 1}")
    return (1 << 30) + (stream << 20) + scene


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
            ds = SyntheticDataset(SyntheticConfig(frames=2, seed=scene_seed(self.seed, scene), models_dir=self.models_dir))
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


# --- a seeded on-disk cache of object crops (what the crop models train on) -----------------
# Rendering costs ~20 ms a view here, a training step on 64 crops ~0.3 s: rendered once into
# shards and reused over epochs, the renderer stays off the optimiser's cores.

CROP_FIELDS = ("rgb", "depth_mm", "box", "cls", "R", "t", "K", "size")
VIEWS_PER_SHARD = 400  # a multiple of RandomScenes.views_per_scene: shards never share a scene


def jitter_boxes(boxes: np.ndarray, rng: np.random.Generator, amount: float, width: int, height: int) -> np.ndarray:
    """Detector-like box noise: centre shifted by N(0, amount) box sizes, sides scaled by exp(N(0, 1.5 amount))."""
    if amount <= 0:
        return boxes.copy()
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    wh = boxes[:, 2:] - boxes[:, :2]
    c = c + rng.normal(0, amount, c.shape) * wh
    wh = wh * np.exp(rng.normal(0, 1.5 * amount, wh.shape))
    out = np.concatenate([c - wh / 2, c + wh / 2], axis=1)
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, width)
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, height)
    bad = (out[:, 2] - out[:, 0] < 2) | (out[:, 3] - out[:, 1] < 2)
    out[bad] = boxes[bad]
    return out.astype(np.float32)


def crops_of_sample(s: Sample, crop_size: int, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB crops (R, S, S, 3) and uint16 depth crops in mm (R, S, S), cut exactly as
    the network cuts them at inference (object_crops)."""
    import torch

    from workbench.frontends.mhpe.model import object_crops

    img = torch.from_numpy(s.image).permute(2, 0, 1)[None].float().div(255.0)
    depth = torch.from_numpy(np.asarray(s.depth, dtype=np.float32))[None] if s.depth is not None else None
    with torch.inference_mode():
        rgb, d = object_crops(img, torch.from_numpy(boxes), torch.zeros(len(boxes), dtype=torch.long), crop_size, depth)
    rgb = (rgb.permute(0, 2, 3, 1).numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
    dmm = np.zeros(rgb.shape[:3], np.uint16) if d is None else (d.numpy() * 1000.0).round().clip(0, 65535).astype(np.uint16)
    return rgb, dmm


def crops_of_samples(samples, crop_size: int, jitter: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """All crops of `samples` as the arrays of a crop cache (boxes jittered by `jitter`)."""
    parts: dict[str, list] = {k: [] for k in CROP_FIELDS}
    for s in samples:
        h, w = s.image.shape[:2]
        boxes = jitter_boxes(s.boxes, rng, jitter, w, h)
        rgb, dmm = crops_of_sample(s, crop_size, boxes)
        for k, v in zip(
            CROP_FIELDS,
            (
                rgb,
                dmm,
                boxes,
                s.classes.astype(np.int16),
                s.R.astype(np.float32),
                s.t.astype(np.float32),
                np.tile(s.K, (len(boxes), 1)),
                np.tile([w, h], (len(boxes), 1)).astype(np.float32),
            ),
        ):
            parts[k].append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


_SCENES: dict[tuple[str, int], object] = {}  # this process's MeshScenes per (models, seed): models, textures and renderer loaded once


def _mesh_scenes(models: Path, seed: int):
    """The worker's scenes of a mesh set: loaded once a process (a textured set's maps take seconds to
    read, and each renderer holds them on its own: one per shard ran a worker out of memory)."""
    key = (str(models), seed)
    if key not in _SCENES:
        from workbench.datasets.user_objects import load_model_set
        from workbench.frontends.mhpe.scenes import MeshScenes

        for old in _SCENES.values():
            old.release()
        _SCENES.clear()
        classes, loaded = load_model_set(models)
        _SCENES[key] = MeshScenes(loaded, classes, seed)
    return _SCENES[key]


def _render_shard(args) -> str:
    folder, seed, shard, views, crop_size, jitter, models = args
    path = Path(folder) / f"shard-{shard:04d}.npz"
    if path.is_file():
        return str(path)
    if models is None:
        arrays = crops_of_samples(
            RandomScenes(seed).samples(views, offset=shard * VIEWS_PER_SHARD), crop_size, jitter, np.random.default_rng([seed, shard, 7])
        )
    else:  # random scenes of a set of meshes (workbench.frontends.mhpe.scenes), one renderer per worker
        src = _mesh_scenes(Path(models), seed)
        arrays = crops_of_samples(src.samples(views, offset=shard * VIEWS_PER_SHARD), crop_size, jitter, np.random.default_rng([seed, shard, 7]))
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)  # a killed build leaves no half shard: rerunning continues
    return str(path)


def build_crop_cache(
    folder: Path, seed: int, views: int, crop_size: int, jitter: float, workers: int = 1, progress: bool = True, models: Path | None = None
) -> dict[str, np.ndarray]:
    """Render `views` random views (seed `seed`) into crop shards under `folder` (kept: a later
    call with the same arguments only loads them) and return all crops as arrays. Views of the
    built-in scene, or of random scenes of the meshes at `models` (a YCB-Video or BOP root, a folder
    of PLY / OBJ files)."""
    import json

    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"seed": seed, "views": views, "crop_size": crop_size, "jitter": jitter, "views_per_shard": VIEWS_PER_SHARD}
    if models is not None:
        meta["models"] = str(Path(models).resolve())
    mpath = folder / "cache.json"
    if mpath.is_file() and json.loads(mpath.read_text()) != meta:
        raise ValueError(f"{folder}: holds a crop cache made with other settings ({mpath.read_text().strip()}); use another folder or delete it")
    mpath.write_text(json.dumps(meta))
    n_shards = -(-views // VIEWS_PER_SHARD)
    jobs = [(str(folder), seed, i, min(VIEWS_PER_SHARD, views - i * VIEWS_PER_SHARD), crop_size, jitter, meta.get("models")) for i in range(n_shards)]
    todo = [j for j in jobs if not (folder / f"shard-{j[2]:04d}.npz").is_file()]
    if todo:
        bar = tqdm(
            total=len(jobs),
            initial=len(jobs) - len(todo),
            desc=f"rendering crops ({folder.name})",
            unit="shard",
            disable=not progress,
            dynamic_ncols=True,
        )
        if workers > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(workers) as pool:  # spawn: each renderer gets a fresh EGL context
                for _ in pool.imap_unordered(_render_shard, todo):
                    bar.update(1)
        else:
            try:
                for j in todo:
                    _render_shard(j)
                    bar.update(1)
            finally:  # rendered here, in the training process: its renderer and textures are not needed once the cache is
                for scenes in _SCENES.values():
                    scenes.release()
                _SCENES.clear()
        bar.close()
    arrays: dict[str, list] = {k: [] for k in CROP_FIELDS}
    for j in jobs:
        with np.load(folder / f"shard-{j[2]:04d}.npz") as z:
            for k in CROP_FIELDS:
                arrays[k].append(z[k])
    return {k: np.concatenate(v) for k, v in arrays.items()}


def crop_batch(cache: dict, idx: np.ndarray, device, augment: np.random.Generator | None = None):
    """Tensors of cached crops `idx`: rgb (R, 3, S, S) in [0, 1], depth (R, S, S) metres, box, size, cls, K, R, t."""
    import torch

    rgb = torch.from_numpy(cache["rgb"][idx]).permute(0, 3, 1, 2).float().div(255.0)
    if augment is not None:  # lighting / white-balance jitter per crop
        r = len(idx)
        gain = torch.from_numpy(augment.uniform(0.75, 1.25, (r, 1, 1, 1)) * augment.uniform(0.92, 1.08, (r, 3, 1, 1))).float()
        bias = torch.from_numpy(augment.uniform(-0.06, 0.06, (r, 1, 1, 1))).float()
        rgb = (rgb * gain + bias).clamp(0, 1)
    depth = torch.from_numpy(cache["depth_mm"][idx].astype(np.float32) / 1000.0)
    rest = [torch.from_numpy(cache[k][idx]) for k in ("box", "size", "cls", "K", "R", "t")]
    rest[2] = rest[2].long()
    return [x.to(device) for x in [rgb, depth, *rest]]
