"""Dataset formats, each yielding Frames (or SkippedFrame records for unusable frames).

`DATASETS` maps a format name to how it is recognised and opened; `open_dataset` picks the first
format that recognises the spec (or the one named). A new format: a module with a Dataset class
(see `workbench.datasets.base.Dataset`), a dataclass of its own options (fields made with
`workbench.core.options.option`, so they appear on the command line), and one `DATASETS.register(...)` line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from workbench.core.options import option, switch
from workbench.core.registry import Registry, lazy
from workbench.datasets.bag import BagOptions  # light: rosbags is imported when a bag is opened
from workbench.datasets.base import Dataset, DatasetError, OdometryNoise
from workbench.datasets.tum_rgbd import TumRgbdOptions  # light: its reader's heavy imports wait for a sequence


@dataclass
class DatasetOptions:
    """What a run asks of any dataset. A format's own options (the YCB-Video video, the BOP scene, ...)
    are its own dataclass, `DatasetFormat.options`."""

    frames: int | None = option(None, "--frames", type=int, help="number of frames (synthetic default 300)")
    seed: int = 0  # the built-in scene's; a run sets it to the run's seed
    images: bool = option(True, "--no-images", switch=True, help="do not render / read images (faster; back ends only)")


@dataclass
class SyntheticOptions:
    models: Path | None = option(None, "--models", type=Path, help="synthetic: use these YCB-Video models instead of the built-in shapes")


@dataclass
class CameraPathOptions:
    """Trajectory files for a dataset whose frames have no camera path of their own to run along."""

    trajectory: Path | None = option(None, "--trajectory", type=Path, help="ground-truth camera trajectory (TUM) to run the video's whole length")
    odometry: Path | None = option(None, "--odometry", type=Path, help="odometry trajectory (TUM, one pose per frame), e.g. ORB-SLAM3's")


@dataclass
class YcbvOptions(CameraPathOptions):
    video: str | None = option(None, "--video", help="YCB-Video video id, e.g. 0050")
    render_objects: bool = switch(
        "--render-objects",
        help="ycbv: render the root's object meshes along --trajectory with its --odometry "
        "(a semi-real sequence: real camera path and odometry, rendered RGB-D; MHPE its default front end)",
    )


@dataclass
class BopOptions(CameraPathOptions):
    scene: int | None = option(None, "--scene", type=int, help="BOP scene id, e.g. 48")
    split: str = option("test", "--split", help="BOP split folder (default test)")


@dataclass(frozen=True)
class DatasetFormat:
    detect: Callable[[str], bool]  # does this spec (a name or a path) belong to the format?
    open: Callable[[str, DatasetOptions, Any], Dataset]  # (spec, the common options, the format's own options or None)
    help: str = ""
    options: type | None = None  # the format's own options dataclass (its fields declare their flags)
    # (spec, its own options) -> the front end this dataset brings its own hypotheses for (a bag's
    # Detection3DArray topic: "bag-hypotheses"), or None: the run's usual default (workbench.run.spec)
    default_frontend: Callable[[str, Any], str | None] | None = None
    # (spec, its own options) -> its class names, read without opening it (which shipped MHPE model
    # knows them); None: unknown (the simulator's default)
    class_names: Callable[[str, Any], list[str]] | None = None


DATASETS: Registry[DatasetFormat] = Registry("dataset format", "workbench.datasets")


def detect_format(spec: str) -> str:
    """The name of the first registered format that recognises `spec`; DatasetError saying why none does."""
    for name, fmt in DATASETS.items():
        if fmt.detect(spec):
            return name
    if spec != "synthetic" and not Path(spec).exists():
        raise DatasetError(f"{spec}: no such dataset (give 'synthetic' or the path of a dataset root)")
    known = "; ".join(f"{n}: {f.help}" for n, f in DATASETS.items())
    raise DatasetError(f"{spec}: not a dataset of a known format ({known})")


def format_options(format: str, given: Any = None, **kw: Any) -> Any:
    """The format's own options: `given` (checked to be of its class), or its defaults with the fields in `kw`."""
    cls = DATASETS.get(format).options
    if given is not None:
        if cls is None or not isinstance(given, cls):
            raise DatasetError(f"dataset format {format}: its options are {cls.__name__ if cls else 'none'}, not a {type(given).__name__}")
        return dataclasses.replace(given, **kw) if kw else given
    if cls is None:
        if kw:
            raise DatasetError(f"dataset format {format} takes no options ({', '.join(kw)} given)")
        return None
    unknown = set(kw) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise DatasetError(f"dataset format {format} has no option {', '.join(sorted(unknown))} (its options: {cls.__name__})")
    return cls(**kw)


def open_dataset(spec: str, options: DatasetOptions | None = None, *, format: str | None = None, format_options: Any = None, **kw) -> Dataset:
    """Open `spec` with the named format, or the first registered format that recognises it.
    Options come as dataclasses or as their fields (`open_dataset(root, video="0050", frames=20)`):
    DatasetOptions' fields for any format, the rest the format's own."""
    name = format or detect_format(spec)
    common = {f.name for f in dataclasses.fields(DatasetOptions)}
    opts = options or DatasetOptions(**{k: v for k, v in kw.items() if k in common})
    own = _format_options(name, format_options, **{k: v for k, v in kw.items() if k not in common})
    return DATASETS.get(name).open(spec, opts, own)


_format_options = format_options  # open_dataset's keyword of the same name hides the function


def _own_models(spec: str, own: Any) -> list[str]:
    """The class names of a recording's --models (a bag, a TUM sequence)."""
    return [] if own.models is None else lazy("workbench.datasets.user_objects", "model_set_names")(own.models)


def _is_path(check: str, attr: str) -> Callable[[str], bool]:
    def detect(spec: str) -> bool:
        p = Path(spec)
        return p.is_dir() and lazy(check, attr)(p)

    return detect


DATASETS.register(
    "synthetic",
    DatasetFormat(
        lambda s: s == "synthetic", lazy("workbench.datasets.synthetic", "open_synthetic"), "the built-in scene ('synthetic')", SyntheticOptions
    ),
)


def _open_ycbv(spec: str, opts, own) -> Dataset:
    if own.render_objects:  # the semi-real sequence along the video's camera path
        return lazy("workbench.datasets.semireal", "open_semireal")(spec, opts, own)
    return lazy("workbench.datasets.ycbv", "open_ycbv")(spec, opts, own)


DATASETS.register(
    "ycbv",
    DatasetFormat(
        _is_path("workbench.datasets.ycbv", "is_ycbv_root"),
        _open_ycbv,
        "a YCB-Video root with data/ and classes.txt (--video)",
        YcbvOptions,
        class_names=lambda s, own: lazy("workbench.datasets.ycbv", "root_classes")(Path(s)),
    ),
)
DATASETS.register(
    "bop",
    DatasetFormat(
        _is_path("workbench.datasets.bop.dataset", "is_bop_root"),
        lazy("workbench.datasets.bop.dataset", "open_bop"),
        "a BOP dataset root with camera.json and a split folder (--scene, --split)",
        BopOptions,
        class_names=lambda s, own: lazy("workbench.datasets.bop.dataset", "bop_class_names")(Path(s)),
    ),
)
DATASETS.register(
    "tum-rgbd",
    DatasetFormat(
        _is_path("workbench.datasets.tum_rgbd", "is_tum_rgbd_root"),
        lazy("workbench.datasets.tum_rgbd", "open_tum_rgbd"),
        "a TUM RGB-D sequence folder with rgb.txt and depth.txt (--intrinsics, --models, --boxes, --odometry)",
        TumRgbdOptions,
        class_names=_own_models,
    ),
)
DATASETS.register(
    "bag",
    DatasetFormat(
        lazy("workbench.datasets.bag", "is_bag"),
        lazy("workbench.datasets.bag", "open_bag"),
        "a ROS 1 .bag, an .mcap, or a ROS 2 bag folder (--color-topic, --depth-topic, ...; --list-topics)",
        BagOptions,
        lazy("workbench.datasets.bag", "bag_default_frontend"),
        _own_models,
    ),
)

__all__ = [
    "DATASETS",
    "BagOptions",
    "BopOptions",
    "Dataset",
    "DatasetError",
    "DatasetFormat",
    "DatasetOptions",
    "OdometryNoise",
    "SyntheticOptions",
    "YcbvOptions",
    "detect_format",
    "format_options",
    "open_dataset",
]
