"""MHPE's run options and the shipped models: light (no torch), so a run spec and `--help` need
no network code."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from workbench.core.options import SpecError, option, switch
from workbench.frontends.mhpe.engine import ENGINES  # numpy only: no torch

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# The model that ships with the package: N = 5, the built-in scene's five shapes, RGB-D crops
# (how it was trained: README, "The shipped model").
SHIPPED_WEIGHTS = WEIGHTS_DIR / "mhpe-builtin.pt"
# The 21 YCB-Video objects, trained on renders of their meshes only (README, "The shipped models").
SHIPPED_YCBV_WEIGHTS = WEIGHTS_DIR / "mhpe-ycbv.pt"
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
        choices=ENGINES,
        help="mhpe: how to run the network (auto: the fastest that agrees with fp32, measured once per machine on the first frame; workbench/frontends/mhpe/engine.py)",
    )
    n: int | None = option(
        None, "-n", "--num-hypotheses", low=1, high=MAX_HYPOTHESES, bounds_text=N_BOUNDS, help="mhpe: the N the checkpoint must have"
    )


def shipped_for(class_names: list[str] | None) -> Path | None:
    """The shipped MHPE model whose classes hold these (None: the built-in scene's own shapes): the
    built-in shapes' (the built-in scene, or a root written from it), YCB-Video's (a YCB-Video root,
    a BOP root of its objects such as BOP's ycbv, whose models are registered onto the training
    meshes); else None."""
    from workbench.core.objects import BUILTIN_NAMES, YCBV_CLASSES

    if class_names is None:
        return SHIPPED_WEIGHTS
    if class_names and set(class_names) <= set(YCBV_CLASSES):
        return SHIPPED_YCBV_WEIGHTS
    if class_names and set(class_names) <= set(BUILTIN_NAMES):
        return SHIPPED_WEIGHTS
    return None


def default_for(class_names: list[str] | None, options: MhpeOptions | None) -> MhpeOptions | None:
    """MHPE's FrontendSpec.default_for: `options` (its defaults where None) with the shipped model
    that knows these classes where they name no weights; None where no shipped model does."""
    options = options or MhpeOptions()
    if options.weights is not None:
        return options
    model = shipped_for(class_names)
    if model is None:
        return None
    if not model.is_file():
        raise SpecError(f"the shipped MHPE model {model} is missing (a broken install?): reinstall, or pass --weights / --frontend simulated")
    return dataclasses.replace(options, weights=model)


NO_SHIPPED_MODEL = (
    "no shipped MHPE model knows this dataset's objects (the two ship for the built-in scene and YCB-Video's 21 objects): "
    "pass --weights CKPT trained on its classes (python -m workbench.train MODELS), or --frontend simulated"
)
