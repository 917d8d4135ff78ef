"""Dataset formats, each yielding Frames (or SkippedFrame records for unusable frames).

`DATASETS` maps a format name to how it is recognised and opened; `open_dataset` picks the first
format that recognises the spec (or the one named). A new format: a module with a Dataset class
(see `workbench.datasets.base.Dataset`) and one `DATASETS.register(...)` line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from workbench.datasets.base import Dataset, DatasetError, OdometryNoise
from workbench.options import option
from workbench.registry import Registry, lazy


@dataclass
class DatasetOptions:
    """What a run asks of a dataset; each format uses what applies to it."""

    video: str | None = option(None, "--video", help="YCB-Video video id, e.g. 0050")
    scene: int | None = option(None, "--scene", type=int, help="BOP scene id, e.g. 48")
    split: str = option("test", "--split", help="BOP split folder (default test)")
    trajectory: Path | None = option(None, "--trajectory", type=Path, help="ground-truth camera trajectory (TUM) to run the video's whole length")
    odometry: Path | None = option(None, "--odometry", type=Path, help="odometry trajectory (TUM, one pose per frame), e.g. ORB-SLAM3's")
    frames: int | None = option(None, "--frames", type=int, help="number of frames (synthetic default 300)")
    seed: int = 0  # the built-in scene's; a run sets it to the run's seed
    models: Path | None = option(None, "--models", type=Path, help="synthetic: use these YCB-Video models instead of the built-in shapes")
    images: bool = option(True, "--no-images", switch=True, help="do not render / read images (faster; back ends only)")


@dataclass(frozen=True)
class DatasetFormat:
    detect: Callable[[str], bool]  # does this spec (a name or a path) belong to the format?
    open: Callable[[str, DatasetOptions], Dataset]
    help: str = ""


DATASETS: Registry[DatasetFormat] = Registry("dataset format", "workbench.datasets")


def open_dataset(spec: str, options: DatasetOptions | None = None, *, format: str | None = None, **kw) -> Dataset:
    """Open `spec` with the named format, or the first registered format that recognises it.
    Options come as a DatasetOptions or as its fields (`open_dataset(root, video="0050")`)."""
    opts = options or DatasetOptions(**kw)
    if format is not None:
        return DATASETS.get(format).open(spec, opts)
    for _, fmt in DATASETS.items():
        if fmt.detect(spec):
            return fmt.open(spec, opts)
    if spec != "synthetic" and not Path(spec).exists():
        raise DatasetError(f"{spec}: no such dataset (give 'synthetic' or the path of a dataset root)")
    known = "; ".join(f"{n}: {f.help}" for n, f in DATASETS.items())
    raise DatasetError(f"{spec}: not a dataset of a known format ({known})")


def _is_path(check: str, attr: str) -> Callable[[str], bool]:
    def detect(spec: str) -> bool:
        p = Path(spec)
        return p.is_dir() and lazy(check, attr)(p)

    return detect


DATASETS.register("synthetic", DatasetFormat(lambda s: s == "synthetic", lazy("workbench.datasets.synthetic", "open_synthetic"),
                                             "the built-in scene ('synthetic')"))
DATASETS.register("ycbv", DatasetFormat(_is_path("workbench.datasets.ycbv", "is_ycbv_root"), lazy("workbench.datasets.ycbv", "open_ycbv"),
                                        "a YCB-Video root with data/ and classes.txt (--video)"))
DATASETS.register("bop", DatasetFormat(_is_path("workbench.datasets.bop.dataset", "is_bop_root"), lazy("workbench.datasets.bop.dataset", "open_bop"),
                                       "a BOP dataset root with camera.json and a split folder (--scene, --split)"))

__all__ = ["DATASETS", "Dataset", "DatasetError", "DatasetFormat", "DatasetOptions", "OdometryNoise", "open_dataset"]
