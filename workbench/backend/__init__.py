"""Back ends by name. The built-ins are registered by `workbench.backend.builtins` (no gtsam until one is built); an
extension registers a `BackendSpec` whose `make` builds a `Backend` (`workbench.backend.base`)
from a `BackendContext`: a strategy on iSAM2 (`strategies.strategy_backend`), or its own solver."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from workbench.backend.base import Backend, FinalChoice
from workbench.backend.params import BackendParams
from workbench.core import entities as E
from workbench.core.options import Options
from workbench.core.records import ObjectModel
from workbench.core.registry import Registry

if TYPE_CHECKING:
    from workbench.backend.archive import ObservationArchive


@dataclass
class BackendContext:
    """What every back end is built from."""

    models: dict[str, ObjectModel]
    odometry_sigmas: np.ndarray  # (6,) per-frame odometry sigmas: rotation (rad) x3, translation (m) x3
    params: BackendParams  # each back end reads its own part
    seed: int = 0
    options: Options | None = None  # the back end's own options dataclass (BackendSpec.options: e.g. its null component), None: its defaults
    archive: ObservationArchive | None = None  # where a back end retires observations (a run's folder), None: in memory


@dataclass(frozen=True)
class BackendSpec:
    make: Callable[[BackendContext], Backend]
    color: tuple[int, int, int]  # its colour in the recording and the plots
    default: bool = True  # run unless --backend says otherwise
    help: str = ""
    options: type | None = None  # its options dataclass (workbench.core.options), None: it takes none
    needs_truth: bool = False  # chooses by the ground-truth object poses (the oracle): left out where a dataset has none
    on_isam2: bool = True  # solved by the run's iSAM2 (full or fixed-lag, --smoother); False: it has its own smoother


BACKENDS: Registry[BackendSpec] = Registry("back end", "workbench.backends", builtins=("workbench.backend.builtins",))


def default_backends() -> tuple[str, ...]:
    return tuple(n for n, s in BACKENDS.items() if s.default)


# ground truth in cyan: visible on the viewer's dark and light backgrounds, apart from every back end
TRAJECTORY_COLORS = {E.GROUND_TRUTH: (0, 205, 215), E.ODOMETRY_INPUT: (170, 170, 170)}


def color_of(name: str) -> tuple[int, int, int]:
    """A back end's (or the ground truth's) colour in the recording and the plots."""
    if name in TRAJECTORY_COLORS:
        return TRAJECTORY_COLORS[name]
    if name in BACKENDS:
        return BACKENDS.get(name).color
    import zlib

    h = zlib.crc32(name.encode())  # an unregistered name: a stable colour of its own
    return (h & 0xFF, (h >> 8) & 0xFF, (h >> 16) & 0xFF)


__all__ = [
    "BACKENDS",
    "Backend",
    "BackendContext",
    "BackendParams",
    "BackendSpec",
    "FinalChoice",
    "TRAJECTORY_COLORS",
    "color_of",
    "default_backends",
]
