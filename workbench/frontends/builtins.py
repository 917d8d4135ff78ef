"""The built-in front ends' registry entries and the options of those that read a file: light
(listing them imports no torch); each `make` imports its front end when a run builds it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from workbench.core.options import option
from workbench.core.registry import lazy
from workbench.frontends import FRONTENDS, FrontendSpec
from workbench.frontends.mhpe.options import MAX_HYPOTHESES, N_BOUNDS, NO_SHIPPED_MODEL, MhpeOptions
from workbench.frontends.simulated import SimulatorConfig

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


FRONTENDS.register(
    "mhpe",
    FrontendSpec(
        lazy("workbench.frontends.mhpe.frontend", "make_mhpe_frontend"),
        "the MHPE network (--weights, or the shipped model on the built-in scene)",
        MhpeOptions,
        default_for=lazy("workbench.frontends.mhpe.options", "default_for"),
        no_default=NO_SHIPPED_MODEL,
        threaded=True,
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
