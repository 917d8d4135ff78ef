"""MHPE's run options and the shipped models: light (no torch), so a run spec and `--help` need
no network code."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.errors import WorkbenchError
from workbench.options import option, switch

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# The model that ships with the package: N = 5, the built-in scene's five shapes, RGB-D crops
# (how it was trained: README, "The shipped model").
SHIPPED_WEIGHTS = WEIGHTS_DIR / "mhpe-builtin.pt"
# The 21 YCB-Video objects, trained on renders of their meshes only (README, "The shipped models").
SHIPPED_YCBV_WEIGHTS = WEIGHTS_DIR / "mhpe-ycbv.pt"
ENGINE_CHOICES = ("auto", "eager-fp32", "eager-bf16", "onnxruntime")
MAX_HYPOTHESES = 64  # a max-mixture of more components per observation costs more than it can tell
N_BOUNDS = f"the number of hypotheses per object must be 1 to {MAX_HYPOTHESES}"


@dataclass
class MhpeOptions:
    weights: Path | None = option(
        None, "--weights", type=Path, help="MHPE checkpoint or weights file (python -m workbench.train); implies --frontend mhpe"
    )
    equal_weights: bool = switch("--equal-weights", help="mhpe: give every hypothesis the same weight (ignore the learned weight branch)")
    engine: str = option(
        "auto",
        "--mhpe-engine",
        choices=ENGINE_CHOICES,
        help="mhpe: how to run the network (auto: the fastest that agrees with fp32, measured once per machine on the first frame)",
    )
    n: int | None = option(
        None, "-n", "--num-hypotheses", low=1, high=MAX_HYPOTHESES, bounds_text=N_BOUNDS, help="mhpe: the N the checkpoint must have"
    )


def shipped_model(dataset: Any) -> Path | None:
    """The shipped MHPE model whose classes hold the dataset's objects: the built-in shapes' (the
    built-in scene, or a root written from it), YCB-Video's (a YCB-Video root, a BOP root of its
    objects such as BOP's ycbv, whose models are registered onto the training meshes); else None.
    `dataset`: a `workbench.spec.DatasetSpec`, or a Dataset already open."""
    from workbench.objects import BUILTIN_NAMES, YCBV_CLASSES

    names = _class_names(dataset)
    if names is None:
        return SHIPPED_WEIGHTS
    if names and set(names) <= set(YCBV_CLASSES):
        return SHIPPED_YCBV_WEIGHTS
    if names and set(names) <= set(BUILTIN_NAMES):
        return SHIPPED_WEIGHTS
    return None


def _class_names(dataset: Any) -> list[str] | None:
    """The dataset's class names (None: the built-in scene's own shapes), read without opening it
    (its format's `class_names`)."""
    from workbench.datasets import DATASETS
    from workbench.spec import DatasetSpec

    if not isinstance(dataset, DatasetSpec):
        return list(dataset.models)
    if dataset.is_builtin:
        return None if dataset.own_options().models is None else []
    try:  # an unreadable class list, or no dataset at all, is reported when the dataset is opened
        fmt = DATASETS.get(dataset.format_name())
        return fmt.class_names(dataset.source, dataset.own_options()) if fmt.class_names is not None else []
    except WorkbenchError:
        return []
