"""The typed run spec: everything one run needs, checked in one place before any work.

    from workbench.spec import RunSpec, DatasetSpec, OutputSpec
    from workbench.pipeline import run
    result = run(RunSpec(DatasetSpec("synthetic"), frontend="simulated", output=OutputSpec.none()))

A spec holds the dataset spec, the chosen front end with its own options dataclass (declared by
its `FrontendSpec`), the back ends with theirs (declared by each `BackendSpec`), the smoother and
ICP settings, and where the outputs go. `process` builds one from its command line, `batch` one
per video; tests and benchmarks build them directly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.backend.params import Isam2Params, NoiseParams
from workbench.datasets import DATASETS, Dataset, DatasetOptions, detect_format, format_options
from workbench.errors import WorkbenchError
from workbench.frontends import FRONTENDS
from workbench.options import SpecError, check_options, option, switch
from workbench.refine import IcpParams

MAX_SYNTHETIC_FRAMES = 1_000_000  # the built-in scene keeps its whole trajectory in memory (~130 MB at this length)


@dataclass
class DatasetSpec:
    """Which dataset, opened how: `source` is 'synthetic' or a dataset root."""

    source: str = "synthetic"
    format: str | None = option(None, "--format", help="dataset format (default: recognised from DATASET)")
    options: DatasetOptions = field(default_factory=DatasetOptions)
    format_options: Any = None  # the format's own options dataclass (DatasetFormat.options); None: its defaults
    rgbd_odometry: bool = option(
        True,
        "--no-rgbd-odometry",
        switch=True,
        help="without --odometry, do not estimate odometry from the RGB-D frames (open3d): record the frames only",
    )

    @property
    def is_builtin(self) -> bool:
        return self.source == "synthetic" and self.format in (None, "synthetic")

    def format_name(self) -> str:
        """The named format, or the one that recognises the source (DatasetError where none does)."""
        return self.format or detect_format(self.source)

    def own_options(self) -> Any:
        """The format's own options: those given, or its declared defaults."""
        return format_options(self.format_name(), self.format_options)


@dataclass
class OutputSpec:
    """Where a run writes. `OutputSpec.quiet(out, name)`: the run folder without recording, plots or
    progress bar; `OutputSpec.none()`: no folder at all (the RunResult holds the summary and the back
    ends: notebooks, tests, benchmarks)."""

    out: Path | None = option(Path("recordings"), "--out", help="parent folder of the run folder (default recordings/)", type=Path)
    name: str | None = option(
        None,
        "--name",
        help="run folder name (default: derived from the dataset and seed); one run per folder: a folder another run is writing is refused (exit 2)",
    )
    record: bool = option(True, "--no-record", switch=True, help="do not write recording.rrd")
    plots: bool = option(True, "--no-plots", switch=True, help="do not draw the plots")
    tables: bool = True
    progress: bool = True
    recording_path: Path | None = None  # default: OUT/NAME/recording.rrd (Rerun's --save)
    connect_url: str | None = None  # also stream to a viewer ("" = the default address)
    serve: bool = False  # also serve the recording over gRPC (Rerun's --serve)
    serve_bind: str = option(
        "127.0.0.1",
        "--serve-bind",
        metavar="ADDR",
        help="--serve: the address the recording's gRPC server listens on (default 127.0.0.1, this machine only; "
        "0.0.0.0 lets anyone who can reach the machine stream the recording, with no authentication)",
    )
    record_in_process: bool = False  # log in this process (no writer process: no kill safety; tests)
    trajectory_every: int = 10  # log the whole optimised trajectory every this many frames

    @classmethod
    def quiet(cls, out: Path = Path("recordings"), name: str | None = None, **kw: Any) -> "OutputSpec":
        return cls(out=out, name=name, record=False, plots=False, progress=False, **kw)

    @classmethod
    def none(cls) -> "OutputSpec":
        return cls(out=None, record=False, plots=False, tables=False, progress=False)


@dataclass
class IcpOptions:
    icp: bool = switch("--icp", help="refine every hypothesis against the depth image (open3d ICP) before the back ends")


@dataclass
class RunSpec:
    dataset: DatasetSpec | Dataset = field(default_factory=DatasetSpec)  # or a Dataset already open (tests: degraded readers)
    # a name in FRONTENDS, or a front end object (your own, in a notebook); None: MHPE where a shipped
    # model knows the objects, else the simulator
    frontend: Any = None
    frontend_options: Any = None  # that front end's options dataclass; None: its defaults
    backends: tuple[str, ...] | None = None  # names in BACKENDS; None: the default ones
    backend_options: dict[str, Any] = field(default_factory=dict)  # back end -> its options dataclass (missing: defaults)
    isam2: Isam2Params = field(default_factory=Isam2Params)  # how every iSAM2-based back end smooths (the hybrid one has its own)
    noise: NoiseParams = field(default_factory=NoiseParams)  # the observations' and the odometry's noise, every back end's
    icp: IcpParams | None = None  # ICP's settings, or None: no ICP
    seed: int = 0
    output: OutputSpec = field(default_factory=OutputSpec)


def frontend_options(spec: RunSpec) -> Any:
    """The chosen front end's options (its declared defaults where the spec gives none)."""
    if not isinstance(spec.frontend, str):
        return spec.frontend_options  # a front end object: built already
    cls = FRONTENDS.get(spec.frontend).options
    if spec.frontend_options is None:
        return cls() if cls is not None else None
    if cls is not None and not isinstance(spec.frontend_options, cls):
        raise SpecError(f"front end {spec.frontend}: options must be a {cls.__name__}, not {type(spec.frontend_options).__name__}")
    return spec.frontend_options


def backend_options(spec: RunSpec, name: str) -> Any:
    from workbench.backend import BACKENDS

    cls = BACKENDS.get(name).options
    given = spec.backend_options.get(name)
    return given if given is not None else (cls() if cls is not None else None)


def default_frontend(dataset: DatasetSpec | Dataset) -> tuple[str, str | None]:
    """MHPE where a shipped model knows the dataset's objects, else the simulator with a one-line note saying why."""
    name, note, _ = _default_frontend(dataset)
    return name, note


def _default_frontend(dataset: DatasetSpec | Dataset) -> tuple[str, str | None, Path | None]:
    """default_frontend's choice and the shipped model it found (None for the simulator)."""
    from workbench.frontends.mhpe.options import shipped_model

    own = _format_frontend(dataset)
    if own is not None:
        return own, f"front end: {own}, the dataset's own hypotheses (--frontend NAME for another)", None
    model = shipped_model(dataset)
    if model is not None:
        return "mhpe", None, model
    what = "the built-in scene with --models" if isinstance(dataset, DatasetSpec) and dataset.is_builtin else "this dataset"
    return (
        "simulated",
        (
            f"front end: the ambiguity simulator, since no shipped MHPE model knows the objects of {what} "
            "(train one with python -m workbench.train MODELS and pass --weights, or say --frontend simulated to silence this)"
        ),
        None,
    )


def _format_frontend(dataset: DatasetSpec | Dataset) -> str | None:
    """The front end the dataset's format names for it (DatasetFormat.default_frontend; an open
    dataset's `default_frontend`), e.g. a bag's Detection3DArray topic; None: none."""
    if not isinstance(dataset, DatasetSpec):
        return dataset.default_frontend
    try:
        hook = DATASETS.get(dataset.format_name()).default_frontend
        return hook(dataset.source, dataset.own_options()) if hook is not None else None
    except WorkbenchError:  # not a dataset of a known format: opening it says so
        return None


def choose_frontend(spec: RunSpec) -> tuple[RunSpec, str | None]:
    """The spec with its front end named (`default_frontend` where it names none) and MHPE's shipped
    model filled in where it gives no weights; the note of the default choice, if any."""
    from workbench.frontends.mhpe.options import shipped_model

    note = model = None
    if spec.frontend is None:
        name, note, model = _default_frontend(spec.dataset)
        spec = dataclasses.replace(spec, frontend=name)
    if spec.frontend == "mhpe" and (spec.frontend_options is None or spec.frontend_options.weights is None):
        spec = _with_shipped(spec, model or shipped_model(spec.dataset))  # the default's own look, where it made one
    return spec, note


def _with_shipped(spec: RunSpec, model: Path | None) -> RunSpec:
    from workbench.frontends.mhpe.options import MhpeOptions

    if model is None:
        raise SpecError(
            "no shipped MHPE model knows this dataset's objects (the two ship for the built-in scene and YCB-Video's 21 objects): "
            "pass --weights CKPT trained on its classes (python -m workbench.train MODELS), or --frontend simulated"
        )
    if not model.is_file():
        raise SpecError(f"the shipped MHPE model {model} is missing (a broken install?): reinstall, or pass --weights / --frontend simulated")
    opts = spec.frontend_options or MhpeOptions()
    return dataclasses.replace(spec, frontend_options=dataclasses.replace(opts, weights=model))


def validate(spec: RunSpec) -> None:
    """Every check that needs no data, before any work: names, each plug-in's options, combinations."""
    from workbench.backend import BACKENDS

    if spec.frontend is None:
        raise SpecError("no front end chosen (workbench.spec.choose_frontend names the default one)")
    if isinstance(spec.frontend, str):
        FRONTENDS.get(spec.frontend)  # unknown names list the known ones
    for name in spec.backends or ():
        BACKENDS.get(name)
    unknown = set(spec.backend_options) - set(backends_of(spec))
    if unknown:
        raise SpecError(f"options for back ends that do not run: {', '.join(sorted(unknown))}")
    fe = frontend_options(spec)
    if fe is not None:
        check_options(fe)
    for name in backends_of(spec):
        opts = backend_options(spec, name)
        if opts is not None:
            check_options(opts)
    check_options(spec.isam2)
    check_options(spec.noise)
    if spec.icp is not None:
        check_options(spec.icp)
    if spec.isam2.smoother == "fixed-lag" and "hybrid" in backends_of(spec):
        raise SpecError("--smoother fixed-lag: the hybrid back end has its own smoother (GTSAM's HybridSmoother); run it without --smoother")
    if isinstance(spec.dataset, DatasetSpec):
        _check_dataset(spec.dataset)


def _check_dataset(ds: DatasetSpec) -> None:
    frames = ds.options.frames
    if frames is not None:
        if frames < 2:
            raise SpecError(f"--frames {frames}: a run needs at least 2 frames")
        if ds.is_builtin and frames > MAX_SYNTHETIC_FRAMES:
            raise SpecError(f"--frames {frames}: the built-in scene runs at most {MAX_SYNTHETIC_FRAMES:,} frames")
    if ds.format is not None:
        DATASETS.get(ds.format)
    if ds.format_options is not None:  # defaults need no check; a missing dataset is said after the output folder's checks
        check_options(ds.own_options())


def backends_of(spec: RunSpec) -> tuple[str, ...]:
    from workbench.backend import default_backends

    return tuple(spec.backends) if spec.backends else default_backends()


def options_record(spec: RunSpec) -> dict:
    """What a run was asked to do, as plain JSON (summary.json `options`): its front end and back
    ends with their options, the smoother, ICP, the seed. `workbench.compare` labels runs by it."""

    def plain(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, Path):
            return str(obj)
        if isinstance(obj, (list, tuple)):
            return [plain(v) for v in obj]
        return obj

    name = spec.frontend if isinstance(spec.frontend, str) else getattr(spec.frontend, "name", type(spec.frontend).__name__)
    return {
        "frontend": name,
        "frontend_options": plain(frontend_options(spec)),
        "backends": list(backends_of(spec)),
        "backend_options": {n: plain(backend_options(spec, n)) for n in backends_of(spec)},
        "isam2": plain(spec.isam2),
        "noise": plain(spec.noise),
        "icp": plain(spec.icp),
        "seed": spec.seed,
    }
