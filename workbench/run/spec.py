"""The typed run spec: everything one run needs, checked in one place before any work.

    from workbench.run.spec import RunSpec, DatasetSpec, OutputSpec
    from workbench.run.pipeline import run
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

from workbench.backend import BACKENDS, default_backends
from workbench.backend.params import Isam2Params, NoiseParams
from workbench.core.detection import DetectorParams
from workbench.core.errors import WorkbenchError
from workbench.core.options import Options, SpecError, check_options, option, switch
from workbench.datasets import DATASETS, Dataset, DatasetOptions, detect_format, format_options
from workbench.frontends import FRONTENDS, Frontend
from workbench.run.refine import IcpParams
from workbench.verify.stage import VerifyParams

MAX_SYNTHETIC_FRAMES = 1_000_000  # the built-in scene keeps its whole trajectory in memory (~130 MB at this length)


@dataclass
class DatasetSpec:
    """Which dataset, opened how: `source` is 'synthetic' or a dataset root."""

    source: str = "synthetic"
    format: str | None = option(None, "--format", help="dataset format (default: recognised from DATASET)")
    options: DatasetOptions = field(default_factory=DatasetOptions)
    format_options: Options | None = None  # the format's own options dataclass (DatasetFormat.options); None: its defaults
    rgbd_odometry: bool = option(
        True,
        "--no-rgbd-odometry",
        switch=True,
        help="without --odometry, do not estimate odometry from the RGB-D frames (open3d): record the frames only",
    )

    @property
    def is_builtin(self) -> bool:
        return self.source == "synthetic" and self.format in (None, "synthetic")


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
    frontend: str | Frontend | None = None
    frontend_options: Options | None = None  # that front end's options dataclass; None: its defaults
    backends: tuple[str, ...] | None = None  # names in BACKENDS; None: the default ones
    backend_options: dict[str, Options | None] = field(default_factory=dict)  # back end -> its options dataclass (missing: defaults)
    isam2: Isam2Params = field(default_factory=Isam2Params)  # how every iSAM2-based back end smooths (the hybrid one has its own)
    noise: NoiseParams = field(default_factory=NoiseParams)  # the observations' and the odometry's noise, every back end's
    icp: IcpParams | None = None  # ICP's settings, or None: no ICP
    verify: VerifyParams = field(default_factory=VerifyParams)  # the appearance check's (workbench.verify.stage)
    detection: DetectorParams = field(default_factory=DetectorParams)  # boxes from a detector (workbench.frontends.detector.stage)
    seed: int = 0
    output: OutputSpec = field(default_factory=OutputSpec)


@dataclass
class ResolvedSpec(RunSpec):
    """A RunSpec with every choice made, once (`resolve`): the dataset's format named and its own
    options filled in, the front end named with its options (MHPE's shipped model where it names no
    weights), the back ends named, each with its options. Nothing after `resolve` detects a format
    or chooses a model again; `validate` and `run`'s stages take this."""

    frontend: str | Frontend = "simulated"
    backends: tuple[str, ...] = ()
    note: str | None = None  # why the default front end was chosen, where it says something
    backends_asked: bool = False  # the back ends were named (not the defaults): one that cannot run is refused, not left out
    dataset_error: WorkbenchError | None = None  # the dataset was not recognised: opening it raises this (after the output folder's checks)


def resolve(spec: RunSpec) -> ResolvedSpec:
    """Every choice of the spec made (see ResolvedSpec); a spec resolved already is returned as it is."""
    if isinstance(spec, ResolvedSpec):
        return spec
    dataset, error = spec.dataset, None
    if isinstance(dataset, DatasetSpec):
        try:
            name = dataset.format or detect_format(dataset.source)
        except WorkbenchError as exc:  # no such dataset, or of no known format: said when it is opened
            error = exc
        else:
            dataset = resolve_dataset(dataset, name)
    frontend, fe_options, note = spec.frontend, spec.frontend_options, None
    if frontend is None:
        frontend, fe_options, note = _default_frontend(dataset)
    elif isinstance(frontend, str):
        fe_options = _frontend_options(frontend, fe_options, dataset)
    backends = tuple(spec.backends) if spec.backends else default_backends()
    options = {n: _backend_options(n, spec.backend_options.get(n)) for n in backends}
    options |= {n: o for n, o in spec.backend_options.items() if n not in options}  # refused by validate, naming them
    fields = {f.name: getattr(spec, f.name) for f in dataclasses.fields(RunSpec)}
    fields |= {"dataset": dataset, "frontend": frontend, "frontend_options": fe_options, "backends": backends, "backend_options": options}
    return ResolvedSpec(**fields, note=note, dataset_error=error, backends_asked=bool(spec.backends))


def resolve_dataset(ds: DatasetSpec, name: str | None = None) -> DatasetSpec:
    """The dataset spec with its format named (`name`, or recognised from the source: the one
    detection of a run) and that format's own options filled in (its declared defaults where none
    are given; DatasetError where those given are another format's)."""
    name = name or ds.format or detect_format(ds.source)
    return dataclasses.replace(ds, format=name, format_options=format_options(name, ds.format_options))


def _frontend_options(name: str, given: Options | None, dataset: DatasetSpec | Dataset) -> Options | None:
    """The named front end's options: those given (checked to be its class) or its defaults, with
    what it chooses itself for the dataset's objects (FrontendSpec.default_for)."""
    fe = FRONTENDS.get(name)
    cls = fe.options
    if given is not None and cls is not None and not isinstance(given, cls):
        raise SpecError(f"front end {name}: options must be a {cls.__name__}, not {type(given).__name__}")
    if fe.default_for is None:
        return given if given is not None or cls is None else cls()
    filled = fe.default_for(class_names(dataset), given)
    if filled is None:
        raise SpecError(fe.no_default or f"front end {name} knows none of this dataset's objects")
    return filled


def _backend_options(name: str, given: Options | None) -> Options | None:
    cls = BACKENDS.get(name).options
    return given if given is not None else (cls() if cls is not None else None)


def _default_frontend(dataset: DatasetSpec | Dataset) -> tuple[str, Options | None, str | None]:
    """The default front end, its options and the note saying why: the dataset's own hypotheses
    where its format names a front end for them, else the first front end whose default_for knows
    its objects (MHPE with a shipped model), else the simulator with a note."""
    own = _format_frontend(dataset)
    if own is not None:
        return own, _frontend_options(own, None, dataset), f"front end: {own}, the dataset's own hypotheses (--frontend NAME for another)"
    names = class_names(dataset)
    for name, fe in FRONTENDS.items():
        if fe.default_for is not None:
            options = fe.default_for(names, None)
            if options is not None:
                return name, options, None
    what = "the built-in scene with --models" if isinstance(dataset, DatasetSpec) and dataset.is_builtin else "this dataset"
    note = (
        f"front end: the ambiguity simulator, since no shipped MHPE model knows the objects of {what} "
        "(train one with python -m workbench.train MODELS and pass --weights, or say --frontend simulated to silence this)"
    )
    return "simulated", _frontend_options("simulated", None, dataset), note


def _format_frontend(dataset: DatasetSpec | Dataset) -> str | None:
    """The front end the dataset's format names for it (DatasetFormat.default_frontend; an open
    dataset's `default_frontend`), e.g. a bag's Detection3DArray topic; None: none."""
    if not isinstance(dataset, DatasetSpec):
        return dataset.default_frontend
    if dataset.format is None:  # not recognised: opening it says why
        return None
    hook = DATASETS.get(dataset.format).default_frontend
    try:
        return hook(dataset.source, dataset.format_options) if hook is not None else None
    except WorkbenchError:  # an unreadable bag: opening it says so
        return None


def class_names(dataset: DatasetSpec | Dataset) -> list[str] | None:
    """The dataset's class names (None: the built-in scene's own shapes), read without opening it
    (its format's `class_names`); [] where they cannot be told (a dataset of no known format)."""
    if not isinstance(dataset, DatasetSpec):
        return list(dataset.models)
    if dataset.is_builtin:
        return None if getattr(dataset.format_options, "models", None) is None else []
    if dataset.format is None:
        return []
    fmt = DATASETS.get(dataset.format)
    try:  # an unreadable class list is reported when the dataset is opened
        return fmt.class_names(dataset.source, dataset.format_options) if fmt.class_names is not None else []
    except WorkbenchError:
        return []


def validate(spec: ResolvedSpec) -> None:
    """Every check that needs no data, before any work: names, each plug-in's options, combinations."""
    if not isinstance(spec, ResolvedSpec):
        raise TypeError("validate takes a resolved spec: validate(resolve(spec))")
    unknown = set(spec.backend_options) - set(spec.backends)
    if unknown:
        raise SpecError(f"options for back ends that do not run: {', '.join(sorted(unknown))}")
    if spec.frontend_options is not None and isinstance(spec.frontend, str):
        check_options(spec.frontend_options)
    for name in spec.backends:
        opts = spec.backend_options[name]
        if opts is not None:
            check_options(opts)
    check_options(spec.isam2)
    check_options(spec.noise)
    if spec.icp is not None:
        check_options(spec.icp)
    own = [b for b in spec.backends if not BACKENDS.get(b).on_isam2]
    if spec.isam2.smoother == "fixed-lag" and own:
        raise SpecError(f"--smoother fixed-lag: back end {', '.join(own)} has its own smoother; run it without --smoother")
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
    if ds.format_options is not None:  # a missing dataset is said after the output folder's checks
        check_options(ds.format_options)


def options_record(spec: ResolvedSpec) -> dict:
    """What a run was asked to do, as plain JSON (summary.json `options`): its front end and back
    ends with their options, the smoother, ICP, the seed. `workbench.analysis.compare` labels runs by it."""

    def plain(obj: object) -> object:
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
        "frontend_options": plain(spec.frontend_options),
        "backends": list(spec.backends),
        "backend_options": {n: plain(spec.backend_options[n]) for n in spec.backends},
        "isam2": plain(spec.isam2),
        "noise": plain(spec.noise),
        "icp": plain(spec.icp),
        "verify": plain(spec.verify),
        "detection": plain(spec.detection),
        "seed": spec.seed,
    }
