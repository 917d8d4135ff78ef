"""python -m workbench.train DATASET — train the MHPE network with the winner-takes-all ADD loss.

MODELS is `synthetic` (random renders of the built-in scene) or a set of object meshes: a
YCB-Video root, a BOP root (models/obj_*.ply + models_info.json) or a folder of PLY / OBJ files,
rendered in random cluttered RGB-D scenes (workbench/frontends/mhpe/scenes.py). Only the meshes are
used; `--real-frames` trains on a YCB-Video root's annotated frames instead.

Two inputs (see workbench/frontends/mhpe/model.py): `--input crop` (default) trains on
object-centred crops; on the built-in scene they are rendered once into a seeded on-disk cache
(OUT/cache/, reused over epochs and by --resume) so the renderer stays off the optimiser's cores.
`--input image` is the paper's whole-image trunk, trained on fresh full frames.

Paper schedule: Adam, lr 1e-4, x0.1 at half the epochs, 100 epochs, batch 64; all of it is
configurable (`--schedule cosine` decays smoothly instead). After every epoch it writes
OUT/last.ckpt (model, optimiser and scheduler state, history; --resume continues from it), the
held-out best-of-N ADD, and at the end OUT/model.pt (weights only, fp16) or --export PATH.
Use `nice` to train beside other work.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from workbench.core.options import option, switch
from workbench.frontends.mhpe.data import crop_batch


@dataclass
class TrainConfig:
    """A training run's settings; each field names its flag, help and bounds (workbench.core.options), as
    the run's plug-ins do, and `main` builds the command line from them."""

    dataset: str = "synthetic"  # the positional MODELS
    out: str = option("checkpoints/mhpe", "--out", help="checkpoint folder (keep it out of git; default checkpoints/mhpe)")
    n_hypotheses: int = option(5, "-n", "--num-hypotheses", low=1, high=64, help="N hypotheses per object (paper 5; 1 = single-hypothesis baseline)")
    epochs: int = option(100, "--epochs", low=0, help="passes of --samples-per-epoch (paper 100; --uncertainty: epochs of the head)")
    samples_per_epoch: int = option(512, "--samples-per-epoch", low=1, help="crops (crop input) or images (image input) per epoch")
    batch: int = option(8, "--batch", low=1, help="crops (crop input) or images (image input) per optimiser step")
    lr: float = option(1e-4, "--lr", low=1e-8, high=1.0, help="Adam's learning rate (paper 1e-4)")
    schedule: str = option(
        "step",
        "--schedule",
        choices=("step", "cosine"),
        help="step: x0.1 at half the epochs (the paper's); cosine: smoothly to lr/100 after a warm-up",
    )
    seed: int = option(0, "--seed", low=0, help="the render stream and initialisation (--uncertainty: its new views' stream)")
    trunk: str = option(
        "resnet34",
        "--trunk",
        choices=("resnet34", "resnet18", "efficientnet-lite0"),
        help="resnet34: the paper's; resnet18 trains 1.6x faster; efficientnet-lite0: with --pretrained, ImageNet weights from a package's wheel",
    )
    input: str = option("crop", "--input", choices=("crop", "image"), help="object-centred crops (default) or the paper's whole-image trunk")
    crop_size: int = option(96, "--crop-size", low=32, high=512, help="crop input: side of the object crop in pixels")
    image_scale: float = option(0.5, "--image-scale", low=0.05, high=2.0, help="image input: resize factor before the trunk")
    depth: bool = switch("--depth", help="RGB-D: depth crop as input and depth prior for the translation (beyond the paper)")
    allocentric: bool = option(True, "--no-allocentric", switch=True, help="predict rotations in the camera frame directly")
    weight_branch: bool = option(True, "--no-weight-branch", switch=True, help="no learned hypothesis weights")
    cache_views: int = option(2000, "--cache-views", low=1, help="crop input: rendered views in the training crop cache")
    jitter: float = option(0.05, "--jitter", low=0.0, high=1.0, help="detector-like box noise on the training crops (box sizes)")
    eval_views: int = option(120, "--eval-views", low=0, help="held-out views scored after every epoch (0: none)")
    eval_seed: int = option(1000, "--eval-seed", low=0, help="the held-out views' stream")
    render_workers: int = option(1, "--render-workers", low=1, high=64, help="processes rendering the crop cache")
    pretrained: bool = switch(
        "--pretrained",
        help="start the trunk from ImageNet weights: efficientnet-lite0's ship in a package; the ResNets' must be in the local torch cache",
    )
    relax: float = option(0.0, "--relax", low=0.0, high=1.0, help="relaxed WTA: the losers' share of the gradient (0: the paper's pure WTA)")
    adds_symmetric: bool = switch("--adds-symmetric", help="ADD-S loss for the classes treated as symmetric")
    loss_scale: str = option("none", "--loss-scale", choices=("none", "diameter"), help="diameter: errors in object diameters (classes weigh alike)")
    points: int = option(500, "--points", low=1, help="model points per object in the loss")
    threads: int = option(0, "--threads", low=0, help="torch threads (0: torch's default)")
    fast: bool = option(True, "--no-fast", switch=True, help="fp32 even where bf16 autocast is available")
    real_frames: bool = switch("--real-frames", help="a YCB-Video root: train on its annotated frames instead of renders of its meshes")
    weight_target: str = option(
        "winner",
        "--weight-target",
        choices=("winner", "soft"),
        help="weight branch target: the WTA winner (cross-entropy) or softmax(-error / --weight-temperature)",
    )
    weight_temperature: float = option(
        0.05, "--weight-temperature", low=1e-6, help="--weight-target soft: T (object diameters with --loss-scale diameter)"
    )
    finetune_weights: str = option(
        "", "--finetune-weights", metavar="MODEL", help="train only MODEL's weight branch (its hypotheses stay exactly as they are)"
    )


def collate(samples, classes, points, symmetric, device):
    import torch

    imgs = torch.from_numpy(np.stack([s.image for s in samples])).permute(0, 3, 1, 2).float().div(255.0)
    boxes = torch.from_numpy(np.concatenate([s.boxes for s in samples])).float()
    bidx = torch.from_numpy(np.concatenate([np.full(len(s.boxes), i) for i, s in enumerate(samples)])).long()
    cls = torch.from_numpy(np.concatenate([s.classes for s in samples])).long()
    K = torch.from_numpy(np.concatenate([np.tile(s.K, (len(s.boxes), 1)) for s in samples])).float()
    R = torch.from_numpy(np.concatenate([s.R for s in samples])).float()
    t = torch.from_numpy(np.concatenate([s.t for s in samples])).float()
    depth = None
    if all(s.depth is not None for s in samples):
        depth = torch.from_numpy(np.stack([np.asarray(s.depth, np.float32) for s in samples]))
    pts = points[cls]
    sym = symmetric[cls]
    out = [x.to(device) for x in (imgs, boxes, bidx, cls, K, R, t, pts, sym)]
    return out + [depth.to(device) if depth is not None else None]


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


def mesh_points(models, classes, seed: int, count: int = 512):
    """(K, count, 3) points of each class's training mesh, for the weights file (dataset models in
    other frames are registered onto them); None where a class has neither a mesh nor that many points."""
    import torch

    from workbench.core.objects import sample_points

    if not all(models[c].mesh is not None or len(models[c].points) >= count for c in classes):
        return None
    pts = [
        sample_points(models[c].mesh, count, seed=seed)
        if models[c].mesh is not None
        else models[c].points[:: max(1, len(models[c].points) // count)][:count]
        for c in classes
    ]
    return torch.tensor(np.stack(pts), dtype=torch.float32)


def threshold_for(dataset: str) -> float:
    """PoseCNN's 0.1 m AUC threshold, scaled to the dataset's objects (built-in scene: x5)."""
    from workbench.core.metrics import scaled_threshold
    from workbench.datasets.synthetic import SyntheticConfig

    return scaled_threshold(SyntheticConfig().scale if dataset == "synthetic" else 1.0)


def held_out_scores(model, cache, points, sym_all, threshold, device, fast) -> dict:
    """Best-of-N ADD / ADD-S of the model on held-out crops: median, AUC at `threshold`, per class."""
    import torch

    from workbench.core.metrics import auc
    from workbench.frontends.mhpe.loss import hypothesis_errors

    was = model.training
    model.eval()
    add, adds, win_w = [], [], []
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=fast):
        for i in range(0, len(cache["cls"]), 128):
            idx = np.arange(i, min(i + 128, len(cache["cls"])))
            rgb, depth, box, size, cls, K, R, t = crop_batch(cache, idx, device)
            q, tr, logits, _ = model.forward_crops(rgb, depth, box, size, cls, K)
            e = hypothesis_errors(q.float(), tr.float(), R, t, points[cls])
            es = hypothesis_errors(q.float(), tr.float(), R, t, points[cls], torch.ones(len(cls), dtype=torch.bool))
            add.append(e.cpu().numpy())
            adds.append(es.cpu().numpy())
            if logits is not None:  # how often the highest weight is on the best hypothesis
                win_w.append((logits.argmax(1) == e.argmin(1)).cpu().numpy())
    model.train(was)
    add, adds = np.concatenate(add), np.concatenate(adds)
    out = {
        "median_best_add_m": float(np.median(add.min(1))),
        "add_auc": auc(add.min(1), threshold),
        "adds_auc": auc(adds.min(1), threshold),
        "n1_branch_add_auc": max(auc(add[:, j], threshold) for j in range(add.shape[1])),
        "threshold_m": threshold,
    }
    if win_w:
        out["weight_top1_is_best"] = float(np.concatenate(win_w).mean())
    return out


def _schedule(opt, cfg: TrainConfig, steps_per_epoch: int):
    import torch

    if cfg.schedule == "cosine":
        total = max(1, cfg.epochs * steps_per_epoch)
        warm = min(200, total // 10)
        f = lambda s: (s + 1) / warm if s < warm else 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - warm) / max(1, total - warm))))  # noqa: E731
        return torch.optim.lr_scheduler.LambdaLR(opt, f), "step"
    if cfg.schedule == "step":
        return torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.epochs // 2), gamma=0.1), "epoch"
    raise ValueError(f"unknown schedule {cfg.schedule!r}; choose step or cosine")


@dataclass
class TrainingData:
    """What a training run reads: its classes and their models, and where an epoch's items come from."""

    classes: list[str]
    models: dict
    cache: dict | None = None  # crop input: the training crops
    held: dict | None = None  # crop input: held-out crops, scored after every epoch
    scenes: object | None = None  # built-in scene, image input: fresh random renders (RandomScenes)
    frames: list | None = None  # real frames (--real-frames): the image input's items, the crop input's source

    def epoch_items(self, cfg: TrainConfig, epoch: int, rng: np.random.Generator):
        """This epoch's items: crop indices (crop input) or Samples (image input)."""
        n = cfg.samples_per_epoch
        if cfg.input == "crop":
            size = len(self.cache["cls"])
            order = rng.choice(size, min(n, size), replace=n > size)
            if n > len(order):
                order = np.concatenate([order, rng.choice(size, n - len(order))])
            return order
        if self.frames is None:
            return list(self.scenes.samples(n, offset=epoch * n * 4))
        return [self.frames[i] for i in rng.permutation(len(self.frames))[:n]]


def training_data(cfg: TrainConfig, progress: bool) -> TrainingData:
    """The built-in scene's renders, renders of a folder of meshes, or a YCB-Video root's annotated
    frames (--real-frames); crop input renders its crops once into OUT/cache (reused by --resume)."""
    from workbench.frontends.mhpe.data import RandomScenes, build_crop_cache, crops_of_samples, ycbv_samples

    out, crop = Path(cfg.out), cfg.input == "crop"

    def caches(meshes: Path | None) -> tuple[dict, dict | None]:
        train_crops = build_crop_cache(
            out / "cache" / f"train-seed{cfg.seed}", cfg.seed, cfg.cache_views, cfg.crop_size, cfg.jitter, cfg.render_workers, progress, meshes
        )
        if not cfg.eval_views:
            return train_crops, None
        return train_crops, build_crop_cache(
            out / "cache" / f"heldout-seed{cfg.eval_seed}", cfg.eval_seed, cfg.eval_views, cfg.crop_size, 0.0, 1, progress, meshes
        )

    if cfg.dataset == "synthetic":
        source = RandomScenes(cfg.seed)
        data = TrainingData(source.classes, source.models, scenes=source)
        if crop:
            data.cache, data.held = caches(None)
        return data
    if not cfg.real_frames:
        from workbench.datasets.user_objects import load_model_set

        classes, models = load_model_set(Path(cfg.dataset))
        if not crop:
            raise ValueError("renders of meshes train the crop input only (--input crop)")
        data = TrainingData(classes, models)
        data.cache, data.held = caches(Path(cfg.dataset))
        return data
    from workbench.core.objects import load_models

    fixed, classes, models = ycbv_samples(Path(cfg.dataset))
    models = {**load_models(Path(cfg.dataset) / "models", classes, load_mesh=False), **models}
    if not fixed:
        raise SystemExit(f"error: {cfg.dataset}: no annotated frames to train on")
    data = TrainingData(classes, models, frames=fixed)
    if crop:  # the root's frames are few: their crops live in memory, boxes jittered once
        data.cache = crops_of_samples(fixed, cfg.crop_size, cfg.jitter, np.random.default_rng(cfg.seed))
    return data


def build_model(cfg: TrainConfig, classes: list[str], diameters: list[float], resume: bool):
    """(model, checkpoint state or None, first epoch, history): a new network, the one being
    fine-tuned (--finetune-weights) or OUT/last.ckpt's (--resume)."""
    from workbench.frontends.mhpe.model import MHPEConfig, MHPENet, load_checkpoint

    ckpt = Path(cfg.out) / "last.ckpt"
    mcfg = MHPEConfig(
        cfg.n_hypotheses,
        classes,
        diameters,
        image_scale=cfg.image_scale,
        trunk=cfg.trunk,
        input=cfg.input,
        crop_size=cfg.crop_size,
        depth=cfg.depth,
        allocentric=cfg.allocentric,
        weight_branch=cfg.weight_branch,
    )
    base = None
    if cfg.finetune_weights:
        base, _ = load_checkpoint(Path(cfg.finetune_weights), expect_n=cfg.n_hypotheses)
        if base.config.classes != classes or not base.config.weight_branch:
            raise ValueError(f"{cfg.finetune_weights}: its classes are not this data's, or it has no weight branch")
        mcfg = base.config
    if resume and ckpt.is_file():
        model, state = load_checkpoint(ckpt, expect_n=cfg.n_hypotheses)
        if model.config != mcfg:
            raise SystemExit(f"error: {ckpt} was trained with another model config; train into another --out or drop --resume")
        return model, state, state["epoch"], state["train_config"].get("history", [])
    return (base if base is not None else MHPENet(mcfg, pretrained=cfg.pretrained)), None, 0, []


def trainable_parameters(model, cfg: TrainConfig, device: str) -> list:
    """Puts the model in training mode on `device`; returns what the optimiser moves."""
    model.to(device).train()
    if not cfg.finetune_weights:
        return list(model.parameters())
    # the weight branch reads detached features: training it alone leaves every pose as it was
    model.eval()  # batch-norm statistics stay as trained
    for q in model.parameters():
        q.requires_grad_(False)
    params = list(model.weight.parameters())
    for q in params:
        q.requires_grad_(True)
    return params


@dataclass
class ClassTensors:
    """Per class, on the training device: model points for the loss, ADD-S flags, diameters."""

    points: object  # (K, P, 3)
    symmetric: object  # (K,) bool: ADD-S in the loss (all False without --adds-symmetric)
    diameters: object  # (K,)


@dataclass
class Training:
    """A training run's state between steps: the data, the model and its optimiser."""

    cfg: TrainConfig
    data: TrainingData
    tensors: ClassTensors
    model: object
    opt: object
    sched: object
    sched_unit: str  # "step" or "epoch": when the scheduler steps
    device: str
    fast: bool  # bf16 autocast

    def forward(self, batch, rng: np.random.Generator):
        """The batch's hypotheses (q, t, weight logits), its ground truth (cls, R, t), points,
        ADD-S flags and the count of crops or images."""
        import torch

        c, T = self.cfg, self.tensors
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.fast):
            if c.input == "crop":
                rgb, depth, boxes, size, cls, K, R, t = crop_batch(self.data.cache, batch, self.device, rng)
                q, tr, logits, _ = self.model.forward_crops(rgb, depth, boxes, size, cls, K)
                return q, tr, logits, cls, R, t, T.points[cls], T.symmetric[cls], len(cls)
            imgs, boxes, bidx, cls, K, R, t, pts, sy, depth = collate(batch, self.data.classes, T.points, T.symmetric, self.device)
            q, tr, logits, _ = self.model(imgs, boxes, bidx, cls, K, depth)
            return q, tr, logits, cls, R, t, pts, sy, len(imgs)

    def step(self, batch, rng: np.random.Generator) -> tuple[float, float | None, np.ndarray, int]:
        """One optimiser step: WTA loss, weight loss (None without a weight branch), winners, count."""
        from workbench.frontends.mhpe.loss import soft_weight_loss, weight_loss, wta_loss

        c = self.cfg
        q, tr, logits, cls, R, t, pts, sy, count = self.forward(batch, rng)
        scale = self.tensors.diameters[cls] if c.loss_scale == "diameter" else None
        loss, winner, err = wta_loss(q.float(), tr.float(), R, t, pts, sy, c.relax, scale)
        total, wl = loss, None
        if logits is not None:
            if c.weight_target == "soft":
                wl = soft_weight_loss(logits, err / scale[:, None] if scale is not None else err, c.weight_temperature)
            else:
                wl = weight_loss(logits, winner)
            total = wl if c.finetune_weights else loss + wl
        self.opt.zero_grad()
        total.backward()
        self.opt.step()
        if self.sched_unit == "step":
            self.sched.step()
        return loss.item(), None if wl is None else wl.item(), winner.cpu().numpy(), count

    def epoch(self, epoch: int, progress: bool) -> dict:
        """One pass over the epoch's items; its history entry (loss, branch wins, speed)."""
        from tqdm import tqdm

        c, n_items = self.cfg, self.cfg.samples_per_epoch
        unit = "crop" if c.input == "crop" else "image"
        rng = np.random.default_rng([c.seed, epoch])
        items = self.data.epoch_items(c, epoch, rng)
        bar = tqdm(total=n_items, desc=f"epoch {epoch + 1}/{c.epochs}", unit=unit, disable=not progress, dynamic_ncols=True, mininterval=5)
        losses, wlosses, wins = [], [], np.zeros(c.n_hypotheses, dtype=int)
        t0 = time.perf_counter()
        for i in range(0, n_items, c.batch):
            loss, wl, winner, count = self.step(items[i : i + c.batch], rng)
            losses.append(loss)
            if wl is not None:
                wlosses.append(wl)
            wins += np.bincount(winner, minlength=c.n_hypotheses)
            bar.update(count)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{self.opt.param_groups[0]['lr']:.1e}", refresh=False)
        bar.close()
        if self.sched_unit == "epoch":
            self.sched.step()
        secs = time.perf_counter() - t0
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "wins": wins.tolist(), "seconds": secs, f"{unit}s_per_second": n_items / secs}
        if wlosses:
            entry["weight_loss"] = float(np.mean(wlosses))
        return entry


def _epoch_line(entry: dict, threshold: float, unit: str) -> str:
    ho = entry.get("held_out")
    extra = (
        f", held-out median best ADD {ho['median_best_add_m']:.3f} m, ADD AUC {ho['add_auc']:.1f} / ADD-S AUC {ho['adds_auc']:.1f} at {threshold:g} m"
        if ho
        else ""
    )
    return (
        f"epoch {entry['epoch']}: loss {entry['loss']:.4f}, branch wins {entry['wins']}{extra}, {entry['seconds']:.0f} s "
        f"({entry[f'{unit}s_per_second']:.1f} {unit}s/s)"
    )


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, export: Path | None = None) -> Path:
    """Train (or resume, or fine-tune the weight branch) as `cfg` says; writes OUT/last.ckpt after
    every epoch and the weights file at the end. Returns the checkpoint's path."""
    import torch
    from tqdm import tqdm

    from workbench.frontends.mhpe.frontend import cpu_has_bf16
    from workbench.frontends.mhpe.model import export_weights, save_checkpoint

    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    fast = cfg.fast and device == "cpu" and cpu_has_bf16()
    out, ckpt = Path(cfg.out), Path(cfg.out) / "last.ckpt"
    data = training_data(cfg, progress)
    points, symmetric, diameters = class_tensors(data.models, data.classes, cfg.points, cfg.seed)
    model, state, start, history = build_model(cfg, data.classes, diameters, resume)
    params = trainable_parameters(model, cfg, device)
    if fast:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched, sched_unit = _schedule(opt, cfg, -(-cfg.samples_per_epoch // cfg.batch))
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
    sym = (symmetric if cfg.adds_symmetric else torch.zeros_like(symmetric)).to(device)
    tensors = ClassTensors(points.to(device), sym, torch.tensor(diameters, device=device))
    run = Training(cfg, data, tensors, model, opt, sched, sched_unit, device, fast)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    threshold = threshold_for(cfg.dataset)
    for epoch in range(start, cfg.epochs):
        entry = run.epoch(epoch, progress)
        if data.held is not None:
            entry["held_out"] = held_out_scores(model, data.held, tensors.points, sym, threshold, device, fast)
        history.append(entry)
        save_checkpoint(ckpt, model, opt, sched, epoch + 1, {**asdict(cfg), "history": history})
        (out / "history.json").write_text(json.dumps(history, indent=2))
        if progress:
            tqdm.write(_epoch_line(entry, threshold, "crop" if cfg.input == "crop" else "image"))
    target = Path(export) if export else out / "model.pt"
    export_weights(
        target,
        model.cpu().to(memory_format=torch.contiguous_format),
        {"train_config": asdict(cfg), "history": history},
        class_points=mesh_points(data.models, data.classes, cfg.seed),
    )
    return ckpt


EPILOG = """examples:
  python -m workbench.train synthetic --out checkpoints/mhpe                       the built-in scene's MHPE (resumable: --resume)
  nice -n 19 python -m workbench.train ../shared/data/ycbv --trunk resnet18 --render-workers 2 --out checkpoints/ycbv
  python -m workbench.train ../shared/data/ycbv --uncertainty checkpoints/ycbv/model.pt --out checkpoints/ycbv-unc
  python -m workbench.train ../shared/data/ycbv --detector --out checkpoints/detector   a box detector for process --boxes detector
"""


def build_parser() -> argparse.ArgumentParser:
    from workbench.run.cli import add_options

    p = argparse.ArgumentParser(
        prog="python -m workbench.train", description=__doc__.split("\n")[0], epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    titles = ("what to train", "the network", "the loss and the weights' target", "training data and schedule", "held-out evaluation")
    what, net, loss, data, held, machine, out = (p.add_argument_group(t) for t in (*titles, "machine", "outputs and resuming"))
    what.add_argument("dataset", metavar="MODELS", help="'synthetic', or object meshes: a YCB-Video root, a BOP root or a folder of PLY / OBJ files")
    fields = {
        what: ("real_frames", "finetune_weights"),
        net: ("n_hypotheses", "trunk", "input", "crop_size", "image_scale", "depth", "allocentric", "weight_branch", "pretrained"),
        loss: ("relax", "adds_symmetric", "loss_scale", "points", "weight_target", "weight_temperature"),
        data: ("epochs", "samples_per_epoch", "batch", "lr", "schedule", "seed", "cache_views", "jitter"),
        held: ("eval_views", "eval_seed"),
        machine: ("threads", "render_workers", "fast"),
        out: ("out",),
    }
    add_options(p, TrainConfig, {name: group for group, names in fields.items() for name in names})
    what.add_argument(
        "--uncertainty",
        default="",
        metavar="MODEL",
        help="add the uncertainty branch and the depth-checked weights to MODEL (its poses stay exactly as they are); "
        "renders --cache-views new views of seed --seed (not MODEL's) and --eval-views held-out ones",
    )
    what.add_argument(
        "--detector",
        action="store_true",
        help="train a box detector for MODELS instead (SSDlite; --epochs, --samples-per-epoch images, --batch, --lr, --seed, "
        "--eval-views, --threads apply; OUT/detector.pt is what process --detector reads)",
    )
    what.add_argument(
        "--detector-backbone",
        choices=("efficientnet-lite0", "mobilenet-v3"),
        default="efficientnet-lite0",
        help="--detector: EfficientNet-Lite0 from its wheel's ImageNet weights (default) or MobileNetV3 from scratch",
    )
    out.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt")
    out.add_argument("--export", type=Path, help="write the final weights-only fp16 model here (default OUT/model.pt)")
    return p


def main(argv: list[str] | None = None) -> int:
    from workbench.core.options import SpecError, check_options
    from workbench.run.cli import options_from

    a = build_parser().parse_args(argv)
    cfg = options_from(TrainConfig, a, dataset=a.dataset)
    try:
        check_options(cfg)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from workbench.frontends.mhpe.model import CheckpointError, PretrainedWeightsMissing

    if a.uncertainty:
        return _uncertainty_main(a, cfg)
    if a.detector:
        return _detector_main(a, cfg)

    try:
        ckpt = train(cfg, resume=a.resume, export=a.export)
    except (PretrainedWeightsMissing, CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    model_file = a.export or Path(cfg.out) / "model.pt"
    print(f"wrote {ckpt} and {model_file} (use it with: python -m workbench.process DATASET --weights {model_file})")
    return 0


def _detector_main(a, cfg: TrainConfig) -> int:
    from workbench.core.errors import WorkbenchError
    from workbench.frontends.detector.training import DetectorTrainConfig, train_detector

    if cfg.dataset == "synthetic":  # the built-in scene's shapes, written as model folders the renders read
        from workbench.core.objects import write_model_folders
        from workbench.datasets.synthetic import SyntheticDataset

        models = Path(cfg.out) / "models"
        write_model_folders(SyntheticDataset().models, models)
    else:
        models = Path(cfg.dataset)
    dcfg = DetectorTrainConfig(
        str(models), cfg.out, a.detector_backbone, a.detector_backbone == "efficientnet-lite0", cfg.epochs, cfg.samples_per_epoch,
        cfg.batch, cfg.lr, cfg.seed, cfg.eval_views, cfg.eval_seed, cfg.threads,
    )  # fmt: skip
    try:
        path = train_detector(dcfg, resume=a.resume)
    except (WorkbenchError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} (use it with: python -m workbench.process DATASET --boxes detector --detector {path})")
    return 0


def _uncertainty_main(a, cfg: TrainConfig) -> int:
    import torch

    from workbench.frontends.mhpe.calibration import UncertaintyConfig, train_uncertainty
    from workbench.frontends.mhpe.model import CheckpointError

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        target = train_uncertainty(
            Path(a.uncertainty), cfg.dataset, Path(cfg.out), cfg.cache_views, cfg.eval_views, cfg.seed, cfg.eval_seed,
            UncertaintyConfig(epochs=cfg.epochs, lr=cfg.lr, seed=cfg.seed), a.resume, True, a.export, cfg.render_workers,
        )  # fmt: skip
    except (CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {target} (its held-out calibration: {Path(cfg.out) / 'calibration.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
