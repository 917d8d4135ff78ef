"""`python -m workbench.train MODELS --detector`: a detector for any set of meshes, trained on the
render scenes MHPE trains on (textured where the models have a print; the same clutter, lighting,
colour and sensor randomisation), with what detection needs beside: the whole object's box clipped
to the image (objects cut by the border), more objects and distractors a view (heavier
occlusion) and a wider range of distances (several scales).

The views are rendered as training goes (a worker process, one scene stream per seed: a step's
images follow from its index, so `--resume` continues the same stream), downscaled to the
network's resolution. After every epoch: OUT/last.ckpt (weights, optimiser and history; weights
only, no pickled objects), the held-out renders' AP / AP50 / AP75 (pycocotools) in
OUT/history.json, and OUT/detector.pt, the weights-only fp16 file `--detector FILE` reads.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from workbench.core.errors import InputError
from workbench.frontends.detector.model import downscaled, image_tensor
from workbench.frontends.mhpe.scenes import SceneConfig

# what detection needs beyond MHPE's scenes: more objects, clutter and scales, whole boxes
DETECTION_SCENES = SceneConfig(objects=(3, 8), distance=(0.35, 2.0), distractors=(1, 6), min_pixels=120, visible_box_rate=0.0)


@dataclass
class DetectorTrainConfig:
    models: str
    out: str
    backbone: str = "efficientnet-lite0"
    pretrained: bool = True
    epochs: int = 8
    images_per_epoch: int = 2000
    batch: int = 8
    lr: float = 1e-3
    seed: int = 0
    eval_views: int = 100
    eval_seed: int = 1000
    threads: int = 0


def _scaled(sample):
    """A Sample's image downscaled to the network's width and its boxes clipped to the image and
    scaled: (HWC uint8, (R, 4) float32, (R,) int64 labels 1..C)."""
    h, w = sample.image.shape[:2]
    img, s = downscaled(sample.image)
    b = np.asarray(sample.boxes, np.float32).copy()
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
    keep = ((b[:, 2] - b[:, 0]) >= 4) & ((b[:, 3] - b[:, 1]) >= 4)
    return img, b[keep] * s, np.asarray(sample.classes)[keep].astype(np.int64) + 1


def render_views(models: dict, classes: list[str], seed: int, count: int, offset: int = 0):
    """`count` detection views of seed `seed` from view `offset` on: (image, boxes, labels) each."""
    from workbench.frontends.mhpe.scenes import MeshScenes

    scenes = MeshScenes(models, classes, seed=seed, config=DETECTION_SCENES)
    try:
        for sample in scenes.samples(count, offset):
            yield _scaled(sample)
    finally:
        scenes.release()


def _worker(models_path: str, classes: list[str], seed: int, count: int, offset: int, queue) -> None:
    from workbench.datasets.user_objects import load_model_set

    _, models = load_model_set(Path(models_path))
    for item in render_views(models, classes, seed, count, offset):
        queue.put(item)
    queue.put(None)


def _batches(cfg: DetectorTrainConfig, classes: list[str], epoch: int):
    """The epoch's images in batches, rendered by a worker process ahead of the training."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue(maxsize=4 * cfg.batch)
    p = ctx.Process(target=_worker, args=(cfg.models, classes, cfg.seed, cfg.images_per_epoch, epoch * cfg.images_per_epoch, q), daemon=True)
    p.start()
    batch: list = []
    try:
        while (item := q.get()) is not None:
            batch.append(item)
            if len(batch) == cfg.batch:
                yield batch
                batch = []
        if batch:
            yield batch
    finally:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()


def _tensors(batch):
    import torch

    imgs = [image_tensor(im) for im, _, _ in batch]
    targets = [{"boxes": torch.from_numpy(b).reshape(-1, 4), "labels": torch.from_numpy(lab)} for _, b, lab in batch]
    return imgs, targets


def _frozen_stem(model) -> None:
    """The pretrained backbone's first layers stay as ImageNet left them (and every backbone batch
    norm in eval mode): small batches would only add noise there, and the backward pass is shorter."""
    from torch import nn

    from workbench.frontends.detector.model import _Lite0Features

    bb = model.backbone
    if isinstance(bb, _Lite0Features):
        for m in (bb.stem, *bb.c4[:3]):
            for p in m.parameters():
                p.requires_grad_(False)
        for m in (bb.stem, bb.c4, bb.c5):
            for sub in m.modules():
                if isinstance(sub, nn.BatchNorm2d):
                    sub.eval()


def predict_views(model, views: list, classes: list[str]) -> list[tuple[list, list]]:
    """The model over held-out views, once: per view its detections (class, box, score) and its
    truth (class, box), what both the AP and the threshold's fit read."""
    import torch

    model.eval()
    out = []
    with torch.inference_mode():
        for img, boxes, labels in views:
            o = model([image_tensor(img)])[0]
            found = [(classes[int(c) - 1], tuple(map(float, b)), float(s)) for b, c, s in zip(o["boxes"], o["labels"], o["scores"])]
            out.append((found, [(classes[int(c) - 1], tuple(map(float, b))) for b, c in zip(boxes, labels)]))
    return out


def held_out_ap(predictions: list[tuple[list, list]]) -> dict:
    """AP, AP50, AP75 (pycocotools, the mean over the classes present) of `predict_views`' output."""
    from workbench.core.detection import coco_ap

    gts = [(i, c, b) for i, (_, truth) in enumerate(predictions) for c, b in truth]
    return coco_ap(gts, [(i, c, b, s) for i, (found, _) in enumerate(predictions) for c, b, s in found])


THRESHOLDS = (0.01, 0.02, 0.03, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)  # 0.01: the detector's own floor (model.score_thresh)


def fit_threshold(predictions: list[tuple[list, list]], beta: float = 1.0, thresholds: tuple[float, ...] = THRESHOLDS) -> tuple[float, list[dict]]:
    """The score threshold whose one-box-per-class choice (`best_per_class`) has the best F-beta
    (beta 1: F1; 2: a miss weighs as four false boxes) on views with truth (`predict_views`'
    output; a kept box is right where its class is in the view and IoU >= 0.5 with it), ties to
    the higher threshold, and the table of every threshold tried."""
    import torch
    from torchvision.ops import box_iou

    from workbench.core.detection import best_per_class

    truth = sum(len(t) for _, t in predictions)
    table = []
    for th in thresholds:
        tp = fp = 0
        for found, t in predictions:
            gt = dict(t)
            for c, b, _ in best_per_class(found, th):
                hit = c in gt and float(box_iou(torch.tensor([b]), torch.tensor([gt[c]]))[0, 0]) >= 0.5
                tp, fp = tp + hit, fp + (not hit)
        precision, recall = tp / max(1, tp + fp), tp / max(1, truth)
        f = (1 + beta**2) * precision * recall / max(1e-9, beta**2 * precision + recall)
        table.append({"threshold": th, "precision": precision, "recall": recall, f"f{beta:g}": f, "tp": tp, "fp": fp, "truth": truth})
    best = max(table, key=lambda r: (round(r[f"f{beta:g}"], 9), r["threshold"]))
    return best["threshold"], table


def run_predictions(folder: Path) -> list[tuple[list, list]]:
    """A finished run with detected boxes as `fit_threshold` reads views: per annotated frame its
    detections (class, box, score; detections.parquet, every one) and the dataset's boxes
    (annotations.parquet)."""
    import polars as pl

    from workbench.core.detection import box_rows
    from workbench.core.layout import RunFolder

    run = RunFolder(folder)
    if not run.detections.is_file() or not run.annotations.is_file():
        raise InputError(f"{folder}: no detections.parquet and annotations.parquet (a run with --boxes detector on annotated frames)")
    gts, dets = box_rows(pl.read_parquet(run.detections), pl.read_parquet(run.annotations))
    found: dict[int, list] = {}
    for f, o, b, score in dets:
        found.setdefault(f, []).append((o, b, score))
    truth: dict[int, list] = {}
    for f, o, b in gts:
        truth.setdefault(f, []).append((o, b))
    return [(found.get(f, []), truth[f]) for f in sorted(truth)]


def _epoch(model, opt, sched, cfg: DetectorTrainConfig, classes: list[str], epoch: int, steps: int, progress: bool) -> list[float]:
    """One epoch of freshly rendered views; its losses."""
    losses: list[float] = []
    model.train()
    _frozen_stem(model)
    for k, batch in enumerate(_batches(cfg, classes, epoch)):
        imgs, targets = _tensors(batch)
        loss = sum(model(imgs, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress and (k + 1) % 50 == 0:
            print(f"detector epoch {epoch + 1}/{cfg.epochs}: step {k + 1}/{steps}, loss {np.mean(losses[-50:]):.3f}", flush=True)
    return losses


def _checkpoint(out: Path, state: dict, history: list[dict]) -> None:
    """OUT/last.ckpt (tensors and plain values only) and OUT/history.json, each written whole."""
    import torch

    torch.save(state | {"history": json.dumps(history)}, out / "last.tmp")
    (out / "last.tmp").replace(out / "last.ckpt")
    (out / "history.json").write_text(json.dumps(history, indent=2))


def train_detector(cfg: DetectorTrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """The whole run; returns OUT/detector.pt."""
    import torch

    from workbench.datasets.user_objects import load_model_set
    from workbench.frontends.detector.model import DetectorConfig, build_detector, save_detector

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    classes, models = load_model_set(Path(cfg.models))
    dcfg = DetectorConfig(tuple(classes), cfg.backbone)
    torch.manual_seed(cfg.seed)
    model = build_detector(dcfg, pretrained=cfg.pretrained and not resume)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    steps_per_epoch = math.ceil(cfg.images_per_epoch / cfg.batch)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: min(1.0, (k + 1) / 200) * 0.5 * (1 + math.cos(math.pi * min(1.0, k / max(1, cfg.epochs * steps_per_epoch))))
    )
    history: list[dict] = []
    start = 0
    ckpt = out / "last.ckpt"
    if resume and ckpt.is_file():
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start, history = int(state["epoch"]), json.loads(state["history"])
    held = list(render_views(models, classes, cfg.eval_seed, cfg.eval_views)) if cfg.eval_views else []
    threshold, table = fit_threshold(predict_views(model, held, classes)) if held and start >= cfg.epochs else (None, [])
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        losses = _epoch(model, opt, sched, cfg, classes, epoch, steps_per_epoch, progress)
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "seconds": time.perf_counter() - t0, "images": cfg.images_per_epoch}
        predictions = predict_views(model, held, classes) if held else []
        if held:
            entry |= {f"held_out_{k}": v for k, v in held_out_ap(predictions).items() if k in ("ap", "ap50", "ap75")}
        history.append(entry)
        _checkpoint(out, {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch + 1}, history)
        if epoch + 1 == cfg.epochs and held:  # the last epoch: the threshold its boxes are kept at
            threshold, table = fit_threshold(predictions)
        save_detector(out / "detector.pt", model, dcfg, {"train_config": asdict(cfg), "history": history}, threshold, table)
        if progress:
            print(
                f"detector epoch {epoch + 1}/{cfg.epochs}: loss {entry['loss']:.3f}, {entry['seconds']:.0f} s"
                + (f", held-out AP {entry['held_out_ap']:.1f} / AP50 {entry['held_out_ap50']:.1f}" if held else ""),
                flush=True,
            )
    if start >= cfg.epochs and threshold is not None:  # a finished run resumed: its file written again with its threshold
        save_detector(out / "detector.pt", model, dcfg, {"train_config": asdict(cfg), "history": history}, threshold, table)
    if progress and threshold is not None:
        print(f"detector: boxes kept at score >= {threshold:g} (the best F1 on the held-out renders)", flush=True)
    return out / "detector.pt"
