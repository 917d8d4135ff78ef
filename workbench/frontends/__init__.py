"""Front ends by name: a front end is a callable `frontend(frame) -> list[PoseHypotheses]` with a
`name` and a `describe()` for summary.json. A `FrontendSpec` says how to build one
(`make(dataset, options, seed)`) and which options dataclass it takes (`workbench.core.options`: each
field declares its command-line flag); an extension registers one spec. The built-ins register in `workbench.frontends.builtins`, imported
the first time the registry is read."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol

from workbench.core.options import Options
from workbench.core.records import Frame, PoseHypotheses
from workbench.core.registry import Registry

if TYPE_CHECKING:
    from workbench.datasets.base import Dataset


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
    make: Callable[[Dataset, Options | None, int], Frontend]  # (dataset, options, seed) -> front end; raise WorkbenchError for bad settings
    help: str = ""
    options: type | None = None  # its options dataclass (None: it takes none)
    needs_truth: bool = False  # builds its hypotheses from the ground-truth object poses (the simulator): refused where a dataset has none
    threaded: bool = False  # runs a team of threads of its own (a network): the tables' thread then keeps to one
    # (class names, options or None) -> its options for a dataset of these classes, with what it
    # chooses itself filled in (MHPE: the shipped model that knows them), or None where it knows
    # none of them; front ends with one are the default where they know the objects (registration order)
    default_for: Callable[[list[str] | None, Options | None], Options | None] | None = None
    no_default: str = ""  # what to do where it was asked for and default_for found nothing


FRONTENDS: Registry[FrontendSpec] = Registry("front end", "workbench.frontends", builtins=("workbench.frontends.builtins",))
