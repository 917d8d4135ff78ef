"""Front ends by name: a front end is a callable `frontend(frame) -> list[PoseHypotheses]` with a
`name` (and optionally `describe()` for summary.json and `counts` of what it dropped). A
`FrontendSpec.make(dataset, config)` builds it from the dataset and the run's `RunConfig`; an
extension registers one spec."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

from workbench.records import Frame, PoseHypotheses
from workbench.registry import Registry, lazy


class Frontend(Protocol):
    name: str

    def __call__(self, frame: Frame) -> list[PoseHypotheses]: ...


@dataclass(frozen=True)
class FrontendSpec:
    make: Callable[[Any, Any], Frontend]  # (dataset, RunConfig) -> front end; raise InputError/DatasetError for bad settings
    help: str = ""


FRONTENDS: Registry[FrontendSpec] = Registry("front end", "workbench.frontends")
FRONTENDS.register("mhpe", FrontendSpec(lazy("workbench.frontends.mhpe.frontend", "make_mhpe_frontend"),
                                        "the MHPE network (--weights, or the shipped model on the built-in scene)"))
FRONTENDS.register("simulated", FrontendSpec(lazy("workbench.frontends.simulated", "make_simulated_frontend"),
                                             "the ambiguity simulator (hypotheses around the ground truth)"))
FRONTENDS.register("file", FrontendSpec(lazy("workbench.frontends.file", "make_file_frontend"),
                                        "a table of hypotheses (--hypotheses FILE: parquet/CSV, e.g. a run's hypotheses.parquet)"))
FRONTENDS.register("bop", FrontendSpec(lazy("workbench.frontends.bop", "make_bop_frontend"),
                                       "a BOP results CSV (--hypotheses FILE: scene_id,im_id,obj_id,score,R,t,time)"))
