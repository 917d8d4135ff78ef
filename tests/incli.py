"""A command's main() called in the test's process, its output captured: for tests of what the
library answers (a subprocess start and its imports cost more than many such checks). Tests of the
process boundary itself (signals, exit on kill, plug-ins by PYTHONPATH) keep their subprocesses."""

from __future__ import annotations

import contextlib
import io
import logging
from dataclasses import dataclass


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def call(main, *args) -> Result:
    """main(args) with its prints and its log records (as a command line shows them on stderr) captured."""
    out, err = io.StringIO(), io.StringIO()
    handler = logging.StreamHandler(err)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main([str(a) for a in args])
    finally:
        root.removeHandler(handler)
    return Result(rc, out.getvalue(), err.getvalue())
