"""The training curve of an MHPE run: loss and held-out best-of-N ADD per epoch.

.venv/bin/python benchmarks/plot_training.py checkpoints/shipped [--out benchmarks/mhpe_training_curve.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path, help="a training folder (holds history.json)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "mhpe_training_curve.png")
    a = ap.parse_args()
    hist = json.loads((a.run / "history.json").read_text())
    ep = [h["epoch"] for h in hist]
    seen = [sum(h2.get("crops_per_second", 0) * h2["seconds"] for h2 in hist[: i + 1]) / 1000 for i in range(len(hist))]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(ep, [h["loss"] for h in hist], "o-", label="train: WTA ADD / diameter")
    if "weight_loss" in hist[0]:
        ax1.plot(ep, [h["weight_loss"] for h in hist], "s--", label="train: weight branch cross-entropy")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("loss")
    ax1.set_yscale("log")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ho = [h.get("held_out") for h in hist]
    if all(ho):
        th = ho[0]["threshold_m"]
        ax2.plot(ep, [h["add_auc"] for h in ho], "o-", label=f"best-of-N ADD AUC ({th:g} m)")
        ax2.plot(ep, [h["adds_auc"] for h in ho], "o-", label=f"best-of-N ADD-S AUC ({th:g} m)")
        ax2.plot(ep, [h["n1_branch_add_auc"] for h in ho], "^--", label="best single branch ADD AUC")
        ax2.set_ylabel("held-out AUC (0-100)")
        ax2b = ax2.twinx()
        ax2b.plot(ep, [100 * h["median_best_add_m"] for h in ho], "k:", label="median best ADD (cm)")
        ax2b.set_ylabel("median best ADD (cm)")
        ax2b.legend(loc="center right")
        ax2.legend(loc="lower right")
    ax2.set_xlabel("epoch")
    ax2.grid(alpha=0.3)
    fig.suptitle(f"MHPE training, {a.run.name}: {seen[-1]:.0f}k crops in {sum(h['seconds'] for h in hist) / 60:.0f} min")
    fig.tight_layout()
    fig.savefig(a.out, dpi=90)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
