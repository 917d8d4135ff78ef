"""The workbench's own error types. No imports: every layer may raise them.

Every error about a user's file says which file (and line, frame or row) and what to do; a
reader of user files raises only these (the fuzz tests hold it to that).
"""


class WorkbenchError(Exception):
    """Base of every error the workbench reports to a person (exit code 2 at the command line)."""


class InputError(WorkbenchError, ValueError):
    """A user's input file or argument is unusable."""


class OutputError(WorkbenchError, OSError):
    """The run's outputs cannot be written (not a folder, not writable, disk full)."""


class RunFolderError(InputError):
    """A run folder that a reader of runs (evaluate, failures) cannot use: missing, not a finished
    run, or a table in it unreadable or without a column it needs."""
