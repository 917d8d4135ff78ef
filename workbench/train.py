"""python -m workbench.train DATASET — train the MHPE network with the winner-takes-all ADD loss.

DATASET is `synthetic` (fresh random renders of the built-in scene every epoch) or a YCB-Video
root. Paper schedule: Adam, lr 1e-4, x0.1 at half the epochs, 100 epochs, batch 64; all of it is
configurable (a CPU needs a smaller budget: see benchmarks/README.md). Writes OUT/last.ckpt
after every epoch (model config, optimiser and scheduler state, history), so --resume continues.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np


@dataclass
class TrainConfig:
    dataset: str = "synthetic"
    out: str = "checkpoints/mhpe"
    n_hypotheses: int = 5
    epochs: int = 100
    samples_per_epoch: int = 512  # images per epoch (built-in scene: freshly rendered; YCB-Video: a shuffled subset)
    batch: int = 8  # images per step (all their boxes together)
    lr: float = 1e-4
    seed: int = 0
    image_scale: float = 0.5
    pretrained: bool = False
    relax: float = 0.0
    adds_symmetric: bool = False  # ADD-S for classes marked symmetric (ADD otherwise)
    points: int = 500  # model points per object in the loss
    threads: int = 0  # torch threads (0: default)


def collate(samples, classes, points, symmetric, device):
    import torch

    imgs = torch.from_numpy(np.stack([s.image for s in samples])).permute(0, 3, 1, 2).float().div(255.0)
    boxes = torch.from_numpy(np.concatenate([s.boxes for s in samples])).float()
    bidx = torch.from_numpy(np.concatenate([np.full(len(s.boxes), i) for i, s in enumerate(samples)])).long()
    cls = torch.from_numpy(np.concatenate([s.classes for s in samples])).long()
    K = torch.from_numpy(np.concatenate([np.tile(s.K, (len(s.boxes), 1)) for s in samples])).float()
    R = torch.from_numpy(np.concatenate([s.R for s in samples])).float()
    t = torch.from_numpy(np.concatenate([s.t for s in samples])).float()
    pts = points[cls]
    sym = symmetric[cls]
    return [x.to(device) for x in (imgs, boxes, bidx, cls, K, R, t, pts, sym)]


def class_tensors(models, classes, n_points, seed=0):
    import torch

    rng = np.random.default_rng(seed)
    pts, sym, diam = [], [], []
    for c in classes:
        m = models[c]
        idx = rng.choice(len(m.points), n_points, replace=len(m.points) < n_points)
        pts.append(m.points[idx])
        sym.append(bool(m.symmetry.adds))
        diam.append(float(m.diameter))
    return torch.tensor(np.stack(pts), dtype=torch.float32), torch.tensor(sym), diam


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> Path:
    import torch
    from tqdm import tqdm

    from workbench.frontends.mhpe.data import RandomScenes, ycbv_samples
    from workbench.frontends.mhpe.loss import wta_loss
    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet, load_checkpoint, save_checkpoint

    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.dataset == "synthetic":
        source = RandomScenes(cfg.seed)
        classes, models = source.classes, source.models
        fixed = None
    else:
        fixed, classes, models = ycbv_samples(Path(cfg.dataset))
        from workbench.objects import load_models

        models = {**load_models(Path(cfg.dataset) / "models", classes, load_mesh=False), **models}
        if not fixed:
            raise SystemExit(f"error: {cfg.dataset}: no annotated frames to train on")
    points, symmetric, diameters = class_tensors(models, classes, cfg.points, cfg.seed)
    out = Path(cfg.out)
    ckpt = out / "last.ckpt"
    start, history = 0, []
    if resume and ckpt.is_file():
        model, state = load_checkpoint(ckpt, expect_n=cfg.n_hypotheses)
        start, history = state["epoch"], state["train_config"].get("history", [])
    else:
        model = MHPENet(MHPEConfig(cfg.n_hypotheses, classes, diameters, image_scale=cfg.image_scale), pretrained=cfg.pretrained)
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.epochs // 2), gamma=0.1)
    if resume and ckpt.is_file():
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
    sym = symmetric if cfg.adds_symmetric else torch.zeros_like(symmetric)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    for epoch in range(start, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        if fixed is None:
            samples = list(source.samples(cfg.samples_per_epoch, offset=epoch * cfg.samples_per_epoch * 4))
        else:
            samples = [fixed[i] for i in rng.permutation(len(fixed))[: cfg.samples_per_epoch]]
        steps = range(0, len(samples), cfg.batch)
        bar = tqdm(steps, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step", disable=not progress, dynamic_ncols=True)
        losses, wins = [], np.zeros(cfg.n_hypotheses, dtype=int)
        t0 = time.perf_counter()
        for i in bar:
            imgs, boxes, bidx, cls, K, R, t, pts, sy = collate(samples[i : i + cfg.batch], classes, points, sym, device)
            q, tr = model(imgs, boxes, bidx, cls, K)
            loss, winner, _ = wta_loss(q, tr, R, t, pts, sy, cfg.relax)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            wins += np.bincount(winner.cpu().numpy(), minlength=cfg.n_hypotheses)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{sched.get_last_lr()[0]:.0e}")
        sched.step()
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "wins": wins.tolist(), "seconds": time.perf_counter() - t0})
        save_checkpoint(ckpt, model, opt, sched, epoch + 1, {**asdict(cfg), "history": history})
        if progress:
            tqdm.write(f"epoch {epoch + 1}: mean ADD loss {history[-1]['loss']:.4f} m, branch wins {wins.tolist()}, {history[-1]['seconds']:.0f} s")
    return ckpt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m workbench.train", description=__doc__.split("\n")[0])
    p.add_argument("dataset", help="'synthetic' or a YCB-Video root")
    d = TrainConfig()
    p.add_argument("--out", default=d.out, help="checkpoint folder (keep it out of git; default checkpoints/mhpe)")
    p.add_argument("-n", "--num-hypotheses", dest="n_hypotheses", type=int, default=d.n_hypotheses, help="N (paper 5; 1 = single-hypothesis baseline)")
    for name in ("epochs", "samples_per_epoch", "batch", "seed", "points", "threads"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))
    for name in ("lr", "image_scale", "relax"):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(d, name))
    p.add_argument("--pretrained", action="store_true", help="start the trunk from torchvision's ImageNet weights (must be in the local torch cache)")
    p.add_argument("--adds-symmetric", action="store_true", help="ADD-S loss for the classes treated as symmetric")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt")
    a = p.parse_args(argv)
    cfg = TrainConfig(**{f.name: getattr(a, f.name) for f in fields(TrainConfig)})
    from workbench.frontends.mhpe.model import CheckpointError, PretrainedWeightsMissing

    try:
        ckpt = train(cfg, resume=a.resume)
    except (PretrainedWeightsMissing, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {ckpt} (use it with: python -m workbench.process synthetic --weights {ckpt})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
