"""`python -m workbench.train --uncertainty MODEL`: teach a trained MHPE model its own uncertainty.

The pose branches, the trunk and the weight branch stay exactly as they are (frozen); what is
added, all fitted on renders the pose network never saw (a crop cache of another seed):
1. the uncertainty branch (six sigmas per hypothesis, `workbench.core.uncertainty`'s frame), trained
   by the Gaussian negative log-likelihood of the winner's error (the hypothesis nearest the
   truth by ADD, ADD-S for the symmetric classes; its error to the nearest symmetric equivalent);
2. the weight combination: the network's weight and the depth image's agreement / free-space
   violation (`depth_consistency`, scored on the crop's depth) combined by a conditional-logit
   fit of which hypothesis is best (`fit_weight_combination`), and the network's weight alone
   re-tempered for frames without depth;
3. where the models have a print, the same combinations with the appearance score
   (`workbench.verify.appearance`, scored on the crop's colours), and the margin by which a
   look-alike twin's score must beat its hypothesis's to replace it (`fit_twin_margin`).
Everything is frozen before the head, so the network runs once over the crops: its shared
features, hypotheses and depth scores are kept in OUT/features-*.npz (a --resume reads them back),
and the head then trains in seconds an epoch. OUT/last.ckpt after every epoch, as `train` does.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.core.geometry import make_pose, pose_from_quat
from workbench.core.uncertainty import DepthCheck, depth_consistency, error_vector, fit_weight_combination, masked_axes, surface_samples

DEPTH_CHECK_VERSION = 2  # features files scored by another version of the depth check are re-scored (the network's pass is kept)
APPEARANCE_CHECK_VERSION = 1  # the same for the appearance check
MAX_TWINS = 8  # a can's turns (`twin_transforms`' default); a box has 4


@dataclass
class CropSet:
    """One crop cache run through the frozen network, with its truth and depth scores."""

    h: np.ndarray  # (S, 512) shared features
    poses: np.ndarray  # (S, N, 4, 4) hypotheses, camera frame
    weights: np.ndarray  # (S, N) the network's softmax weights
    depth: np.ndarray  # (S, N, 3) agree / hidden / violate fractions on the crop's depth
    cls: np.ndarray  # (S,)
    best: np.ndarray  # (S,) the hypothesis nearest the truth (ADD, ADD-S for symmetric classes)
    errors: np.ndarray  # (S, 6) the best one's error vector
    masked: np.ndarray  # (S, 6) bool: components not learned (rotation about a continuous axis)
    best_error_m: np.ndarray  # (S,) its ADD(-S)
    depth_version: np.ndarray = field(default_factory=lambda: np.array(DEPTH_CHECK_VERSION))  # the depth check that scored `depth`
    # the appearance check on the crop's colours (`score_appearance`): each hypothesis's twins
    # (`twin_transforms`, padded to MAX_TWINS, identity first) scored, and their ADD(-S) to the truth
    twin_scores: np.ndarray | None = None  # (S, N, MAX_TWINS) NCC, NaN where not scored / no such twin
    twin_errors: np.ndarray | None = None  # (S, N, MAX_TWINS) metres
    appearance_version: np.ndarray = field(default_factory=lambda: np.array(0))

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **{k: v for k, v in self.__dict__.items() if v is not None})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "CropSet":
        with np.load(path) as z:
            got = {k: z[k] for k in cls.__dataclass_fields__ if k in z.files}
        return cls(**{"depth_version": np.array(1), **got})  # files before the version was kept: the first depth check


def run_frozen(model, cache: dict, models: dict, classes: list[str], progress: bool, batch: int = 128) -> CropSet:
    """The frozen network over every crop of `cache`: features, hypotheses, weights, depth scores."""
    import torch
    from tqdm import tqdm

    from workbench.core.metrics import hypothesis_errors, nearest_tree
    from workbench.frontends.mhpe.data import crop_batch

    model.eval()
    n = model.config.n_hypotheses
    S = len(cache["cls"])
    parts: dict[str, list] = {k: [] for k in ("h", "poses", "weights", "best", "errors", "masked", "best_error_m")}
    trees = {c: nearest_tree(models[c].points) for c in classes}  # one per model, as the run's tables keep them
    bar = tqdm(total=S, desc="frozen network over the crops", unit="crop", disable=not progress, dynamic_ncols=True, mininterval=5)
    for i in range(0, S, batch):
        idx = np.arange(i, min(i + batch, S))
        rgb, depth, box, size, cls, K, R, t = crop_batch(cache, idx, "cpu")
        with torch.inference_mode():
            x, z_box = model.crop_input(rgb, depth, cls)
            feat = model.trunk(x).flatten(1)
            h = model.shared(torch.cat([feat, model.geometry(box, size, cls, K)], dim=1))
            q, tr, logits, _ = model.decode(model.rot(h), model.trans(h), model.extras(h), box, cls, K, z_box)
            w = torch.softmax(logits, dim=1) if logits is not None else torch.full((len(idx), n), 1.0 / n)
        q, tr = q.double().numpy(), tr.double().numpy()
        for r in range(len(idx)):
            name = classes[int(cls[r])]
            m = models[name]
            poses = np.stack([pose_from_quat(q[r, j], tr[r, j]) for j in range(n)])
            T_gt = make_pose(R[r].double().numpy(), t[r].double().numpy())
            add, adds = hypothesis_errors(poses, T_gt, m.points, trees[name])
            errs = adds if m.symmetry.adds else add
            b = int(np.argmin(errs))
            parts["poses"].append(poses)
            parts["best"].append(b)
            parts["errors"].append(error_vector(poses[b], T_gt, m.symmetry))
            parts["masked"].append(np.concatenate([masked_axes(m.symmetry), np.zeros(3, bool)]))
            parts["best_error_m"].append(float(errs[b]))
        parts["h"].append(h.float().numpy())
        parts["weights"].append(w.double().numpy())
        bar.update(len(idx))
    bar.close()
    out = {k: (np.concatenate(v) if k in ("h", "weights") else np.stack(v) if k != "best" else np.array(v)) for k, v in parts.items()}
    crops = CropSet(cls=np.asarray(cache["cls"]).astype(np.int64), depth=np.zeros((S, n, 3)), **out)
    score_depth(crops, cache, models, classes)
    return crops


def pixel_maps(cache: dict) -> list[tuple[float, float, float]]:
    """Each cached crop's map from its frame's pixels: (x0, y0, scale), crop pixel = (frame pixel - x0) x scale."""
    import torch

    from workbench.frontends.mhpe.model import crop_boxes

    boxes = crop_boxes(torch.from_numpy(np.asarray(cache["box"], dtype=np.float32))).numpy()
    size = cache["depth_mm"].shape[-1]
    return [(x0, y0, size / max(x1 - x0, 1e-6)) for x0, y0, x1, _ in boxes.tolist()]


def score_depth(crops: CropSet, cache: dict, models: dict, classes: list[str]) -> None:
    """Every hypothesis of a crop set against its crop's depth (`depth_consistency` through the
    crop's pixel map), with the depth check of this version."""
    check = DepthCheck()
    surface = {c: surface_samples(models[c]) for c in classes}
    for r, pixel_map in enumerate(pixel_maps(cache)):
        name = classes[int(crops.cls[r])]
        pts, nrm = surface[name]
        d = cache["depth_mm"][r].astype(np.float64) / 1000.0
        crops.depth[r] = depth_consistency(
            pts, crops.poses[r], d, tuple(cache["K"][r].tolist()), models[name].diameter, check, pixel_map, normals_o=nrm
        )
    crops.depth_version = np.array(DEPTH_CHECK_VERSION)


def score_appearance(crops: CropSet, cache: dict, models: dict, classes: list[str], progress: bool = False) -> None:
    """Every hypothesis and its look-alike twins against its crop's colours (the appearance check
    of `workbench.verify`, through the crop's pixel map), with each twin's ADD(-S) to the truth:
    what the weight combination and the twins' margin are fitted on."""
    from tqdm import tqdm

    from workbench.core.metrics import hypothesis_errors, nearest_tree
    from workbench.core.records import CameraIntrinsics
    from workbench.verify.appearance import appearance_scores, coloured_surface, twin_transforms

    S, N = crops.weights.shape
    crops.twin_scores = np.full((S, N, MAX_TWINS), np.nan)
    crops.twin_errors = np.full((S, N, MAX_TWINS), np.nan)
    surfaces = {c: coloured_surface(models[c], 1000) for c in classes}
    twins = {c: twin_transforms(models[c])[:MAX_TWINS] for c in classes}
    trees = {c: nearest_tree(models[c].points) for c in classes}
    maps = pixel_maps(cache)
    size = cache["rgb"].shape[1]
    for r in tqdm(range(S), desc="appearance check over the crops", unit="crop", disable=not progress, dynamic_ncols=True, mininterval=5):
        name = classes[int(crops.cls[r])]
        surf, tw, m = surfaces[name], twins[name], models[name]
        T = len(tw)
        poses = (crops.poses[r][:, None] @ tw[None]).reshape(-1, 4, 4)
        x0, y0, sc = maps[r]
        fx, fy, cx, cy = cache["K"][r].tolist()
        K = CameraIntrinsics(fx * sc, fy * sc, (cx - x0) * sc, (cy - y0) * sc, size, size)
        if surf is not None:
            d = cache["depth_mm"][r].astype(np.float64) / 1000.0
            crops.twin_scores[r, :, :T] = appearance_scores(surf, poses, cache["rgb"][r], d, K)[0].reshape(N, T)
        T_gt = make_pose(np.asarray(cache["R"][r], np.float64), np.asarray(cache["t"][r], np.float64))
        add, adds = hypothesis_errors(poses, T_gt, m.points, trees[name])
        crops.twin_errors[r, :, :T] = (adds if m.symmetry.adds else add).reshape(N, T)
    crops.appearance_version = np.array(APPEARANCE_CHECK_VERSION)


def nll(sig, errors, masked):
    """Gaussian negative log-likelihood (per set, constants dropped) of errors (S, 6) under
    sigmas (S, 6), the masked components left out."""
    import torch

    z = (errors / sig) ** 2
    terms = torch.log(sig) + 0.5 * z
    return torch.where(masked, torch.zeros_like(terms), terms).sum(dim=1).mean()


def head_sigmas(model, h, cls, best):
    """The uncertainty branch's sigmas (S, 6) of each set's best hypothesis from features h."""
    import torch

    sig = model.sigmas(model.uncertainty(h), cls)
    return sig[torch.arange(len(best)), best]


@dataclass
class UncertaintyConfig:
    epochs: int = 60
    batch: int = 256
    lr: float = 1e-3
    seed: int = 0


def _head_epoch(model, opt, tensors: list, order: np.ndarray, batch: int) -> float:
    """One pass over the training crops in `order`; the mean NLL."""
    import torch

    losses = []
    model.uncertainty.train()
    for i in range(0, len(order), batch):
        b = torch.from_numpy(order[i : i + batch])
        h, c, best, e, m = (x[b] for x in tensors)
        loss = nll(head_sigmas(model, h, c, best), e, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.uncertainty.eval()
    return float(np.mean(losses))


def train_head(model, train: CropSet, held: CropSet, cfg: UncertaintyConfig, out: Path, resume: bool, progress: bool) -> list[dict]:
    """The uncertainty branch by the NLL of the best hypothesis's error; OUT/last.ckpt every epoch.
    The last tenth of the training crops (whole shards of views: no view on both sides) stops it
    early: the head kept is the epoch's whose NLL there was lowest (OUT/best.ckpt)."""
    import torch

    from workbench.frontends.mhpe.model import load_checkpoint, save_checkpoint

    torch.manual_seed(cfg.seed)
    ckpt, best_ckpt = out / "last.ckpt", out / "best.ckpt"
    history: list[dict] = []
    start = 0
    opt = torch.optim.Adam(model.uncertainty.parameters(), lr=cfg.lr, weight_decay=1e-4)
    if resume and ckpt.is_file():
        saved, state = load_checkpoint(ckpt)
        model.load_state_dict(saved.state_dict())
        opt.load_state_dict(state["optimizer"])
        start, history = state["epoch"], state["train_config"].get("history", [])
    split = int(len(train.cls) * 0.9)
    arrays = [torch.from_numpy(a) for a in (train.h, train.cls, train.best, train.errors.astype(np.float32), train.masked)]
    tensors = [a[:split] for a in arrays]
    val_t = [a[split:] for a in arrays]
    held_t = [torch.from_numpy(a) for a in (held.h, held.cls, held.best, held.errors.astype(np.float32), held.masked)]
    rng = np.random.default_rng([cfg.seed, 31])
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        train_loss = _head_epoch(model, opt, tensors, rng.permutation(split), cfg.batch)
        with torch.no_grad():
            val_loss = nll(head_sigmas(model, *val_t[:2], val_t[2]), *val_t[3:]).item()
            held_loss = nll(head_sigmas(model, *held_t[:2], held_t[2]), *held_t[3:]).item()
        history.append(
            {
                "epoch": epoch + 1,
                "nll": train_loss,
                "validation_nll": val_loss,
                "held_out_nll": held_loss,
                "seconds": time.perf_counter() - t0,
            }
        )
        if val_loss <= min(h["validation_nll"] for h in history):
            save_checkpoint(best_ckpt, model, None, None, epoch + 1, {"uncertainty": cfg.__dict__})
        save_checkpoint(ckpt, model, opt, None, epoch + 1, {"uncertainty": cfg.__dict__, "history": history})
        if progress and (epoch + 1) % 10 == 0 or epoch + 1 == cfg.epochs:
            print(
                f"uncertainty epoch {epoch + 1}/{cfg.epochs}: NLL {history[-1]['nll']:.3f}, validation {val_loss:.3f}, held-out {held_loss:.3f}",
                flush=True,
            )
    if best_ckpt.is_file():
        model.load_state_dict(load_checkpoint(best_ckpt)[0].state_dict())
    return history


def predicted_sigmas(model, s: CropSet) -> np.ndarray:
    """(S, N, 6) sigmas of every hypothesis of a crop set."""
    import torch

    with torch.no_grad():
        return model.sigmas(model.uncertainty(torch.from_numpy(s.h)), torch.from_numpy(s.cls)).double().numpy()


def calibration_report(model, held: CropSet, cal: dict, fixed_sigmas: np.ndarray) -> dict:
    """Held-out renders: the weights as a forecast of the best and the sigmas' coverage, beside
    the network's raw weights and the fixed covariance."""
    from workbench.core.uncertainty import combine_weights, coverage, reliability

    sig = predicted_sigmas(model, held)[np.arange(len(held.best)), held.best]
    sig = np.where(held.masked, 1.0, sig)
    report = {
        "crops": int(len(held.best)),
        "weights_network": reliability(held.weights, held.best),
        "weights_combined": reliability(combine_weights(held.weights, held.depth, cal["weights"]), held.best),
        "weights_without_depth": reliability(combine_weights(held.weights, None, cal["weights_without_depth"]), held.best),
        "coverage_learned": coverage(held.errors, sig, held.masked),
        "coverage_fixed": coverage(held.errors, fixed_sigmas[held.cls], held.masked),
    }
    if "twin_margin" in cal:  # against the best after the twins' choice
        app, _, best = with_twins(held, cal["twin_margin"])
        report["weights_with_appearance"] = reliability(combine_weights(held.weights, held.depth, cal["weights_with_appearance"], app), best)
        report["weights_appearance_without_depth"] = reliability(
            combine_weights(held.weights, None, cal["weights_appearance_without_depth"], app), best
        )
    return report


def _crop_sets(
    model, dataset: str, out: Path, which: tuple, models: dict, classes: list[str], render_workers: int, progress: bool
) -> dict[str, CropSet]:
    """Each (name, seed, views, jitter) crop cache run through the frozen network, kept in
    OUT/features-NAME-seedS.npz (re-scored where the depth check changed since)."""
    from workbench.frontends.mhpe.data import build_crop_cache

    meshes = None if dataset == "synthetic" else Path(dataset)
    crop = model.config.crop_size
    sets = {}
    for name, s, v, jitter in which:
        path = out / f"features-{name}-seed{s}.npz"
        loaded = CropSet.load(path) if path.is_file() else None
        fresh = loaded is not None and int(loaded.depth_version) == DEPTH_CHECK_VERSION
        if fresh and int(loaded.appearance_version) == APPEARANCE_CHECK_VERSION:
            sets[name] = loaded
            continue
        cache = build_crop_cache(out / "cache" / f"{name}-seed{s}", s, v, crop, jitter, render_workers, progress, meshes)
        if loaded is None:
            loaded = run_frozen(model, cache, models, classes, progress)
        elif not fresh:  # the network's pass is still right: only a check changed
            score_depth(loaded, cache, models, classes)
        if int(loaded.appearance_version) != APPEARANCE_CHECK_VERSION:
            score_appearance(loaded, cache, models, classes, progress)
        loaded.save(path)
        sets[name] = loaded
    return sets


MARGINS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)


def with_twins(crops: CropSet, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each crop's hypotheses with the twin its print prefers where it does by more than `margin`
    (`workbench.verify.appearance.twin_rule`, as a run chooses): their appearance scores (S, N), ADD(-S)
    (S, N) and the best one (S,)."""
    from workbench.verify.appearance import twin_rule

    sc, err = crops.twin_scores, crops.twin_errors
    chosen = twin_rule(sc, margin)[..., None]
    e = np.take_along_axis(err, chosen, 2)[..., 0]
    return np.take_along_axis(sc, chosen, 2)[..., 0], e, np.nanargmin(e, axis=1)


def fit_twin_margin(crops: CropSet) -> float:
    """The margin (of MARGINS) whose twin choices leave the best hypothesis nearest the truth on average."""
    return min(MARGINS, key=lambda m: float(np.nanmin(with_twins(crops, m)[1], axis=1).mean()))


def fit_combinations(tr: CropSet) -> dict:
    """Every weight combination of a weights file, fitted on the training crops: the network's
    weight with the depth check and without, each with and without the appearance score, and the
    twins' margin (the best hypothesis after the twins' choice is what the appearance ones fit)."""
    out: dict = {
        "weights": fit_weight_combination(tr.weights, tr.depth, tr.best),
        "weights_without_depth": fit_weight_combination(tr.weights, None, tr.best),
    }
    if tr.twin_scores is None or not np.isfinite(tr.twin_scores).any():  # no model with a print: nothing to fit
        return out
    margin = fit_twin_margin(tr)
    app, _, best = with_twins(tr, margin)
    return out | {
        "weights_with_appearance": fit_weight_combination(tr.weights, tr.depth, best, appearance=app),
        "weights_appearance_without_depth": fit_weight_combination(tr.weights, None, best, appearance=app),
        "twin_margin": float(margin),
    }


def _with_uncertainty_branch(base: Path):
    """The model of `base` with a new uncertainty branch, everything else frozen; and base's checkpoint state."""
    from workbench.frontends.mhpe.model import MHPENet, load_checkpoint

    frozen, state = load_checkpoint(base)
    model = MHPENet(frozen.config.__class__(**{**frozen.config.to_dict(), "uncertainty": True}))
    missing = model.load_state_dict(frozen.state_dict(), strict=False)
    if any(not k.startswith("uncertainty.") for k in missing.missing_keys):
        raise ValueError(f"{base}: weights do not fit the model with an uncertainty branch ({missing.missing_keys[:3]})")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    for p in model.uncertainty.parameters():
        p.requires_grad_(True)
    return model, state


def train_uncertainty(
    base: Path,
    dataset: str,
    out: Path,
    views: int,
    eval_views: int,
    seed: int,
    eval_seed: int,
    cfg: UncertaintyConfig,
    resume: bool,
    progress: bool,
    export: Path | None,
    render_workers: int = 1,
) -> Path:
    """The whole `--uncertainty` run; returns the weights file written."""
    import torch

    from workbench.backend.params import NoiseParams
    from workbench.frontends.mhpe.model import export_weights, read_model_file

    out.mkdir(parents=True, exist_ok=True)
    model, state = _with_uncertainty_branch(base)
    config, classes = model.config, model.config.classes
    models = _class_models(dataset, classes)
    sets = _crop_sets(
        model, dataset, out, (("train", seed, views, 0.05), ("heldout", eval_seed, eval_views, 0.0)), models, classes, render_workers, progress
    )
    history = train_head(model, sets["train"], sets["heldout"], cfg, out, resume, progress)
    # weights: fitted on the training crops, reported on the held-out ones
    cal = fit_combinations(sets["train"])
    noise = NoiseParams()
    fixed = np.array([noise.fixed_sigmas(d) for d in config.diameters])
    report = calibration_report(model, sets["heldout"], cal, fixed)
    (out / "calibration.json").write_text(json.dumps({"coefficients": cal, "held_out": report}, indent=2))
    provenance = dict(read_model_file(base).get("provenance", {}))
    provenance["uncertainty"] = {
        "base": base.name,
        "dataset": dataset,
        "views": views,
        "seed": seed,
        "eval_seed": eval_seed,
        "eval_views": eval_views,
        "history": history,
        "held_out": {k: v for k, v in report.items()},
    }
    target = export or out / "model.pt"
    pts = state.get("class_points")
    export_weights(
        target,
        model,
        provenance,
        class_points=pts if isinstance(pts, torch.Tensor) else None,
        calibration=cal,
    )
    return target


def _class_models(dataset: str, classes: list[str]) -> dict:
    """The models of the classes (points, diameters, symmetry) the crops were rendered from."""
    if dataset == "synthetic":
        from workbench.frontends.mhpe.data import RandomScenes

        return RandomScenes(0).models
    from workbench.datasets.user_objects import load_model_set

    _, models = load_model_set(Path(dataset))
    missing = [c for c in classes if c not in models]
    if missing:
        raise ValueError(f"{dataset}: no models for the network's classes {missing[:3]}")
    return models
