"""MATLAB .mat files read in a helper process.

scipy 1.17.1's loadmat segfaults on some damaged files (found by tests/fuzzing.py; the crash is in
its compiled MAT-5 reader). A segfault cannot be caught, and would end a long run and whatever it
had not written, so the reads happen in a long-lived child process: a crash there costs one
frame (FrameError, the frame is skipped) and the next read starts a fresh helper.
The child returns plain numpy arrays made by scipy; nothing from the file itself is unpickled.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from pathlib import Path

from workbench.core.errors import InputError

TIMEOUT_S = 60.0


class MatFileError(InputError):
    pass


def _serve(conn) -> None:
    import warnings

    import numpy as np
    import scipy.io

    warnings.simplefilter("ignore")
    while True:
        try:
            path, names = conn.recv()
        except EOFError:
            return
        try:
            m = scipy.io.loadmat(path, variable_names=names)
            out = {k: np.asarray(v) for k, v in m.items() if not k.startswith("__") and isinstance(v, np.ndarray) and v.dtype != object}
            conn.send(("ok", out))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {str(exc)[:120]}"))


class _Helper:
    def __init__(self) -> None:
        self.proc = None
        self.conn = None
        self.lock = threading.Lock()

    def _start(self) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child,), daemon=True, name="mat-reader")
        self.proc.start()
        child.close()

    def load(self, path: Path, names: list[str] | None) -> dict:
        with self.lock:
            if self.proc is None or not self.proc.is_alive():
                self._start()
            try:
                self.conn.send((str(path), names))
                if not self.conn.poll(TIMEOUT_S):
                    self.proc.kill()
                    raise MatFileError(f"{Path(path).name}: reading it took over {TIMEOUT_S:.0f} s (a damaged file?)")
                status, value = self.conn.recv()
            except (EOFError, BrokenPipeError, ConnectionResetError, OSError):
                self.proc.join(1)
                code = self.proc.exitcode
                self.proc = None
                raise MatFileError(f"{Path(path).name} crashed the .mat reader (exit code {code}): a damaged file") from None
            if status != "ok":
                raise MatFileError(f"{Path(path).name} is not a readable .mat file ({value})")
            return value


_HELPER = _Helper()


def loadmat(path: Path, names: list[str] | None = None) -> dict:
    """The file's numeric variables (name -> array; only `names` where given), read in the helper process."""
    return _HELPER.load(Path(path), names)
