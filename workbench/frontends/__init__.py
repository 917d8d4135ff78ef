"""Front ends by name: a front end is a callable `frontend(frame) -> list[PoseHypotheses]` with a
`name` and a `describe()` for summary.json. A `FrontendSpec` says how to build one
(`make(dataset, options, seed)`) and which options dataclass it takes (`workbench.options`: each
field declares its command-line flag); an extension registers one spec."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

from workbench.frontends.mhpe.options import MAX_HYPOTHESES, N_BOUNDS, NO_SHIPPED_MODEL, MhpeOptions
from workbench.frontends.simulated import SimulatorConfig
from workbench.options import option
from workbench.records import Frame, PoseHypotheses
from workbench.registry import Registry, lazy


class Frontend(Protocol):
    name: str

    def __call__(self, frame: Frame) -> list[PoseHypotheses]: ...

    def describe(self) -> dict | None:
        """What summary.json says of it (`frontend_model`: model, engine, ...); None: nothing. A front end
        that reads hypotheses from a file gives what it read and dropped as its "counts"
        (summary.json `hypotheses_file`)."""
        ...


@dataclass(frozen=True)
class FrontendSpec:
    make: Callable[[Any, Any, int], Frontend]  # (dataset, options, seed) -> front end; raise WorkbenchError for bad settings
    help: str = ""
    options: type | None = None  # its options dataclass (None: it takes none)
    needs_truth: bool = False  # builds its hypotheses from the ground-truth object poses (the simulator): refused where a dataset has none
    # (class names, options or None) -> its options for a dataset of these classes, with what it
    # chooses itself filled in (MHPE: the shipped model that knows them), or None where it knows
    # none of them; front ends with one are the default where they know the objects (registration order)
    default_for: Callable[[list[str] | None, Any], Any] | None = None
    no_default: str = ""  # what to do where it was asked for and default_for found nothing


HYPOTHESES_FILE = dict(
    type=Path,
    metavar="FILE",
    help="--frontend file: table (parquet/CSV) of frame, object, hypothesis, qw..qz, tx..tz[, weight]; --frontend bop: a BOP results CSV",
)


@dataclass
class FileOptions:
    hypotheses: Path | None = option(None, "--hypotheses", **HYPOTHESES_FILE)


@dataclass
class BopResultsOptions:
    hypotheses: Path | None = option(None, "--hypotheses", **HYPOTHESES_FILE)
    n: int = option(5, "-n", "--num-hypotheses", low=1, high=MAX_HYPOTHESES, bounds_text=N_BOUNDS, help="bop: keep the top N by score (default 5)")


FRONTENDS: Registry[FrontendSpec] = Registry("front end", "workbench.frontends")
FRONTENDS.register(
    "mhpe",
    FrontendSpec(
        lazy("workbench.frontends.mhpe.frontend", "make_mhpe_frontend"),
        "the MHPE network (--weights, or the shipped model on the built-in scene)",
        MhpeOptions,
        default_for=lazy("workbench.frontends.mhpe.options", "default_for"),
        no_default=NO_SHIPPED_MODEL,
    ),
)
FRONTENDS.register(
    "simulated",
    FrontendSpec(
        lazy("workbench.frontends.simulated", "make_simulated_frontend"),
        "the ambiguity simulator (hypotheses around the ground truth)",
        SimulatorConfig,
        needs_truth=True,
    ),
)
FRONTENDS.register(
    "file",
    FrontendSpec(
        lazy("workbench.frontends.file", "make_file_frontend"),
        "a table of hypotheses (--hypotheses FILE: parquet/CSV, e.g. a run's hypotheses.parquet)",
        FileOptions,
    ),
)
FRONTENDS.register(
    "bop",
    FrontendSpec(
        lazy("workbench.frontends.bop", "make_bop_frontend"),
        "a BOP results CSV (--hypotheses FILE: scene_id,im_id,obj_id,score,R,t,time)",
        BopResultsOptions,
    ),
)
FRONTENDS.register(
    "bag-hypotheses",
    FrontendSpec(
        lazy("workbench.frontends.bag", "make_bag_frontend"),
        "a bag's vision_msgs/Detection3DArray topic (--hypotheses-topic; every result of a detection is a hypothesis)",
    ),
)
