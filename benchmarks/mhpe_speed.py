"""MHPE speed on this CPU, each fast mode checked against fp32 in the same run.

    .venv/bin/python benchmarks/mhpe_speed.py [--repeats 15] [--train-steps 6]

Inference: the shipped model (RGB-D crops, ResNet-18) on a real rendered frame of the default
run (640x480, its detections), and the paper's whole-image ResNet-34 at 640x480 for reference:
fp32 vs bf16 autocast + channels-last, frames per second and the largest output differences.
Training: steps of the shipped recipe (batch 64 crops, Adam) in fp32 and bf16 + channels-last,
alternating: crops per second, and the loss and gradients of one fixed batch in both modes.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
    fn()
    fn()  # warm-up
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def inference(args) -> None:
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS, MHPEFrontend, cpu_has_bf16
    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet, save_checkpoint

    ds = SyntheticDataset(SyntheticConfig(frames=300))
    frame = ds.frame(150)
    print(f"frame 150 of the default run: {len(frame.detections)} detections")
    slow = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, fast=False)
    bf16 = "eager-bf16" if cpu_has_bf16() else "eager-fp32"  # this benchmark's fast mode is bf16 (ONNX Runtime: mhpe_engines.py)
    fast = MHPEFrontend(SHIPPED_WEIGHTS, ds.intrinsics, engine=bf16)
    t_slow = median_seconds(lambda: slow(frame), args.repeats)
    t_fast = median_seconds(lambda: fast(frame), args.repeats)
    a, b = slow(frame), fast(frame)
    dR = max(float(np.abs(x.poses[:, :3, :3] - y.poses[:, :3, :3]).max()) for x, y in zip(a, b))
    dt = max(float(np.linalg.norm(x.poses[:, :3, 3] - y.poses[:, :3, 3], axis=1).max()) for x, y in zip(a, b))
    print(
        f"shipped model (front end, whole frame): fp32 {1 / t_slow:.1f} fps, bf16 + channels-last {1 / t_fast:.1f} fps "
        f"({t_slow / t_fast:.2f}x; bf16: {fast.bf16}); max |dR| {dR:.4f}, max |dt| {dt * 1000:.1f} mm"
    )

    paper = MHPENet(MHPEConfig(5, ds.classes, [m.diameter for m in ds.models.values()], trunk="resnet34", input="image")).eval()
    tmp = ROOT / "benchmarks" / "out" / "paper-image-model.ckpt"
    save_checkpoint(tmp, paper)
    ps, pf = MHPEFrontend(tmp, ds.intrinsics, fast=False), MHPEFrontend(tmp, ds.intrinsics, engine=bf16)
    t_ps = median_seconds(lambda: ps(frame), max(3, args.repeats // 3))
    t_pf = median_seconds(lambda: pf(frame), max(3, args.repeats // 3))
    print(f"paper layout (ResNet-34 over the 640x480 image, RoI Align 7x7): fp32 {1 / t_ps:.1f} fps, bf16 + channels-last {1 / t_pf:.1f} fps")
    tmp.unlink()


def training(args) -> None:
    import torch

    from workbench.frontends.mhpe.data import RandomScenes, crops_of_samples
    from workbench.frontends.mhpe.loss import weight_loss, wta_loss
    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet
    from workbench.train import class_tensors, crop_batch

    src = RandomScenes(3)
    cache = crops_of_samples(list(src.samples(24)), 96, 0.05, np.random.default_rng(0))
    points, _, diam = class_tensors(src.models, src.classes, 500)
    idx = np.arange(64) % len(cache["cls"])
    torch.manual_seed(0)
    base = MHPENet(MHPEConfig(5, src.classes, diam, trunk="resnet18", input="crop", depth=True, allocentric=True, weight_branch=True)).train()
    models = {"fp32": copy.deepcopy(base), "bf16 + channels-last": copy.deepcopy(base).to(memory_format=torch.channels_last)}
    opts = {k: torch.optim.Adam(m.parameters(), 5e-4) for k, m in models.items()}
    dt = torch.tensor(diam)

    def step(mode, update=True):
        m = models[mode]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode != "fp32"):
            rgb, depth, box, size, cls, K, R, t = crop_batch(cache, idx, "cpu")
            q, tr, logits, _ = m.forward_crops(rgb, depth, box, size, cls, K)
        loss, winner, _ = wta_loss(q.float(), tr.float(), R, t, points[cls], None, 0.0, dt[cls])
        total = loss + weight_loss(logits, winner)
        opts[mode].zero_grad()
        total.backward()
        if update:
            opts[mode].step()
        return float(loss), torch.cat([p.grad.flatten().float() for p in m.parameters() if p.grad is not None])

    # one fixed batch, same weights: loss and gradients of both modes
    l32, g32 = step("fp32", update=False)
    l16, g16 = step("bf16 + channels-last", update=False)
    cos = float(torch.nn.functional.cosine_similarity(g32, g16, dim=0))
    print(
        f"fixed batch: loss fp32 {l32:.5f}, bf16 {l16:.5f} (rel. diff {abs(l16 - l32) / l32:.2e}); gradient cosine {cos:.4f}, norm ratio {float(g16.norm() / g32.norm()):.4f}"
    )
    times = {k: [] for k in models}
    for _ in range(args.train_steps):  # alternating, so both see the same machine load
        for k in models:
            t0 = time.perf_counter()
            step(k)
            times[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v[1:])) for k, v in times.items()}
    for k, v in med.items():
        print(f"training step (64 crops 96x96, RGB-D, ResNet-18, Adam), {k}: {v:.3f} s = {64 / v:.0f} crops/s")
    print(f"bf16 + channels-last over fp32: {med['fp32'] / med['bf16 + channels-last']:.2f}x")


def main() -> None:
    import torch

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--train-steps", type=int, default=6)
    args = ap.parse_args()
    print(f"machine: {machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    inference(args)
    training(args)


if __name__ == "__main__":
    main()
