"""MHPE experiment: N = 5 vs N = 1 with the same budget (the shipped recipe: RGB-D crops,
ResNet-18), evaluated through the front end on held-out renders (scene stream 1001, never
trained on): per-object best-of-N ADD / ADD-S AUC at the scene-scaled 0.5 m, and how often each
branch wins. Also scores the shipped model the same way.

    .venv/bin/python benchmarks/mhpe.py [--epochs 6] [--samples-per-epoch 10000] [--eval-views 120]

Both models train on the same crop cache (that of checkpoints/shipped where it exists, else one
rendered here); checkpoints go to benchmarks/out/mhpe-n{N}/ (not in git).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
AMBIGUOUS = ("mug", "can", "clamp")
EVAL_STREAM = 1001  # not the training stream (7) nor the per-epoch held-out stream (1000)


def held_out(weights: Path, views: int) -> dict:
    """Best-of-N ADD / ADD-S per object of a model on `views` held-out renders, through the front end."""
    from workbench.core.geometry import make_pose
    from workbench.core.metrics import add_error, adds_error, auc
    from workbench.frontends.mhpe.data import RandomScenes, frame_of_sample
    from workbench.frontends.mhpe.frontend import MHPEFrontend

    src = RandomScenes(EVAL_STREAM)
    fe = MHPEFrontend(weights, src.intrinsics)
    rows = []
    for s in src.samples(views):
        frame = frame_of_sample(s)
        hyps = {h.object: h for h in fe(frame)}
        for i, name in enumerate(s.names):
            gt, pts = make_pose(s.R[i], s.t[i]), src.models[name].points
            add = [add_error(T, gt, pts) for T in hyps[name].poses]
            adds = [adds_error(T, gt, pts) for T in hyps[name].poses]
            w = hyps[name].weights_or_equal()
            rows.append((name, min(add), min(adds), int(np.argmin(add)), float(add[int(np.argmax(w))])))
    th = 0.5
    names = np.array([r[0] for r in rows])
    res = {"per_object": {}, "branch_wins": np.bincount([r[3] for r in rows], minlength=fe.model.config.n_hypotheses).tolist()}
    for obj in sorted(set(names)) + ["All"]:
        m = names == obj if obj != "All" else np.ones(len(rows), bool)
        sel = [r for r, k in zip(rows, m) if k]
        res["per_object"][obj] = {
            "add_auc": auc([r[1] for r in sel], th),
            "adds_auc": auc([r[2] for r in sel], th),
            "top_weight_add_auc": auc([r[4] for r in sel], th),
            "median_best_add_m": float(np.median([r[1] for r in sel])),
            "count": len(sel),
        }
    return res


def main() -> None:
    from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS
    from workbench.train import TrainConfig, train

    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--samples-per-epoch", type=int, default=10000)
    ap.add_argument("--eval-views", type=int, default=120)
    ap.add_argument("--cache-from", type=Path, default=ROOT / "checkpoints" / "shipped", help="a training folder whose crop cache to reuse")
    ap.add_argument("--cache-views", type=int, default=16000)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    report = {
        "machine": machine(),
        "epochs": args.epochs,
        "samples_per_epoch": args.samples_per_epoch,
        "eval_stream": EVAL_STREAM,
        "threshold_m": 0.5,
        "models": {},
    }
    if SHIPPED_WEIGHTS.is_file():
        report["models"]["shipped"] = held_out(SHIPPED_WEIGHTS, args.eval_views)
    for n in (5, 1):
        out = OUT / f"mhpe-n{n}"
        out.mkdir(parents=True, exist_ok=True)
        src_cache = args.cache_from / "cache"
        if src_cache.is_dir() and not (out / "cache").exists():
            (out / "cache").symlink_to(src_cache.resolve())
        cfg = TrainConfig(
            "synthetic",
            str(out),
            n,
            args.epochs,
            args.samples_per_epoch,
            64,
            5e-4,
            "cosine",
            seed=7,
            trunk="resnet18",
            depth=True,
            cache_views=args.cache_views,
            eval_views=0,
            loss_scale="diameter",
        )
        t0 = time.perf_counter()
        train(cfg, resume=False, progress=False)
        res = held_out(out / "model.pt", args.eval_views)
        res["train_minutes"] = (time.perf_counter() - t0) / 60
        report["models"][f"n{n}"] = res
    for key, res in report["models"].items():
        print(f"{key}: held-out branch wins {res['branch_wins']}" + (f", trained {res['train_minutes']:.1f} min" if "train_minutes" in res else ""))
        for obj, v in res["per_object"].items():
            print(
                f"  {obj:<6} best ADD AUC {v['add_auc']:5.1f}  ADD-S AUC {v['adds_auc']:5.1f}  top-weight ADD AUC {v['top_weight_add_auc']:5.1f}  median best ADD {v['median_best_add_m']:.3f} m  ({v['count']})"
            )
    d = {o: report["models"]["n5"]["per_object"][o]["add_auc"] - report["models"]["n1"]["per_object"][o]["add_auc"] for o in AMBIGUOUS}
    report["gain_ambiguous_add_auc"] = d
    print("best-of-5 minus N = 1, ADD AUC at 0.5 m, same budget:", {k: round(v, 1) for k, v in d.items()})
    (OUT / "mhpe.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
