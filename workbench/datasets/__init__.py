"""Dataset readers, each yielding Frames (or SkippedFrame records for unusable frames)."""

from __future__ import annotations

from pathlib import Path

from workbench.datasets.base import Dataset, DatasetError, OdometryNoise


def open_dataset(
    spec: str,
    *,
    video: str | None = None,
    trajectory: Path | None = None,
    odometry: Path | None = None,
    frames: int | None = None,
    seed: int = 0,
    models: Path | None = None,
    images: bool = True,
) -> Dataset:
    """`synthetic` (the built-in scene) or the path of a YCB-Video root. images=False skips
    rendering / reading images (back-end benchmarks)."""
    if spec == "synthetic":
        from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

        cfg = SyntheticConfig(seed=seed, models_dir=models, render=images)
        if frames is not None:
            cfg.frames = frames
        return SyntheticDataset(cfg)
    from workbench.datasets.ycbv import YcbvDataset, is_ycbv_root

    root = Path(spec)
    if not root.exists():
        raise DatasetError(f"{spec}: no such dataset (give 'synthetic' or the path of a YCB-Video root)")
    if not is_ycbv_root(root):
        raise DatasetError(f"{spec}: not a dataset: expected 'synthetic' or a YCB-Video root with data/ and classes.txt")
    return YcbvDataset(root, video, trajectory=trajectory, odometry=odometry, frames=frames, load_images=images)


__all__ = ["Dataset", "DatasetError", "OdometryNoise", "open_dataset"]
