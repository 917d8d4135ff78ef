"""The paper's figures for a run: running camera errors (Fig. 6), landmark error over time (Fig. 8),
top view of trajectories and objects (Fig. 7). Matplotlib, headless."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def color(name: str):
    from workbench.backend import color_of

    return tuple(c / 255 for c in color_of(name))


def running_errors(path: Path, frames: np.ndarray, series: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """series: backend -> (running mean rotation error deg, running mean translation error m)."""
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    # The first camera is anchored at the ground truth (error 0): left out of the log-scale plot.
    for name, (rot, trans) in series.items():
        a.plot(frames[1:], rot[1:], label=name, color=color(name))
        b.plot(frames[1:], trans[1:], label=name, color=color(name))
    a.set_ylabel("rotation error, running mean (deg)")
    b.set_ylabel("translation error, running mean (m)")
    b.set_xlabel("frame")
    for ax in (a, b):
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    a.legend(fontsize=8)
    _save(fig, path)


def landmark_errors(path: Path, frames: np.ndarray, series: dict[str, np.ndarray]) -> None:
    """series: backend -> mean landmark translation error (m) of the online estimate per frame."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, err in series.items():
        ax.plot(frames, err, label=name, color=color(name))
    ax.set_xlabel("frame")
    ax.set_ylabel("mean landmark translation error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def top_view(
    path: Path, trajectories: dict[str, np.ndarray], objects_gt: dict[str, np.ndarray], objects_est: dict[str, dict[str, np.ndarray]]
) -> None:
    """trajectories: name -> (N, 3) positions (include 'ground_truth'); objects: name -> T_wo."""
    gt = trajectories.get("ground_truth", next(iter(trajectories.values())))
    # The two axes along which the ground-truth path spreads most form the "top" view.
    axes = np.sort(np.argsort(np.ptp(gt, axis=0))[::-1][:2])
    fig, ax = plt.subplots(figsize=(7, 7))
    for name, p in trajectories.items():
        ax.plot(p[:, axes[0]], p[:, axes[1]], label=name, color=color(name), lw=2.2 if name == "ground_truth" else 1.2)
    for name, T in objects_gt.items():
        ax.scatter(T[axes[0], 3], T[axes[1], 3], marker="*", s=120, color="k")
        ax.annotate(name, (T[axes[0], 3], T[axes[1], 3]), fontsize=7)
    for backend, objs in objects_est.items():
        for T in objs.values():
            ax.scatter(T[axes[0], 3], T[axes[1], 3], marker="o", s=18, color=color(backend))
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[axes[0]] + " (m)")
    ax.set_ylabel("xyz"[axes[1]] + " (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def ambiguity(path: Path, series, threshold: float, backend: str) -> None:
    """The by-class report's figure: one row per class over the frames, the ADD(-S) of the best,
    the kept (`backend`'s final branch) and the top-weight hypothesis (series: workbench.analysis.ambiguity)."""
    classes = series["object"].unique(maintain_order=True).to_list()
    fig, axes = plt.subplots(len(classes), 1, figsize=(9, 1.6 + 1.3 * len(classes)), sharex=True, squeeze=False)
    lines = (
        ("best_add_s_m", "best of N", (0.1, 0.6, 0.2)),
        ("kept_add_s_m", f"kept ({backend})", color(backend)),
        ("top_add_s_m", "top weight", (0.55, 0.55, 0.55)),
    )
    for ax, name in zip(axes[:, 0], classes):
        part = series.filter(series["object"] == name)
        for col, label, c in lines:
            ax.plot(part["frame"], part[col], ".-" if part.height < 60 else "-", label=label, color=c, lw=1.0, ms=3)
        ax.axhline(threshold, ls="--", lw=0.8, color="k")
        ax.set_yscale("log")
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[0, 0].set_title(f"ADD(-S) (m, log) per class; dashed: close ({threshold:g} m)", fontsize=9)
    axes[-1, 0].set_xlabel("frame")
    _save(fig, path)


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
