"""MHPE experiment: N = 5 vs N = 1 with the same budget on the built-in scene, evaluated on
held-out renders (other seeds): per-object ADD / ADD-S AUC of the best of N, and how many
branches ever win (hypothesis diversity).

    .venv/bin/python benchmarks/mhpe.py [--minutes 20] [--threads 1]

Each model trains for the same number of steps (chosen so one run fits --minutes on this CPU);
checkpoints go to benchmarks/out/mhpe-n{N}/ (not in git). The AUC is reported at PoseCNN's
0.1 m and at 0.5 m, its equivalent in the x5-scaled built-in scene.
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
from workbench.train import TrainConfig, train  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
AMBIGUOUS = ("mug", "can", "clamp")


def held_out_errors(ckpt: Path, n_samples: int, seed: int = 1000):
    import torch

    from workbench.frontends.mhpe.data import RandomScenes
    from workbench.frontends.mhpe.loss import hypothesis_errors
    from workbench.frontends.mhpe.model import load_checkpoint
    from workbench.train import class_tensors, collate

    model, _ = load_checkpoint(ckpt)
    model.eval()
    src = RandomScenes(seed)
    points, sym, _ = class_tensors(src.models, src.classes, 1000, seed)
    add, adds, names = [], [], []
    with torch.inference_mode():
        for s in src.samples(n_samples):
            imgs, boxes, bidx, cls, K, R, t, pts, _ = collate([s], src.classes, points, sym, "cpu")
            q, tr = model(imgs, boxes, bidx, cls, K)
            add.append(hypothesis_errors(q, tr, R, t, pts).numpy())
            adds.append(hypothesis_errors(q, tr, R, t, pts, torch.ones(len(cls), dtype=torch.bool)).numpy())
            names += s.names
    return np.concatenate(add), np.concatenate(adds), names


def main() -> None:
    from workbench.metrics import auc

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=360, help="training steps per model (same for both)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--eval-samples", type=int, default=120)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    epochs = 6
    spe = args.steps * args.batch // epochs
    report = {"machine": machine(), "steps": args.steps, "batch": args.batch, "lr": args.lr, "epochs": epochs, "samples_per_epoch": spe, "models": {}}
    for n in (5, 1):
        cfg = TrainConfig("synthetic", str(OUT / f"mhpe-n{n}"), n, epochs, spe, args.batch, args.lr, seed=0, threads=args.threads)
        t0 = time.perf_counter()
        ckpt = train(cfg, resume=False, progress=False)
        minutes = (time.perf_counter() - t0) / 60
        add, adds, names = held_out_errors(ckpt, args.eval_samples)
        names = np.array(names)
        res = {"train_minutes": minutes, "per_object": {}, "branch_wins_held_out": np.bincount(add.argmin(1), minlength=n).tolist()}
        for obj in sorted(set(names)) + ["All"]:
            m = names == obj if obj != "All" else np.ones(len(names), bool)
            res["per_object"][obj] = {
                f"add_auc_{th}": auc(add[m].min(1), th) for th in (0.1, 0.5)
            } | {f"adds_auc_{th}": auc(adds[m].min(1), th) for th in (0.1, 0.5)} | {"mean_best_add_m": float(add[m].min(1).mean()), "count": int(m.sum())}
        report["models"][n] = res
        print(f"N = {n}: trained {minutes:.1f} min; held-out branch wins {res['branch_wins_held_out']}")
        for obj, v in res["per_object"].items():
            print(f"  {obj:<6} best-of-{n} ADD AUC {v['add_auc_0.1']:5.1f} (0.1 m) {v['add_auc_0.5']:5.1f} (0.5 m); ADD-S AUC {v['adds_auc_0.1']:5.1f} / {v['adds_auc_0.5']:5.1f}; mean best ADD {v['mean_best_add_m']:.3f} m")
    d = {o: report["models"][5]["per_object"][o]["add_auc_0.5"] - report["models"][1]["per_object"][o]["add_auc_0.5"] for o in AMBIGUOUS if o in report["models"][5]["per_object"]}
    report["gain_ambiguous_add_auc_0.5"] = d
    print("best-of-5 minus N=1, ADD AUC at 0.5 m, ambiguous objects:", {k: round(v, 1) for k, v in d.items()})
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "mhpe.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
