"""MHPE inference as a front end: all boxes of a frame in one forward pass; hypotheses in the
camera frame go to the back end unchanged."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.geometry import make_pose, quat_to_matrix
from workbench.records import CameraIntrinsics, Frame, PoseHypotheses

log = logging.getLogger("workbench.mhpe")


class MHPEFrontend:
    name = "mhpe"

    def __init__(self, weights: Path, intrinsics: CameraIntrinsics, device: str | None = None, expect_n: int | None = None, fast: bool = True):
        import torch

        from workbench.frontends.mhpe.model import load_checkpoint

        self.torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model, state = load_checkpoint(weights, self.device, expect_n)
        self.model.to(self.device).eval()
        # bf16 autocast + channels-last: 4x faster on a CPU with AMX / AVX-512 bf16, quaternions
        # within 0.03 and translations within 1e-4 (relative) of fp32 (benchmarks/mhpe_speed.py).
        self.bf16 = fast and self.device == "cpu" and _cpu_has_bf16()
        if self.bf16:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.classes = self.model.config.classes
        self.K = intrinsics
        self.weights = Path(weights)
        self._warned: set[str] = set()

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        if frame.rgb is None:
            return []
        dets = []
        for d in frame.detections:
            if d.object in self.classes:
                dets.append(d)
            elif d.object not in self._warned:
                self._warned.add(d.object)
                log.warning("%s: class %r is not among the checkpoint's classes; its detections are skipped", self.weights, d.object)
        if not dets:
            return []
        torch = self.torch
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            img = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1)[None].float().div(255.0).to(self.device)
            if self.bf16:
                img = img.contiguous(memory_format=torch.channels_last)
            boxes = torch.tensor([d.box for d in dets], dtype=torch.float32, device=self.device)
            bidx = torch.zeros(len(dets), dtype=torch.long, device=self.device)
            cls = torch.tensor([self.classes.index(d.object) for d in dets], dtype=torch.long, device=self.device)
            K = torch.tensor([[self.K.fx, self.K.fy, self.K.cx, self.K.cy]] * len(dets), dtype=torch.float32, device=self.device)
            q, t = self.model(img, boxes, bidx, cls, K)
        q, t = q.double().cpu().numpy(), t.double().cpu().numpy()
        q /= np.linalg.norm(q, axis=-1, keepdims=True)  # bf16 rounding
        out = []
        for i, d in enumerate(dets):
            poses = np.stack([make_pose(quat_to_matrix(q[i, j]), t[i, j]) for j in range(q.shape[1])])
            out.append(PoseHypotheses(d.object, poses))
        return out


def _cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags
