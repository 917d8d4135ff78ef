"""python -m workbench.failures: the command line of `workbench.analysis.failures` (its docstring says what it does)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.analysis import failures as lib
from workbench.analysis.failures import find_failures, mark_run, open_in_viewer, report, write_failures
from workbench.backend.builtins import MAX_MIXTURE
from workbench.core.errors import WorkbenchError
from workbench.core.layout import RunFolder

EPILOG = """examples:
  python -m workbench.failures recordings/synthetic-seed0                 where max-mixture kept a worse branch, lost one, or switched
  python -m workbench.failures recordings/synthetic-seed0 --by-class      the ambiguity report per class (ambiguity.parquet, plots/ambiguity.png)
  python -m workbench.failures recordings/synthetic-seed0 --open 153      the recording at frame 153 in a Rerun viewer
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m workbench.failures",
        description=lib.__doc__.split("\n")[0],
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", type=Path, help="a finished run folder written by python -m workbench.process; one whose run is still going is refused")
    judge = p.add_argument_group("what counts as a failure")
    shown = p.add_argument_group("the report")
    viewer = p.add_argument_group("the recording and the viewer")
    judge.add_argument("--backend", default=MAX_MIXTURE, help=f"the back end whose choices to judge (default {MAX_MIXTURE})")
    judge.add_argument(
        "--adds-ok", type=float, help="ADD(-S) within which a hypothesis counts as close, metres (default 0.02 x the run's object scale)"
    )
    shown.add_argument("--limit", type=int, default=20, help="rows shown per list (default 20)")
    judge.add_argument(
        "--all", action="store_true", help="list every kind of switch too (equivalent, recovered, wandering), not only what needs a look"
    )
    shown.add_argument(
        "--by-class",
        action="store_true",
        help="the ambiguity report per class (workbench.analysis.ambiguity): modes, best changes, calibration, kept excess, failure counts; "
        "writes ambiguity.parquet and plots/ambiguity.png",
    )
    viewer.add_argument(
        "--mark", action="store_true", help="rewrite the run's recording with the failure marks (for a run recorded before runs marked their own)"
    )
    viewer.add_argument("--open", type=int, metavar="FRAME", help="open the recording at FRAME in a Rerun viewer instead of listing")
    viewer.add_argument("--url", help="with --open: the gRPC address of a running viewer (default: spawn one)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.open is not None:
            open_in_viewer(a.run, a.open, a.url)
            print(f"viewer at frame {a.open} of {RunFolder(a.run).recording}")
            return 0
        f = find_failures(a.run, a.backend, a.adds_ok)
        if a.by_class:
            from workbench.analysis import ambiguity

            r = ambiguity.class_report(a.run, f)
            print(ambiguity.report_text(r))
            table, png = ambiguity.write_report(r, a.run)
            print(f"wrote {table}" + (f" and {png}" if png else " (no figure: the run has no ground truth)"))
        else:
            print(report(f, a.run, a.limit, a.all))
        write_failures(f, RunFolder(a.run).failures)
        print(f"wrote {RunFolder(a.run).failures} (every row of every kind, its class in `kind`)")
        if a.mark:
            print(f"marked {mark_run(a.run, f)}: failures/<kind> per frame and log/failures entries; open it with rerun")
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the viewer could not start or be reached (no display, wrong --url)
        if a.open is None:
            raise
        print(
            f"error: could not show frame {a.open} in a Rerun viewer ({type(exc).__name__}: {exc}); open it by hand: rerun {RunFolder(a.run).recording}, "
            f"then set the 'frame' timeline to {a.open}",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
