"""One run per run folder: an OS file lock (`flock`) on OUT/NAME/run.lock for the run's whole life.

Why flock: the kernel drops it with the last descriptor of the lock file's open, so a killed run
(SIGKILL included) never leaves a stale lock. The file stays; its content only names the last
holder (pid, host, command, start time, recording writer), for the message a refused run prints.

The recording writer process inherits the run's descriptor (`FolderLock.inherit`): a killed run's
writer goes on writing what it was sent, and the folder stays locked until it has closed
recording.rrd, so a new run never truncates a recording that is still being written. A new run
that finds only such a writer (the run itself gone) waits for it, up to WRITER_WAIT_S, saying so.

Readers (`running`: evaluate, failures) probe with a shared lock and let go at once; a run that
meets such a probe retries for LOCK_GRACE_S before it calls the folder busy.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

from workbench.core.errors import OutputError
from workbench.core.layout import RunFolder

LOCK_GRACE_S = 1.0  # a reader's shared probe lasts microseconds: not worth a refusal
WRITER_WAIT_S = 120.0  # a killed run's writer only closes its file: seconds, rarely more
POLL_S = 0.1


class FolderInUse(OutputError):
    """The folder is locked by another process (a run, a merge, a killed run's recording writer)."""

    def __init__(self, message: str, holder: Holder):
        super().__init__(message)
        self.holder = holder


@dataclass
class Holder:
    """Who holds a lock, as its lock file says (any field may be unknown)."""

    pid: int | None = None
    host: str | None = None
    started: str | None = None
    command: str | None = None
    writer: int | None = None  # the run's recording writer process

    @classmethod
    def read(cls, path: Path) -> Holder:
        for _ in range(5):  # its holder may be writing it this very moment
            try:
                d = json.loads(Path(path).read_text())
                return cls(**{k: d.get(k) for k in ("pid", "host", "started", "command", "writer")})
            except (OSError, ValueError, TypeError, AttributeError):
                time.sleep(0.05)
        return cls()

    def ended(self) -> bool:
        """The holding run's process is known to be gone (so what holds the lock is its writer)."""
        return self.pid is not None and self.host == socket.gethostname() and not _alive(self.pid)

    def describe(self) -> str:
        if self.pid is None:
            return "another process (its lock file does not say which)"
        where = f" on {self.host}" if self.host and self.host != socket.gethostname() else ""
        started = f", started {self.started}" if self.started else ""
        if self.ended():
            writer = f" (pid {self.writer})" if self.writer else ""
            return f"the recording writer{writer} of a run that has ended (pid {self.pid}{started}), still closing its recording"
        command = f", {self.command}" if self.command else ""
        return f"another run (pid {self.pid}{where}{command}{started})"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def this_command(limit: int = 200) -> str:
    """This process's command line, as a person typed it (python -m workbench.X ...)."""
    argv = list(sys.argv) or ["?"]
    first = Path(argv[0])
    head = f"-m workbench.{first.stem}" if first.suffix == ".py" and first.parent.name == "workbench" else argv[0]
    text = " ".join(["python", head, *argv[1:]])
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Inherited:
    """The lock's descriptor for a multiprocessing "spawn" child: pickled through multiprocessing's
    own fd passing (as a Pipe end is), so the child's descriptor shares the lock."""

    def __init__(self, fd: int):
        self.fd = fd

    def __reduce__(self):
        from multiprocessing import reduction

        return (_detach, (reduction.DupFd(self.fd),))


def _detach(dup) -> int:
    return dup.detach()


class FolderLock:
    """A held lock file. Released by closing the descriptor, never by LOCK_UN: that would unlock
    the shared open file for an inheriting writer child too."""

    def __init__(self, path: Path, fd: int, info: Holder | None):
        self.path, self.fd, self.info, self.depth = path, fd, info, 1

    def note(self, **fields) -> None:
        """Add to what the lock file says about its holder (e.g. writer=pid)."""
        if self.info is None:
            return
        for k, v in fields.items():
            setattr(self.info, k, v)
        _write_info(self.fd, self.info)

    def inherit(self) -> _Inherited:
        return _Inherited(self.fd)


_held: dict[str, FolderLock] = {}  # exclusive locks this process holds: a nested hold reuses them
_held_guard = threading.Lock()


def _write_info(fd: int, info: Holder) -> None:
    data = (json.dumps(asdict(info)) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)


def _open(path: Path) -> int:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise OutputError(f"cannot open the lock file {path} ({exc.strerror or exc}): the folder must be writable") from None


def acquire(
    path: Path,
    command: str | None,
    in_use: Callable[[Holder], str],
    *,
    shared: bool = False,
    wait_s: float = 0.0,
    wait_for_writer: bool = False,
    say: Callable[[str], None] | None = None,
) -> FolderLock:
    """Lock the file `path` (created if missing), exclusive or shared, without blocking: retried
    for LOCK_GRACE_S, or `wait_s`, or (wait_for_writer) WRITER_WAIT_S while the holding run is
    gone and only its writer holds it; then FolderInUse(in_use(holder)). An exclusive lock this
    process already holds is taken again (nested: a batch's task, then process, then run)."""
    path = Path(path)
    key = os.path.realpath(path)
    if not shared:
        with _held_guard:
            mine = _held.get(key)
            if mine is not None:
                mine.depth += 1
                return mine
    fd = _open(path)
    try:
        _wait_for_flock(fd, path, in_use, shared, wait_s, wait_for_writer, say)
    except BaseException:
        os.close(fd)
        raise
    if shared:
        return FolderLock(path, fd, None)
    info = Holder(os.getpid(), socket.gethostname(), time.strftime("%Y-%m-%d %H:%M:%S"), command or this_command(), None)
    try:
        _write_info(fd, info)
    except OSError as exc:
        os.close(fd)
        raise OutputError(f"cannot write the lock file {path} ({exc.strerror or exc})") from None
    lock = FolderLock(path, fd, info)
    with _held_guard:
        _held[key] = lock
    return lock


def _wait_for_flock(fd: int, path: Path, in_use: Callable[[Holder], str], shared: bool, wait_s: float, wait_for_writer: bool, say) -> None:
    """flock without blocking, retried as `acquire` says; FolderInUse once its time is up."""
    t0 = time.monotonic()
    noted = False
    while True:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        except OSError as exc:
            raise OutputError(
                f"cannot lock {path} ({exc.strerror or exc}): the file system must support file locks (flock); put the outputs on a local disk"
            ) from None
        holder = Holder.read(path)
        limit = max(LOCK_GRACE_S, wait_s)
        if wait_for_writer and holder.ended():
            limit = max(limit, WRITER_WAIT_S)
            if not noted and say is not None:
                say(f"note: {path.parent}: waiting (up to {WRITER_WAIT_S:.0f} s) for {holder.describe()}")
                noted = True
        if time.monotonic() - t0 >= limit:
            raise FolderInUse(in_use(holder), holder)
        time.sleep(POLL_S)


def release(lock: FolderLock) -> None:
    if lock.info is not None:  # exclusive: maybe nested
        with _held_guard:
            lock.depth -= 1
            if lock.depth > 0:
                return
            _held.pop(os.path.realpath(lock.path), None)
    os.close(lock.fd)


@contextmanager
def holding(path: Path, command: str | None, in_use: Callable[[Holder], str], **kw) -> Iterator[FolderLock]:
    lock = acquire(path, command, in_use, **kw)
    try:
        yield lock
    finally:
        release(lock)


def in_use_message(folder: Path, advice: str) -> Callable[[Holder], str]:
    return lambda h: f"{folder} is in use by {h.describe()}: {advice}"


def hold_run(
    folder: Path,
    command: str | None = None,
    advice: str = "wait for it to finish, or choose another --name",
    wait_for_writer: bool = True,
    say: Callable[[str], None] | None = None,
):
    """The run folder's lock (a context manager yielding the FolderLock); FolderInUse if another
    process holds it. By default waits for a killed run's recording writer (saying so on stderr)."""
    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    return holding(RunFolder(folder).lock, command, in_use_message(folder, advice), wait_for_writer=wait_for_writer, say=say)


def running(folder: Path) -> Holder | None:
    """Who holds the run folder's lock now (None: no run is going there). Probes and lets go."""
    path = RunFolder(folder).lock
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None  # a run takes its lock before anything else: no run has started here
    except OSError as exc:
        raise OutputError(
            f"cannot read the lock file {path} ({exc.strerror or exc}), so it is unknown whether a run is still writing {folder}"
        ) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None
    except BlockingIOError:
        return Holder.read(path)
    except OSError as exc:
        raise OutputError(f"cannot lock {path} ({exc.strerror or exc}), so it is unknown whether a run is still writing {folder}") from None
    finally:
        os.close(fd)


def refuse_if_running(folder: Path, tool: str) -> None:
    """FolderInUse where a run is still writing `folder`: its tables are written at its end, and
    reading the folder before then would mix the finished run's files with the new one's."""
    holder = running(folder)
    if holder is not None:
        raise FolderInUse(
            f"{folder}: its run is still going ({holder.describe()}); {tool} reads finished runs only "
            "(the tables are written when the run ends): wait for it to finish",
            holder,
        )
