"""Where a run writes, checked before any work and watched while it runs.

Before: the output folder must be a folder (not a file) and writable, and the disk must hold at
least a start. While running: the space left for the outputs (free disk space, and the
per-file size limit `ulimit -f` where one is set) is checked after every frame; when it falls
below what finishing needs, the run stops cleanly, like Ctrl-C, so that everything written so far
stays readable (the recording closes properly, the tables are written) and says why.
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
from pathlib import Path

from workbench.core.errors import OutputError

MIN_START_BYTES = 4 * 1024 * 1024  # below this not even a short run fits
FINISH_BYTES = 2 * 1024 * 1024  # summary, trajectories, plots, the merged tables' overhead
DISK_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def check_output_folder(out: Path, name: str) -> Path:
    """The run folder OUT/NAME, created; an OutputError naming the path where it cannot be."""
    out = Path(out)
    folder = out / name
    for p in (out, folder):
        if p.exists() and not p.is_dir():
            raise OutputError(f"--out: {p} is a file, not a folder: give a folder for the run outputs")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"  # per process: two runs starting at once must not remove each other's
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"--out: cannot write to {folder} ({exc.strerror or exc}): choose a writable folder") from None
    left = space_left(folder, [])
    if left < MIN_START_BYTES:
        raise OutputError(
            f"--out: only {left / 1e6:.1f} MB can be written under {folder} (disk space or `ulimit -f`); at least {MIN_START_BYTES / 1e6:.0f} MB are needed"
        )
    return folder


def _file_limit() -> float:
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return float("inf") if soft == resource.RLIM_INFINITY else float(soft)


def space_left(folder: Path, files: list[Path]) -> float:
    """Bytes that can still be written: the free disk space, and under a per-file size limit
    what the largest of `files` may still grow."""
    free = float(shutil.disk_usage(folder).free)
    limit = _file_limit()
    if limit != float("inf"):
        largest = max((f.stat().st_size for f in files if f.is_file()), default=0)
        free = min(free, limit - largest)
    return free


class OutputGuard:
    """After each frame: is there room to go on and still finish? (see the module doc)
    Keeps running totals (no directory scans: a long run has thousands of table parts)."""

    def __init__(self, folder: Path, recording: Path | None):
        self.folder = Path(folder)
        self.recording = Path(recording) if recording is not None else None
        self.parts_bytes = 0
        self.largest_part = 0
        self.totals: list[float] = []

    def frame_done(self, parts: list[Path]) -> str | None:
        """Record a frame done and the table parts written since the last one; a reason to stop, or None."""
        for part in parts:
            if part.is_file():
                size = part.stat().st_size
                self.parts_bytes += size
                self.largest_part = max(self.largest_part, size)
        rec = self.recording.stat().st_size if self.recording is not None and self.recording.is_file() else 0
        self.totals.append(self.parts_bytes + rec)
        # growth per frame over the last 20 frames; the first few frames carry one-off static
        # data and the recording is written asynchronously, so it is estimated from frame 6 on
        k = min(20, len(self.totals) - 6)
        per_frame = (self.totals[-1] - self.totals[-1 - k]) / k if k > 0 else 0.0
        # finishing merges the table parts into one file (about their size) and optimises the
        # recording into a new file (smaller than it): both need room beside the originals
        need = FINISH_BYTES + 1.5 * self.parts_bytes + 4 * per_frame
        left_disk = float(shutil.disk_usage(self.folder).free)
        left_file = _file_limit() - max(rec, self.largest_part, 1.5 * self.parts_bytes)
        if left_disk < need + rec:
            return f"the disk is nearly full ({left_disk / 1e6:.1f} MB free under {self.folder}, {(need + rec) / 1e6:.1f} MB needed to finish)"
        if left_file < 4 * per_frame + FINISH_BYTES:
            return f"the outputs are about to exceed the per-file size limit (`ulimit -f`, {_file_limit() / 1e6:.1f} MB)"
        return None


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL
