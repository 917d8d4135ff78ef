"""python -m workbench.process DATASET — run front end + back ends over a dataset, write a run folder.

DATASET is `synthetic` (the built-in scene), a YCB-Video root (with --video) or a BOP dataset root
(with --scene); formats, front ends and back ends come from their registries (`--plugin MODULE`
adds more). Writes the run folder OUT/NAME/ (see `workbench.layout`). The command line only parses,
calls `workbench.pipeline.run(spec)` and prints: a library user builds the `RunSpec` directly.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys

from workbench.errors import WorkbenchError
from workbench.layout import SUMMARY_LABELS

# exit codes: 2 bad input (nothing run), 3 stopped early (disk full), 4 recording incomplete
EXIT_BAD_INPUT, EXIT_STOPPED, EXIT_RECORDING = 2, 3, 4


def build_parser() -> argparse.ArgumentParser:
    import rerun as rr

    from workbench.cli import add_run_arguments

    p = argparse.ArgumentParser(prog="python -m workbench.process", description=__doc__.split("\n")[0])
    add_run_arguments(p)
    rr.script_add_args(p)  # --connect/--serve/--save as in Rerun's examples
    return p


def main(argv: list[str] | None = None) -> int:
    from workbench.cli import load_cli_plugins, spec_from_args

    try:
        load_cli_plugins(argv)
        spec, note = spec_from_args(build_parser().parse_args(argv))
        _quiet_libraries()
        if note:
            print(note)
        from workbench.pipeline import run

        command = "python -m workbench.process " + shlex.join(argv if argv is not None else sys.argv[1:])
        result = run(spec, announce=print, command=command)
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return report(result)


def report(result) -> int:
    """The run's summary and where it went, as the console shows them; the exit code."""
    print_summary(result.summary)
    recording = f" (open the recording with: rerun {result.recording})" if result.recording is not None else ""
    print(f"wrote {result.folder}/{recording}")
    frames = result.summary["frames"]
    if result.interrupted:
        print(f"interrupted after {frames} frames: the results of those frames are written")
    if result.stopped:
        print(f"error: stopped after {frames} frames: {result.stopped}; the results of those frames are written and readable", file=sys.stderr)
        return EXIT_STOPPED
    if result.recording_incomplete:
        print(f"error: {result.recording_incomplete} (the tables and summary.json are complete; run again for a whole recording)", file=sys.stderr)
        return EXIT_RECORDING
    return 0


def _quiet_libraries() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("evo").setLevel(logging.WARNING)  # evo logs every file it writes
    logging.getLogger("numexpr").setLevel(logging.WARNING)


def print_summary(summary: dict) -> None:
    rows = summary["backends"]
    if not rows:
        return
    print(f"{'back end':<12}" + "".join(f"{s:>12}" for s in SUMMARY_LABELS.values()))
    for name, m in rows.items():
        print(f"{name:<12}" + "".join(f"{m[c]:>12.4f}" if m[c] is not None else f"{'-':>12}" for c in SUMMARY_LABELS))
    if summary["skipped_frames"]["count"]:
        print(f"skipped {summary['skipped_frames']['count']} frames (reasons in summary.json)")


if __name__ == "__main__":
    sys.exit(main())
