"""A batch's plan: the command line, the videos, and each video's run spec, all checked before any work."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from workbench.core.errors import WorkbenchError
from workbench.run.spec import RunSpec

OPTIONS = "batch.json"  # in each video's run folder: the process options the batch ran it with
# process options the batch sets per video (an abbreviation of the batch's own, e.g. --odo, lands here too)
PER_VIDEO = {
    "video": "give --videos",
    "scene": "give --scenes",
    "trajectory": "give --trajectories DIR (one <video>.txt each)",
    "odometry": "give --odometry DIR (one <video>.txt each), spelled in full",
    "out": "spell out --out in full",
    "name": "spell out --name in full",
}
NOT_IN_BATCH = ("save", "connect", "serve", "stdout")  # one recording stream or file cannot take many runs


class BatchError(WorkbenchError):
    """The batch cannot start (said before any work)."""


@dataclass
class Batch:
    dataset: Path
    format: str  # "ycbv" (videos) or "bop" (scenes)
    videos: list[str]  # folder names: data/<video> or <split>/<scene>
    folder: Path  # OUT/NAME
    options: list[str]  # passed to every video's run (kept in its batch.json: a change reruns it)
    spec: RunSpec  # every video's run, but for the video, its files and its folder
    trajectories: Path | None
    odometry: Path | None
    workers: int | None  # videos at once (None with --address: as many as the cluster's CPUs allow)
    threads: int  # CPUs per video: Ray's num_cpus per task, torch / OpenMP / BLAS threads
    address: str | None
    torch: bool  # the front end runs torch: set its thread count in the task

    def where(self, video: str) -> list[str]:
        """The `process` options that pick one video and its files."""
        where = ["--video", video] if self.format == "ycbv" else ["--scene", str(int(video))]
        if self.trajectories is not None:
            where += ["--trajectory", str(self.trajectories / f"{video}.txt")]
        if self.odometry is not None:
            where += ["--odometry", str(self.odometry / f"{video}.txt")]
        return where

    def command(self, video: str) -> str:
        """The `process` command line that runs what the batch runs for one video."""
        return "python -m workbench.process " + shlex.join(
            [str(self.dataset), *self.where(video), "--out", str(self.folder), "--name", video, *self.options]
        )

    def spec_for(self, video: str) -> RunSpec:
        ds = self.spec.dataset
        which = {"video": video} if self.format == "ycbv" else {"scene": int(video)}
        own = dataclasses.replace(
            ds.format_options,
            **which,
            trajectory=self.trajectories / f"{video}.txt" if self.trajectories is not None else None,
            odometry=self.odometry / f"{video}.txt" if self.odometry is not None else None,
        )
        out = dataclasses.replace(self.spec.output, out=self.folder, name=video, progress=True)
        return dataclasses.replace(self.spec, dataset=dataclasses.replace(ds, format_options=own), output=out)

    def task(self, video: str) -> tuple:
        """The arguments of `workbench.batch.execute.run_video` for one video."""
        return (video, self.spec_for(video), str(self.folder / video), self.threads, self.torch, self.options, str(self.folder), self.command(video))


EPILOG = """Every other option is passed to each video's run: see python -m workbench.process --help
(--video, --scene, --trajectory, --odometry FILE, --out, --name are set per video; --save, --connect,
--serve, --stdout cannot be shared by many runs). A video another run is writing is not run (reported
in use); the merge refuses while a video of the folder runs: exit code 3 when such videos are not in
the merged outputs (1: a video failed).

examples:
  python -m workbench.batch ../shared/data/ycbv --videos all --odometry ../shared/data/ycbv/trajectories/orbslam3_odometry
  python -m workbench.batch BOP_ROOT --scenes 48-59 --backend max-mixture --no-record
  python -m workbench.batch ../shared/data/ycbv --videos 0048-0059 --address auto --threads 2   on a Ray cluster
"""


def build_parser() -> argparse.ArgumentParser:
    # allow_abbrev=False: `--trajectory FILE` (process's) must not be taken for `--trajectories`
    p = argparse.ArgumentParser(
        prog="python -m workbench.batch",
        description=__doc__.split("\n")[0],
        allow_abbrev=False,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    data = p.add_argument_group("the dataset and its videos")
    out = p.add_argument_group("outputs")
    workers = p.add_argument_group("workers (local or a Ray cluster)")
    data.add_argument("dataset", type=Path, help="a YCB-Video root (with --videos) or a BOP dataset root (with --scenes)")
    which = data.add_mutually_exclusive_group(required=True)
    which.add_argument("--videos", help="YCB-Video videos: 0048-0059, 0048,0050, 0048-0050,0055 or all")
    which.add_argument("--scenes", help="BOP scenes: 48-59, 48,50 or all")
    data.add_argument("--trajectories", type=Path, metavar="DIR", help="ground-truth trajectories, DIR/<video>.txt (each run's --trajectory)")
    data.add_argument("--odometry", type=Path, metavar="DIR", help="odometry, DIR/<video>.txt (each run's --odometry)")
    out.add_argument("--out", type=Path, default=Path("recordings"), help="parent folder of the batch folder (default recordings/)")
    out.add_argument("--name", help="batch folder name (default: the dataset folder's name)")
    workers.add_argument(
        "--workers", type=int, help="videos at once (default: the cores over --threads; with --address: the cluster's CPUs over --threads)"
    )
    workers.add_argument("--threads", type=int, default=1, help="CPUs per video: torch, OpenMP and BLAS threads (default 1)")
    workers.add_argument(
        "--address",
        help="an existing Ray cluster (e.g. auto, or 10.0.0.1:6379) instead of a local Ray instance; paths must be the same on every node",
    )
    return p


def cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def plan(argv: list[str] | None) -> Batch:
    """The batch's videos and each run's options, all checked before any work."""
    from workbench.run.cli import build_parser as run_parser
    from workbench.run.cli import load_cli_plugins, spec_from_args
    from workbench.run.outputs import check_output_folder
    from workbench.run.spec import validate

    args, rest = build_parser().parse_known_args(argv)
    if args.threads < 1:
        raise BatchError(f"--threads {args.threads}: at least 1")
    if args.workers is not None and args.workers < 1:
        raise BatchError(f"--workers {args.workers}: at least 1")
    dataset = args.dataset.resolve()  # absolute: the runs need not share the batch's working directory
    load_cli_plugins(rest)  # a plugin's names must be among the choices of process's parser
    try:
        opts = run_parser().parse_args([str(dataset), *rest])
    except SystemExit:  # argparse said why, naming python -m workbench.process
        raise BatchError("the options above are passed to each video's run (python -m workbench.process) and it refused them") from None
    for dest, instead in PER_VIDEO.items():
        if getattr(opts, dest) not in (None, Path("recordings")):
            raise BatchError(f"--{dest}: the batch sets it for each video's run: {instead}")
    for dest in NOT_IN_BATCH:
        if getattr(opts, dest, False):
            raise BatchError(
                f"--{dest}: every video's run would use the same recording stream or file; each run writes its own OUT/NAME/<video>/recording.rrd"
            )
    fmt = "ycbv" if args.videos is not None else "bop"
    if opts.format not in (None, fmt):
        raise BatchError(f"--format {opts.format}: {'--videos' if fmt == 'ycbv' else '--scenes'} is for {fmt} datasets")
    available = _available(dataset, fmt, opts.split)
    videos = select(args.videos or args.scenes, available, "--videos" if fmt == "ycbv" else "--scenes")
    for flag, d in (("--trajectories", args.trajectories), ("--odometry", args.odometry)):
        if d is not None and not d.is_dir():
            raise BatchError(f"{flag} {d}: not a folder (it holds one <video>.txt per video, e.g. {d / videos[0]}.txt)")
    folder = check_output_folder(args.out.resolve(), args.name or dataset.name)
    spec = spec_from_args(opts)
    validate(spec)
    if spec.note:
        print(spec.note, file=sys.stderr)
    return Batch(
        dataset,
        fmt,
        videos,
        folder,
        rest,
        spec,
        args.trajectories and args.trajectories.resolve(),
        args.odometry and args.odometry.resolve(),
        args.workers if args.workers or args.address else max(1, cores() // args.threads),
        args.threads,
        args.address,
        torch=spec.frontend == "mhpe",
    )


def _available(root: Path, fmt: str, split: str) -> list[str]:
    from workbench.datasets.bop.dataset import is_bop_root
    from workbench.datasets.ycbv import is_ycbv_root

    if fmt == "ycbv":
        if not is_ycbv_root(root):
            raise BatchError(f"{root}: not a YCB-Video root (data/ and classes.txt inside); a BOP root takes --scenes")
        return sorted(p.name for p in (root / "data").iterdir() if p.is_dir())
    if not is_bop_root(root):
        raise BatchError(f"{root}: not a BOP dataset root (models/ and <split>/<scene>/scene_camera.json inside); a YCB-Video root takes --videos")
    if not (root / split).is_dir():
        raise BatchError(f"{root / split}: no such split folder (--split)")
    return sorted(p.name for p in (root / split).iterdir() if p.is_dir() and p.name.isdigit())


def _same(a: str, b: str) -> bool:
    return int(a) == int(b) if a.isdigit() and b.isdigit() else a == b  # 48 names 000048


def select(spec: str, available: list[str], flag: str) -> list[str]:
    """Videos of `available` named by SPEC: all, or comma-separated ids and ranges (a-b, both ends in)."""
    have = ", ".join(available) or "none"
    if spec == "all":
        if not available:
            raise BatchError(f"{flag} all: the dataset has no videos")
        return available
    chosen: set[str] = set()
    for item in filter(None, (s.strip() for s in spec.split(","))):
        lo, dash, hi = item.partition("-")
        if dash:
            if not (lo.isdigit() and hi.isdigit()) or int(lo) > int(hi):
                raise BatchError(f"{flag} {item}: a range is FIRST-LAST, two numbers, FIRST <= LAST")
            inside = [v for v in available if v.isdigit() and int(lo) <= int(v) <= int(hi)]
            if not inside:
                raise BatchError(f"{flag} {item}: none of the dataset's videos is in this range (it has {have})")
            missing = sorted(set(range(int(lo), int(hi) + 1)) - {int(v) for v in inside})
            if missing:
                print(
                    f"note: {flag} {item}: {', '.join(f'{m:0{len(lo)}d}' for m in missing)} not in the dataset; running the {len(inside)} that are",
                    file=sys.stderr,
                )
            chosen.update(inside)
        else:
            match = [v for v in available if _same(v, item)]
            if not match:
                raise BatchError(f"{flag}: {item} is not in the dataset (it has {have})")
            chosen.update(match)
    if not chosen:
        raise BatchError(f"{flag} {spec!r}: names no video")
    return [v for v in available if v in chosen]


def other_options(folder: Path, options: list[str]) -> str | None:
    """How the options a finished video ran with differ from `options` (None: the same, or not
    known: a run folder made by `process` itself counts as done)."""
    try:
        before = json.loads((folder / OPTIONS).read_text())["options"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if before == options:
        return None
    return f"was: {shlex.join(before) or 'none'}; now: {shlex.join(options) or 'none'}"
