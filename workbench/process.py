"""python -m workbench.process DATASET — run front end + back ends over a dataset, write a run folder.

DATASET is `synthetic` (the built-in scene), a YCB-Video root (with --video) or a BOP dataset root
(with --scene); formats, front ends and back ends come from their registries (`--plugin MODULE`
adds more). Writes the run folder OUT/NAME/ (see `workbench.layout`).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shlex
import sys
from pathlib import Path

from workbench.backend import BACKENDS, default_backends
from workbench.backend.params import BackendParams, HybridParams, Isam2Params
from workbench.datasets import DATASETS
from workbench.frontends import FRONTENDS
from workbench.layout import RunFolder
from workbench.registry import load_plugins


def load_cli_plugins(argv: list[str] | None) -> None:
    """--plugin MODULE, imported before the parser is built so its names are among the choices."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    load_plugins(pre.parse_known_args(argv)[0].plugin)


def build_parser() -> argparse.ArgumentParser:
    import rerun as rr

    p = argparse.ArgumentParser(prog="python -m workbench.process", description=__doc__.split("\n")[0])
    p.add_argument("dataset", help="'synthetic', or the path of a dataset root (" + "; ".join(f"{n}: {f.help}" for n, f in DATASETS.items()) + ")")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE", help="import MODULE first (it registers a dataset format, front end or back end)")
    p.add_argument("--format", choices=DATASETS.names(), help="dataset format (default: recognised from DATASET)")
    p.add_argument("--video", help="YCB-Video video id, e.g. 0050")
    p.add_argument("--scene", type=int, help="BOP scene id, e.g. 48")
    p.add_argument("--split", default="test", help="BOP split folder (default test)")
    p.add_argument("--trajectory", type=Path, help="ground-truth camera trajectory (TUM) to run the video's whole length")
    p.add_argument("--odometry", type=Path, help="odometry trajectory (TUM, one pose per frame), e.g. ORB-SLAM3's")
    p.add_argument("--no-rgbd-odometry", action="store_true", help="without --odometry, do not estimate odometry from the RGB-D frames (open3d): record the frames only")
    p.add_argument("--models", type=Path, help="synthetic: use these YCB-Video models instead of the built-in shapes")
    p.add_argument("--frames", type=int, help="number of frames (synthetic default 300)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("recordings"), help="parent folder of the run folder (default recordings/)")
    p.add_argument("--name", help="run folder name (default: derived from the dataset and seed); one run per folder: a folder another run is writing is refused (exit 2)")
    p.add_argument("--frontend", choices=FRONTENDS.names(), default=None,
                   help="hypothesis source (default: mhpe, with the shipped model on the built-in scene; the ambiguity simulator elsewhere): "
                        + "; ".join(f"{n}: {s.help}" for n, s in FRONTENDS.items()))
    p.add_argument("--weights", type=Path, help="MHPE checkpoint or weights file (python -m workbench.train); implies --frontend mhpe")
    p.add_argument("--equal-weights", action="store_true", help="mhpe: give every hypothesis the same weight (ignore the learned weight branch)")
    p.add_argument("--mhpe-engine", choices=("auto", "eager-fp32", "eager-bf16", "onnxruntime"), default="auto",
                   help="mhpe: how to run the network (auto: the fastest that agrees with fp32, measured once per machine on the first frame)")
    p.add_argument("--hypotheses", dest="hypotheses_file", type=Path,
                   help="--frontend file: table (parquet/CSV) of frame, object, hypothesis, qw..qz, tx..tz[, weight]; --frontend bop: a BOP results CSV")
    p.add_argument("--icp", action="store_true", help="refine every hypothesis against the depth image (open3d ICP) before the back ends")
    p.add_argument("--backend", action="append", choices=BACKENDS.names(),
                   help="back end to run (repeatable; default: " + ", ".join(default_backends()) + ")")
    p.add_argument("-n", "--num-hypotheses", type=int, default=None, help="N hypotheses per object (simulator and bop: default 5, bop keeps the top N by score; with --weights: the N the checkpoint must have)")
    p.add_argument("--inclusion-rate", type=float, default=0.9, help="simulator: P(a near-truth hypothesis is included)")
    p.add_argument("--null-hypothesis", action="store_true", help="max-mixture and hybrid: add a wide 'all hypotheses wrong' component")
    p.add_argument("--hybrid-leaves", type=int, default=HybridParams.leaves,
                   help=f"hybrid: joint mode assignments kept after each update (default {HybridParams.leaves})")
    p.add_argument("--smoother", choices=["isam2", "fixed-lag"], default="isam2",
                   help="isam2: full smoothing (default, the paper's); fixed-lag: bounded cost per frame for long sequences")
    p.add_argument("--lag", type=float, default=Isam2Params.lag, help=f"--smoother fixed-lag: the window, seconds (default {Isam2Params.lag:g})")
    p.add_argument("--keyframe-every", type=int, default=1, metavar="K", help="object observations from every K-th frame only (default 1: every frame)")
    p.add_argument("--no-record", action="store_true", help="do not write recording.rrd")
    p.add_argument("--no-images", action="store_true", help="do not render / read images (faster; back ends only)")
    p.add_argument("--no-plots", action="store_true")
    rr.script_add_args(p)  # --connect/--serve/--save as in Rerun's examples
    return p


def main(argv: list[str] | None = None) -> int:
    from workbench.errors import WorkbenchError

    try:
        load_cli_plugins(argv)
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    if getattr(args, "stdout", False):
        print("error: --stdout is not supported: the recording goes to the run folder (or to --save PATH)", file=sys.stderr)
        return 2
    if args.weights is not None and args.frontend not in (None, "mhpe"):
        print(f"error: --weights is for --frontend mhpe, not {args.frontend}", file=sys.stderr)
        return 2
    problem = check_limits(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from workbench.errors import OutputError
    from workbench.outputs import check_output_folder

    try:
        check_output_folder(args.out, "")  # before any work: the run folder itself is checked by run()
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    frontend_note = None
    if args.frontend is None:
        args.frontend, frontend_note = default_frontend(args)
    if args.frontend == "mhpe" and args.weights is None:
        shipped = shipped_model(args)
        if shipped is None:
            print("error: no shipped MHPE model knows this dataset's objects (the two ship for the built-in scene and YCB-Video's 21 objects): "
                  "pass --weights CKPT trained on its classes (python -m workbench.train MODELS), or --frontend simulated", file=sys.stderr)  # fmt: skip
            return 2
        if not shipped.is_file():
            print(f"error: the shipped MHPE model {shipped} is missing (a broken install?): reinstall, or pass --weights / --frontend simulated", file=sys.stderr)
            return 2
        args.weights = shipped
    with contextlib.ExitStack() as held:
        if args.name:  # the folder is known: locked before the dataset is even opened
            problem = _lock(held, args.out, args.name, argv)
            if problem:
                print(f"error: {problem}", file=sys.stderr)
                return 2
        return _run(args, argv, frontend_note, held)


def _lock(held: contextlib.ExitStack, out: Path, name: str, argv: list[str] | None) -> str | None:
    """Take the run folder's lock for the rest of main (one run per folder); why not, if it cannot."""
    from workbench import runlock
    from workbench.errors import OutputError
    from workbench.outputs import check_output_folder

    command = "python -m workbench.process " + shlex.join(argv if argv is not None else sys.argv[1:])
    try:
        held.enter_context(runlock.hold_run(check_output_folder(out, name), command))
    except OutputError as exc:  # runlock.FolderInUse among them
        return str(exc)
    return None


def _run(args, argv: list[str] | None, frontend_note: str | None, held: contextlib.ExitStack) -> int:
    from workbench.errors import WorkbenchError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("evo").setLevel(logging.WARNING)  # evo logs every file it writes
    logging.getLogger("numexpr").setLevel(logging.WARNING)
    # Heavy imports after argument parsing, so --help is fast.
    from workbench.backend.maxmix import NullHypothesis
    from workbench.datasets import DatasetError, DatasetOptions, open_dataset
    from workbench.frontends.simulated import SimulatorConfig
    from workbench.pipeline import RunConfig, run
    from workbench.refine import IcpParams

    try:
        opts = DatasetOptions(video=args.video, scene=args.scene, split=args.split, trajectory=args.trajectory, odometry=args.odometry,
                              frames=args.frames, seed=args.seed, models=args.models, images=not args.no_images)
        ds = open_dataset(args.dataset, opts, format=args.format)
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not ds.has_odometry and not args.no_rgbd_odometry and not args.no_images:
        from workbench.odometry import with_rgbd_odometry

        ds = with_rgbd_odometry(ds)
        print(f"odometry: none given for {ds.name}: frame-to-frame RGB-D odometry (open3d) from its frames; --odometry FILE to give one")
    name = args.name or (ds.name.replace("/", "-") + (f"-seed{args.seed}" if args.dataset == "synthetic" else ""))
    if not args.name:  # named after the dataset: locked once that is open, before any frame is read
        problem = _lock(held, args.out, name, argv)
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
    cfg = RunConfig(
        out=args.out,
        name=name,
        backends=tuple(args.backend) if args.backend else default_backends(),
        seed=args.seed,
        frontend=args.frontend,
        hypotheses_file=args.hypotheses_file,
        weights=args.weights,
        equal_weights=args.equal_weights,
        mhpe_engine=args.mhpe_engine,
        simulator=SimulatorConfig(n=args.num_hypotheses or 5, inclusion_rate=args.inclusion_rate, seed=args.seed),
        expect_n=args.num_hypotheses,
        icp=IcpParams() if args.icp else None,
        null_hypothesis=NullHypothesis() if args.null_hypothesis else None,
        slam=BackendParams(isam2=Isam2Params(smoother=args.smoother, lag=args.lag, keyframe_every=args.keyframe_every), hybrid=HybridParams(leaves=args.hybrid_leaves)),
        record=not args.no_record,
        recording_path=getattr(args, "save", None),
        connect_url=(getattr(args, "url", None) or "") if getattr(args, "connect", False) else None,
        serve=bool(getattr(args, "serve", False) or getattr(args, "serve_web", False)),
        plots=not args.no_plots,
    )
    if frontend_note:
        print(frontend_note)
    if args.frames is not None and len(ds) < args.frames:
        print(f"note: --frames {args.frames}, but {ds.name} has {len(ds)} frames: running all {len(ds)}")
    try:
        result = run(ds, cfg, announce=lambda fe: print(
            f"{ds.name}: {len(ds)} frames, front end: {fe}{' + ICP' if args.icp else ''}, back ends: {', '.join(cfg.backends)} -> {cfg.out / cfg.name}"))
    except (DatasetError, WorkbenchError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _print_summary(result.summary)
    rrd = cfg.recording_path or RunFolder(result.folder).recording
    if cfg.record:
        print(f"wrote {result.folder}/ (open the recording with: rerun {rrd})")
    else:
        print(f"wrote {result.folder}/")
    if result.interrupted:
        print(f"interrupted after {result.summary['frames']} frames: the results of those frames are written")
    if result.stopped:
        print(f"error: stopped after {result.summary['frames']} frames: {result.stopped}; the results of those frames are written and readable", file=sys.stderr)
        return 3
    if result.recording_incomplete:
        print(f"error: {result.recording_incomplete} (the tables and summary.json are complete; run again for a whole recording)", file=sys.stderr)
        return 4
    return 0


MAX_HYPOTHESES = 64  # a max-mixture of more components per observation costs more than it can tell
MAX_HYBRID_LEAVES = 1000
MAX_SYNTHETIC_FRAMES = 1_000_000  # the built-in scene keeps its whole trajectory in memory (~130 MB at this length)


def check_limits(args) -> str | None:
    """Arguments that cannot give a sensible run, said before any work."""
    n = args.num_hypotheses
    if n is not None and not 1 <= n <= MAX_HYPOTHESES:
        return f"-n {n}: the number of hypotheses per object must be 1 to {MAX_HYPOTHESES}"
    if args.frames is not None:
        if args.frames < 2:
            return f"--frames {args.frames}: a run needs at least 2 frames"
        if args.dataset == "synthetic" and args.frames > MAX_SYNTHETIC_FRAMES:
            return f"--frames {args.frames}: the built-in scene runs at most {MAX_SYNTHETIC_FRAMES:,} frames"
    if not 0.0 <= args.inclusion_rate <= 1.0:
        return f"--inclusion-rate {args.inclusion_rate}: a probability, 0 to 1"
    if args.lag <= 0:
        return f"--lag {args.lag}: the fixed-lag window must be > 0 seconds"
    if args.keyframe_every < 1:
        return f"--keyframe-every {args.keyframe_every}: 1 or more"
    if args.smoother == "fixed-lag" and args.backend and "hybrid" in args.backend:
        return "--smoother fixed-lag: the hybrid back end has its own smoother (GTSAM's HybridSmoother); run it without --smoother"
    if not 1 <= args.hybrid_leaves <= MAX_HYBRID_LEAVES:
        return f"--hybrid-leaves {args.hybrid_leaves}: 1 to {MAX_HYBRID_LEAVES} (each update's cost grows with it)"
    return None


def shipped_model(args) -> Path | None:
    """The shipped MHPE model whose classes hold the dataset's objects: the built-in shapes' (the
    built-in scene, or a root written from it), YCB-Video's (a YCB-Video root, a BOP root of its
    objects such as BOP's ycbv, whose models are registered onto the training meshes); else None."""
    from workbench.frontends.mhpe.frontend import SHIPPED_WEIGHTS, SHIPPED_YCBV_WEIGHTS
    from workbench.objects import BUILTIN_NAMES, YCBV_CLASSES

    if args.dataset == "synthetic":
        return SHIPPED_WEIGHTS if args.models is None else None
    fmt = args.format or next((n for n, f in DATASETS.items() if f.detect(args.dataset)), None)
    from workbench.errors import WorkbenchError

    names: list[str] = []
    try:  # an unreadable class list is reported when the dataset is opened
        if fmt == "ycbv" and (Path(args.dataset) / "classes.txt").is_file():
            from workbench.datasets.ycbv import read_classes

            names = read_classes(Path(args.dataset) / "classes.txt")
        elif fmt == "bop":
            from workbench.datasets.bop import bop_class_names

            names = bop_class_names(Path(args.dataset))
    except WorkbenchError:
        pass
    if names and set(names) <= set(YCBV_CLASSES):
        return SHIPPED_YCBV_WEIGHTS
    if names and set(names) <= set(BUILTIN_NAMES):
        return SHIPPED_WEIGHTS
    return None


def default_frontend(args) -> tuple[str, str | None]:
    """MHPE where a model of the dataset's classes ships (the built-in shapes, YCB-Video's objects), else the simulator, saying why."""
    if args.hypotheses_file is not None:
        return ("bop" if _is_bop_csv(args.hypotheses_file) else "file"), None
    if args.weights is not None or shipped_model(args) is not None:
        return "mhpe", None
    what = "the built-in scene with --models" if args.dataset == "synthetic" else "this dataset"
    return "simulated", (f"front end: the ambiguity simulator, since no shipped MHPE model knows the objects of {what} "
                         "(train one with python -m workbench.train MODELS and pass --weights, or say --frontend simulated to silence this)")


def _is_bop_csv(path: Path) -> bool:
    try:
        with open(path, encoding="utf8", errors="replace") as f:
            return f.readline().replace(" ", "").startswith("scene_id,im_id,obj_id")
    except OSError:
        return False  # the front end says what is wrong with the file


def _print_summary(summary: dict) -> None:
    rows = summary["backends"]
    if not rows:
        return
    cols = ["ape_translation_rmse_m", "ape_rotation_mean_deg", "rpe_translation_rmse_m", "landmark_translation_mean_m", "landmark_chordal_mean", "landmark_chordal_sym_mean", "seconds_per_frame"]
    short = ["APE t (m)", "APE R (deg)", "RPE t (m)", "lm t (m)", "lm chordal", "lm sym", "s/frame"]
    print(f"{'back end':<12}" + "".join(f"{s:>12}" for s in short))
    for name, m in rows.items():
        print(f"{name:<12}" + "".join(f"{m[c]:>12.4f}" if m[c] is not None else f"{'-':>12}" for c in cols))
    if summary["skipped_frames"]["count"]:
        print(f"skipped {summary['skipped_frames']['count']} frames (reasons in summary.json)")


if __name__ == "__main__":
    sys.exit(main())
