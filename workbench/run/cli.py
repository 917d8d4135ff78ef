"""The command line of a run, built from what the plug-ins declare (`workbench.core.options`), and the
`RunSpec` made from it. `process` and `batch` share it; nothing here runs anything."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from pathlib import Path
from typing import Any

from workbench.backend import BACKENDS, default_backends
from workbench.backend.params import Isam2Params, NoiseParams
from workbench.core.detection import DETECTOR_BOXES, DetectorParams
from workbench.core.errors import WorkbenchError
from workbench.core.options import SpecError, declared
from workbench.core.registry import load_plugins
from workbench.core.summary import METRIC_LABELS, METRICS, RunSummary
from workbench.datasets import DATASETS, DatasetOptions
from workbench.frontends import FRONTENDS
from workbench.run.refine import IcpParams
from workbench.run.spec import DatasetSpec, IcpOptions, OutputSpec, ResolvedSpec, RunSpec, resolve, resolve_dataset
from workbench.verify.stage import VerifyParams

OWN = (
    DatasetSpec,
    DatasetOptions,
    OutputSpec,
    Isam2Params,
    NoiseParams,
    IcpOptions,
    IcpParams,
    VerifyParams,
    DetectorParams,
)  # the run's own options, not a plug-in's
CHOOSER = {"dataset format": "--format", "front end": "--frontend", "back end": "--backend"}  # the flag that picks a plug-in of each kind
NOT_SUPPORTED = {"stdout": "--stdout is not supported: the recording goes to the run folder (or to --save PATH)"}


# exit codes of a run that went: 3 stopped early (disk full), 4 its recording is incomplete
EXIT_STOPPED, EXIT_RECORDING = 3, 4


EPILOG = """examples:
  python -m workbench.process synthetic                                   the main job: the built-in scene, shipped MHPE, every back end
  python -m workbench.process ../shared/data/ycbv --video 0050 --odometry ../shared/data/ycbv/trajectories/orbslam3_odometry/0050.txt
  python -m workbench.process RUN.mcap --models MODELS_DIR --boxes detector --backend max-mixture --no-record
"""


def build_parser() -> argparse.ArgumentParser:
    import rerun as rr

    p = argparse.ArgumentParser(
        prog="python -m workbench.process",
        description="run front end + back ends over a dataset, write a run folder",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_arguments(p)
    viewer = p.add_argument_group("viewer (Rerun's own flags)")
    rr.script_add_args(viewer)  # type: ignore[arg-type]  # --connect/--serve/--save as in Rerun's examples: a group adds arguments as a parser does
    return p


def load_cli_plugins(argv: list[str] | None) -> None:
    """--plugin MODULE, imported before the parser is built so its names are among the choices."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    load_plugins(pre.parse_known_args(argv)[0].plugin)


def plugin_options() -> list[tuple[str, str, type]]:
    """(kind, name, options class) of every registered dataset format, front end and back end that declares options."""
    out = [("dataset format", n, f.options) for n, f in DATASETS.items() if f.options is not None]
    out += [("front end", n, s.options) for n, s in FRONTENDS.items() if s.options is not None]
    return out + [("back end", n, s.options) for n, s in BACKENDS.items() if s.options is not None]


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Every option of a run, in groups (the dataset, the front end, the back ends, the outputs, each
    format's own): the run's own, then each plug-in's (a flag several declare, once)."""
    data = p.add_argument_group("dataset")
    front = p.add_argument_group("front end and its checks")
    back = p.add_argument_group("back ends")
    out = p.add_argument_group("outputs")
    formats = p.add_argument_group("format-specific (each dataset format's own)")
    data.add_argument("dataset", help="'synthetic', or the path of a dataset root (" + "; ".join(f"{n}: {f.help}" for n, f in DATASETS.items()) + ")")
    data.add_argument(
        "--plugin", action="append", default=[], metavar="MODULE", help="import MODULE first (it registers a dataset format, front end or back end)"
    )
    data.add_argument("--seed", type=int, default=0, help="the run's seed: the built-in scene, the simulator's and random's draws (default 0)")
    front.add_argument(
        "--frontend",
        choices=FRONTENDS.names(),
        default=None,
        help="hypothesis source (default: mhpe where a shipped model knows the objects: the built-in scene, YCB-Video; the ambiguity simulator elsewhere): "
        + "; ".join(f"{n}: {s.help}" for n, s in FRONTENDS.items()),
    )
    back.add_argument(
        "--backend", action="append", choices=BACKENDS.names(), help="back end to run (repeatable; default: " + ", ".join(default_backends()) + ")"
    )
    group = {DatasetSpec: data, DatasetOptions: data, OutputSpec: out, Isam2Params: back, NoiseParams: back}
    seen: dict[str, tuple] = {}  # flag -> (field name, declaring class, its argparse action)
    for cls in OWN:
        _add_fields(group.get(cls, front), cls, seen)
    for kind, _name, plugin_cls in plugin_options():
        _add_fields({"dataset format": formats, "front end": front, "back end": back}[kind], plugin_cls, seen)


def add_options(p: argparse.ArgumentParser, cls: type, groups: dict[str, Any] | None = None) -> None:
    """The declared options of one dataclass as arguments of `p` (another command's own, e.g. train's);
    groups: field name -> the argument group its flag goes in (default: `p` itself)."""
    _add_fields(p, cls, {}, groups)


def _value_type(hint: Any) -> Any:
    """int of `int | None`, float of `tuple[float, ...] | None`: what argparse converts a flag's text (each value's) to."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    hint = args[0] if args else hint
    return typing.get_args(hint)[0] if typing.get_origin(hint) is tuple else hint


def _add_fields(p: Any, cls: type, seen: dict[str, Any], groups: dict[str, Any] | None = None) -> None:
    hints = typing.get_type_hints(cls)
    for f, flag in declared(cls):
        where = (groups or {}).get(f.name, p)
        if flag.name in seen:
            if seen[flag.name][0] != f.name:
                raise SpecError(f"{cls.__name__}.{f.name} declares {flag.name}, which {seen[flag.name][1]} declares for another field")
            seen[flag.name][2].help = _joined(seen[flag.name][2].help, flag.help)
            continue
        kw: dict[str, Any] = {"dest": f.name, "default": None, "help": flag.help}
        if flag.switch:
            kw["action"] = "store_false" if f.default else "store_true"
        else:
            kw["type"] = flag.type or _value_type(hints[f.name])
            if flag.choices is not None:
                kw["choices"] = flag.choices
            if flag.metavar:
                kw["metavar"] = flag.metavar
            if flag.nargs is not None:
                kw["nargs"] = flag.nargs
        seen[flag.name] = (f.name, cls.__name__, where.add_argument(*flag.flags, **kw))


def _joined(a: str, b: str) -> str:
    return a if b in a else f"{a}; {b}"


def options_from(cls: type, args: argparse.Namespace, **fixed: Any) -> Any:
    """An options dataclass from parsed arguments: its declared defaults where a flag was not given."""
    return cls(**(given_fields(cls, args) | fixed))


def given_fields(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """The fields of an options dataclass whose flags were given on the command line."""
    given = {f.name: getattr(args, f.name) for f, _ in declared(cls) if getattr(args, f.name, None) is not None}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}  # a flag of several values (Flag.nargs): a tuple field


def given_flags(cls: type, args: argparse.Namespace) -> list[str]:
    return [flag.name for f, flag in declared(cls) if getattr(args, f.name, None) is not None]


def spec_from_args(args: argparse.Namespace) -> ResolvedSpec:
    """The resolved run spec of a parsed command line (workbench.run.spec.resolve: the dataset's format
    recognised once, the default front end chosen where the command line names none, its `note`
    saying why); flags of plug-ins that do not run are refused."""
    for dest, why in NOT_SUPPORTED.items():
        if getattr(args, dest, False):
            raise SpecError(why)
    dataset = options_from(DatasetSpec, args, source=args.dataset, options=options_from(DatasetOptions, args, seed=args.seed))
    try:
        dataset = resolve_dataset(dataset)
        assert dataset.format is not None  # resolve_dataset names it
        own = DATASETS.get(dataset.format).options
        dataset.format_options = _box_file(options_from(own, args)) if own is not None else None
    except WorkbenchError:  # no format recognises it: opening it says why, after the output folder's checks
        pass
    frontend = args.frontend or _implied_frontend(args)
    fe_cls = FRONTENDS.get(frontend).options if frontend is not None else None
    backends = tuple(args.backend) if args.backend else default_backends()
    spec = resolve(
        RunSpec(
            dataset=dataset,
            frontend=frontend,
            frontend_options=options_from(fe_cls, args) if fe_cls is not None else None,
            backends=tuple(args.backend) if args.backend else None,  # None: the defaults (the dataset may leave some out)
            backend_options={n: options_from(cls, args) for n in backends if (cls := BACKENDS.get(n).options) is not None},
            isam2=options_from(Isam2Params, args),
            noise=options_from(NoiseParams, args),
            icp=_icp(args),
            verify=options_from(VerifyParams, args),
            detection=options_from(DetectorParams, args),
            seed=args.seed,
            output=options_from(OutputSpec, args, **_rerun_outputs(args)),
        )
    )
    if frontend is None and isinstance(spec.frontend, str):  # the default front end gets its flags too
        cls = FRONTENDS.get(spec.frontend).options
        if cls is not None and spec.frontend_options is not None:
            spec = dataclasses.replace(spec, frontend_options=dataclasses.replace(spec.frontend_options, **given_fields(cls, args)))
    fmt = spec.dataset.format if isinstance(spec.dataset, DatasetSpec) and spec.dataset_error is None else None
    fe = (spec.frontend,) if isinstance(spec.frontend, str) else ()
    _refuse_unused(args, {"dataset format": (fmt,) if fmt is not None else None, "front end": fe, "back end": spec.backends})
    if (
        args.boxes not in (None, DETECTOR_BOXES)
        and isinstance(spec.dataset, DatasetSpec)
        and fmt is not None
        and not hasattr(spec.dataset.format_options, "boxes")
    ):
        takes = " or ".join(f"--format {n}" for n, f in DATASETS.items() if f.options is not None and hasattr(f.options, "boxes"))
        raise SpecError(
            f"--boxes {args.boxes}: a boxes file is for {takes}, not this dataset, of format {fmt}; --boxes detector works with any format"
        )
    return spec


def _box_file(opts):
    """A format's --boxes as its CSV's path; `--boxes detector` is the run's (workbench.frontends.detector), not a file."""
    if opts is None or not hasattr(opts, "boxes") or opts.boxes is None:
        return opts
    return dataclasses.replace(opts, boxes=None if str(opts.boxes) == DETECTOR_BOXES else Path(opts.boxes))


def _implied_frontend(args: argparse.Namespace) -> str | None:
    """--weights means MHPE, --hypotheses a table (a BOP CSV: the bop front end); else None: the
    run's default (chosen by workbench.run.spec.resolve)."""
    if getattr(args, "weights", None) is not None:
        return "mhpe"
    if getattr(args, "hypotheses", None) is not None:
        return "bop" if is_bop_csv(args.hypotheses) else "file"
    return None


def _refuse_unused(args: argparse.Namespace, chosen: dict[str, tuple[str, ...] | None]) -> None:
    """A flag that only plug-ins which do not run declare is a mistake, not something to ignore.
    `chosen`: kind -> the names of that kind that run."""
    owners: dict[str, tuple[bool, str, list[str]]] = {}  # flag -> (a declarer runs, its kind, the declarers)
    own = {flag.name for cls in OWN for _, flag in declared(cls)}  # the run's own: always used (--boxes detector, any format)
    for kind, name, cls in plugin_options():
        running = chosen[kind]
        if running is None:  # not known yet (a missing dataset: opening it says so)
            continue
        for flag in given_flags(cls, args):
            if flag in own:
                continue
            runs, _, who = owners.get(flag, (False, kind, []))
            owners[flag] = (runs or name in running, kind, [*who, name])
    for flag, (runs, kind, who) in owners.items():
        if not runs:
            named = " or ".join(f"{CHOOSER[kind]} {n}" for n in who)
            now = {"front end": "--frontend ", "back end": "the back ends: ", "dataset format": "this dataset, of format "}[kind] + ", ".join(
                chosen[kind] or ()
            )
            raise SpecError(f"{flag} is for {named}, not {now}")


def _icp(args: argparse.Namespace) -> IcpParams | None:
    """ICP's settings where --icp is given; its own flags without --icp are refused."""
    if not args.icp:
        given = given_flags(IcpParams, args)
        if given:
            raise SpecError(f"{given[0]} sets ICP, which runs with --icp only: add --icp, or drop {given[0]}")
        return None
    return options_from(IcpParams, args)


def _rerun_outputs(args: argparse.Namespace) -> dict[str, Any]:
    """rr.script_add_args's --save / --connect / --serve as OutputSpec fields."""
    return {
        "recording_path": getattr(args, "save", None),
        "connect_url": (getattr(args, "url", None) or "") if getattr(args, "connect", False) else None,
        "serve": bool(getattr(args, "serve", False) or getattr(args, "serve_web", False)),
    }


def absent_by_reason(summary: RunSummary) -> dict[str, list[str]]:
    """The summary's absent metrics (ground_truth.absent) grouped by their reason, named as the console's table names them."""
    out: dict[str, list[str]] = {}
    for key, why in summary.ground_truth.absent.items():
        out.setdefault(why, []).append(METRIC_LABELS.get(key, key))
    return out


def is_bop_csv(path: Path) -> bool:
    from workbench.datasets.bop.results import is_bop_results_file

    return is_bop_results_file(path)


def report(result) -> int:
    """The run's summary and where it went, as the console shows them; the exit code (0, EXIT_STOPPED, EXIT_RECORDING)."""
    print_summary(result.summary)
    recording = f" (open the recording with: rerun {result.recording})" if result.recording is not None else ""
    print(f"wrote {result.folder}/{recording}")
    frames = result.summary.frames
    if result.interrupted:
        print(f"interrupted after {frames} frames: the results of those frames are written")
    if result.stopped:
        print(f"error: stopped after {frames} frames: {result.stopped}; the results of those frames are written and readable", file=sys.stderr)
        return EXIT_STOPPED
    if result.recording_incomplete:
        print(f"error: {result.recording_incomplete} (the tables and summary.json are complete; run again for a whole recording)", file=sys.stderr)
        return EXIT_RECORDING
    return 0


def print_summary(summary: RunSummary) -> None:
    rows = summary.backends
    if rows:
        print(f"{'back end':<12}" + "".join(f"{METRIC_LABELS[k]:>12}" for k in METRICS))
    for name, m in rows.items():
        print(f"{name:<12}" + "".join(f"{v:>12.4f}" if v is not None else f"{'-':>12}" for v in m.values().values()))
    for why, what in absent_by_reason(summary).items():
        print(f"absent: {', '.join(what)}: {why}")
    if summary.skipped_frames.count:
        print(f"skipped {summary.skipped_frames.count} frames (reasons in summary.json)")
