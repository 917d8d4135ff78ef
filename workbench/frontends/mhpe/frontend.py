"""MHPE inference as a front end: all boxes of a frame in one forward pass; hypotheses in the
camera frame go to the back end unchanged, with the weight branch's softmax as their weights."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np

from workbench.geometry import make_pose, quat_to_matrix
from workbench.records import CameraIntrinsics, Frame, PoseHypotheses

log = logging.getLogger("workbench.mhpe")

# The model that ships with the package: N = 5, the built-in scene's five shapes, RGB-D crops
# (how it was trained: README, "The shipped model").
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "mhpe-builtin.pt"
# The 21 YCB-Video objects, trained on renders of their meshes only (README, "The shipped models").
SHIPPED_YCBV_WEIGHTS = SHIPPED_WEIGHTS.with_name("mhpe-ycbv.pt")
MIN_WEIGHT = 1e-6  # softmax can underflow; the back ends need every weight > 0


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


class MHPEFrontend:
    name = "mhpe"

    def __init__(self, weights: Path, intrinsics: CameraIntrinsics, device: str | None = None, expect_n: int | None = None,
                 fast: bool = True, equal_weights: bool = False):
        import torch

        from workbench.frontends.mhpe.model import class_points_of, load_checkpoint

        self.torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model, state = load_checkpoint(weights, self.device, expect_n)
        self.model.to(self.device).eval()
        # bf16 autocast + channels-last: 4x faster on a CPU with AMX / AVX-512 bf16, quaternions
        # within 0.03 and translations within 1e-4 (relative) of fp32 (benchmarks/mhpe_speed.py).
        self.bf16 = fast and self.device == "cpu" and cpu_has_bf16()
        if self.bf16:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.classes = self.model.config.classes
        self.K = intrinsics
        self.weights = Path(weights)
        self.equal_weights = equal_weights or not self.model.config.weight_branch
        self.digest = file_digest(self.weights)
        self._warned: set[str] = set()
        self.class_points = class_points_of(state, self.model.config)  # the training meshes' points (newer files)
        self.offsets: dict[str, np.ndarray] = {}  # class -> T (trained frame <- dataset model frame), where they differ
        self.skipped_classes: dict[str, str] = {}  # class -> why its detections get no hypotheses

    def describe(self) -> dict:
        c = self.model.config
        return {
            "weights": str(self.weights),
            "sha256": self.digest,
            "shipped": self.weights.resolve() in (SHIPPED_WEIGHTS, SHIPPED_YCBV_WEIGHTS),
            "trunk": c.trunk,
            "input": c.input + ("+depth" if c.depth else ""),
            "n_hypotheses": c.n_hypotheses,
            "classes": list(c.classes),
            "hypothesis_weights": "equal" if self.equal_weights else "learned",
            "model_offsets": sorted(self.offsets),  # classes whose dataset model sits in another frame (registered)
            "skipped_classes": dict(self.skipped_classes),
        }

    def __str__(self) -> str:
        d = self.describe()
        return f"MHPE {d['trunk']} {d['input']} N={d['n_hypotheses']} ({'shipped model' if d['shipped'] else self.weights}, sha256 {d['sha256']}, {d['hypothesis_weights']} weights)"

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        if frame.rgb is None:
            return []
        dets = []
        for d in frame.detections:
            if d.object in self.skipped_classes:
                continue
            if d.object in self.classes:
                dets.append(d)
            else:
                self._warn_once(d.object, "%s: class %r is not among the model's classes; its detections are skipped", self.weights, d.object)
        if not dets:
            return []
        torch = self.torch
        depth = None
        if self.model.config.depth:
            if frame.depth is None:
                self._warn_once("depth", "%s: an RGB-D model, and %s has no depth image: depth falls back to the box-size prior (less accurate)", self.weights, frame.source)
                depth = torch.zeros(1, *frame.rgb.shape[:2], device=self.device)
            else:
                depth = torch.from_numpy(np.asarray(frame.depth, dtype=np.float32))[None].to(self.device)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            img = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None].float().div(255.0).to(self.device)
            if self.bf16 and self.model.config.input == "image":  # crop models convert their crops instead
                img = img.contiguous(memory_format=torch.channels_last)
            boxes = torch.tensor([d.box for d in dets], dtype=torch.float32, device=self.device)
            bidx = torch.zeros(len(dets), dtype=torch.long, device=self.device)
            cls = torch.tensor([self.classes.index(d.object) for d in dets], dtype=torch.long, device=self.device)
            K = torch.tensor([[self.K.fx, self.K.fy, self.K.cx, self.K.cy]] * len(dets), dtype=torch.float32, device=self.device)
            q, t, logits = self.model(img, boxes, bidx, cls, K, depth)
        q, t = q.double().cpu().numpy(), t.double().cpu().numpy()
        q /= np.linalg.norm(q, axis=-1, keepdims=True)  # bf16 rounding
        w = None
        if not self.equal_weights and logits is not None:
            w = torch.softmax(logits.float(), dim=1).double().cpu().numpy().clip(MIN_WEIGHT, None)
        out = []
        for i, d in enumerate(dets):
            poses = np.stack([make_pose(quat_to_matrix(q[i, j]), t[i, j]) for j in range(q.shape[1])])
            if d.object in self.offsets:  # the network's pose is of its training mesh's frame
                poses = poses @ self.offsets[d.object]
            out.append(PoseHypotheses(d.object, poses, None if w is None else w[i]))
        return out


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def make_mhpe_frontend(dataset, config) -> MHPEFrontend:
    from workbench.datasets.base import DatasetError
    from workbench.frontends.mhpe.model import CheckpointError

    if config.weights is None:
        raise DatasetError("--frontend mhpe needs --weights CKPT (train one with python -m workbench.train)")
    try:
        fe = MHPEFrontend(config.weights, dataset.intrinsics, expect_n=config.expect_n, equal_weights=config.equal_weights)
    except CheckpointError as exc:
        raise DatasetError(str(exc)) from None
    missing = sorted(set(dataset.models) - set(fe.classes))
    if missing:
        log.warning("%s: the checkpoint knows no %s; those objects get no hypotheses", config.weights, ", ".join(missing))
    register_models(fe, dataset.models)
    return fe


def register_models(fe: MHPEFrontend, models: dict) -> None:
    """Where the weights carry their training meshes' points: each dataset model of a known class
    registered onto them, so hypotheses come out in the dataset's model frame (BOP's ycbv models
    are YCB-Video's, re-centred); a model that fits none is another object, and is skipped."""
    from workbench.objects import model_offset, sample_points

    if fe.class_points is None:
        return
    diam = dict(zip(fe.classes, fe.model.config.diameters))
    for name in sorted(set(models) & set(fe.classes)):
        m = models[name]
        dense = sample_points(m.mesh, 4000) if m.mesh is not None else m.points
        found = model_offset(fe.class_points[name], dense, diam[name])
        if found is None:
            fe.skipped_classes[name] = "the dataset's model does not match the mesh the network was trained on (size or shape)"
            log.warning("%s: %s: %s; its detections get no hypotheses", fe.weights, name, fe.skipped_classes[name])
        elif not np.allclose(found[0], np.eye(4)):
            fe.offsets[name] = found[0]
    if fe.offsets:
        log.info("%s: %d dataset models sit in other frames than the network's training meshes: registered (%s)", fe.weights, len(fe.offsets), ", ".join(sorted(fe.offsets)))
