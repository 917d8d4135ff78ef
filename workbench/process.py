"""python -m workbench.process DATASET — run front end + back ends over a dataset, write a run folder.

DATASET is `synthetic` (the built-in scene), a YCB-Video root (with --video), a BOP dataset root
(with --scene) or a robot recording (a ROS 1 .bag, an .mcap, a ROS 2 bag folder; --list-topics); formats, front ends and back ends come from their registries (`--plugin MODULE`
adds more). Writes the run folder OUT/NAME/ (see `workbench.core.layout`). The command line only parses,
calls `workbench.run.pipeline.run(spec)` and prints: a library user builds the `RunSpec` directly.
"""

from __future__ import annotations

import logging
import shlex
import sys

from workbench.core.errors import WorkbenchError
from workbench.datasets import BagOptions

EXIT_BAD_INPUT = 2  # nothing run; 3: stopped early (disk full), 4: recording incomplete (workbench.run.cli.report)


def main(argv: list[str] | None = None) -> int:
    from workbench.run.cli import build_parser, load_cli_plugins, report, spec_from_args

    try:
        load_cli_plugins(argv)
        spec = spec_from_args(build_parser().parse_args(argv))
        if isinstance(spec.dataset.format_options, BagOptions) and spec.dataset.format_options.list_topics:  # its listing, no run
            from workbench.datasets.bag import topic_listing

            print(topic_listing(spec.dataset.source))
            return 0
        _quiet_libraries()
        from workbench.run.pipeline import run

        command = "python -m workbench.process " + shlex.join(argv if argv is not None else sys.argv[1:])
        result = run(spec, announce=print, command=command)
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return report(result)


def _quiet_libraries() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("evo").setLevel(logging.WARNING)  # evo logs every file it writes
    logging.getLogger("numexpr").setLevel(logging.WARNING)


if __name__ == "__main__":
    sys.exit(main())
