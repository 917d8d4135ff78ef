"""python -m workbench.compare: the command line of `workbench.analysis.compare` (its docstring says what it does)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.analysis import compare as lib
from workbench.analysis.compare import compare, report, write
from workbench.backend.builtins import MAX_MIXTURE
from workbench.core.errors import InputError, WorkbenchError

EPILOG = """examples:
  python -m workbench.compare recordings/before recordings/after --label before --label after
  python -m workbench.compare recordings/before recordings/after --recording --open 120   both runs side by side at frame 120
  python -m workbench.compare recordings/ycbv-a recordings/ycbv-b                         two workbench.batch folders, video by video
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workbench.compare",
        description=lib.__doc__.split("\n")[0],
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    what = p.add_argument_group("what to compare")
    out = p.add_argument_group("outputs")
    viewer = p.add_argument_group("the viewer")
    what.add_argument("runs", type=Path, nargs="+", help="two or more finished run folders over the same frames (or workbench.batch folders)")
    what.add_argument("--label", action="append", help="a short name per run, in their order (default: what differs between their options)")
    what.add_argument("--backend", default=MAX_MIXTURE, help=f"the back end whose choices to compare (default {MAX_MIXTURE})")
    out.add_argument("--out", type=Path, help="where compare.json, compare.parquet (and compare.rrd) go (default: compare/ beside the first run)")
    out.add_argument("--recording", action="store_true", help="also write compare.rrd: every run under /run/<label>/ on one frame timeline")
    viewer.add_argument("--open", type=int, metavar="FRAME", help="open compare.rrd at FRAME in a Rerun viewer (with --recording: after writing it)")
    viewer.add_argument("--url", help="with --open: the gRPC address of a running viewer (default: spawn one)")
    out.add_argument("--limit", type=int, default=10, help="rows shown per failure list (default 10)")
    a = p.parse_args(argv)
    out = a.out or a.runs[0].parent / "compare"
    try:
        c = compare(a.runs, a.label, a.backend)
        write(c, out)
        print(report(c, out, a.limit))
        print(f"\nwrote {out / 'compare.json'}, {out / 'compare.parquet'}")
        if a.recording and c.videos:
            raise InputError(
                f"--recording: one recording shows one video; give two of its run folders (e.g. {c.runs[0].folder / c.videos[0]} {c.runs[1].folder / c.videos[0]})"
            )
        if a.recording:
            from workbench.recording.comparison import write_comparison_recording

            rrd = write_comparison_recording([(r.label, r.folder) for r in c.runs], out / "compare.rrd", c.open_frame)
            print(f"wrote {rrd} (open with: rerun {rrd})")
        if a.open is not None:
            from workbench.failures import open_recording

            open_recording(out / "compare.rrd", a.open, a.url)
            print(f"viewer at frame {a.open} of {out / 'compare.rrd'}")
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
