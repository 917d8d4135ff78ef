"""The output guard and a batch's resume state, as units (the end-to-end tests fill real disks and run Ray)."""

import json
from collections import namedtuple

import pytest

from workbench.batch.merge import TABLES, incomplete
from workbench.batch.plan import OPTIONS, other_options
from workbench.core.layout import RunFolder
from workbench.run import outputs
from workbench.run.outputs import FINISH_BYTES, OutputGuard

Usage = namedtuple("Usage", "total used free")


def test_the_guard_stops_a_run_before_the_disk_is_too_full_to_finish(tmp_path, monkeypatch):
    free = {"bytes": 10**12}
    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda p: Usage(0, 0, free["bytes"]))
    guard = OutputGuard(tmp_path, None)
    part = tmp_path / "part.parquet"
    part.write_bytes(b"x" * 100_000)
    for _ in range(10):
        assert guard.frame_done([part]) is None  # room enough
    assert guard.parts_bytes == 1_000_000 and guard.largest_part == 100_000
    # what finishing needs: the merge beside the parts (1.5 x their size), a few frames more, a margin
    need = FINISH_BYTES + 1.5 * guard.parts_bytes + 4 * 100_000
    free["bytes"] = int(need * 1.2)
    assert guard.frame_done([part]) is None
    free["bytes"] = int(need * 0.9)
    why = guard.frame_done([part])
    assert why is not None and why.startswith("the disk is nearly full") and str(tmp_path) in why


def test_the_guard_stops_before_the_per_file_size_limit(tmp_path, monkeypatch):
    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda p: Usage(0, 0, 10**12))
    rec = tmp_path / "recording.rrd"
    rec.write_bytes(b"r" * 1000)
    limit = FINISH_BYTES + 2_000_000
    monkeypatch.setattr(outputs, "_file_limit", lambda: limit)
    guard = OutputGuard(tmp_path, rec)
    assert guard.frame_done([]) is None
    grow = 200_000
    for k in range(12):  # the recording grows 200 kB a frame: it stops at the first frame where four more would pass the limit
        rec.write_bytes(b"r" * (1000 + grow * (k + 1)))
        why = guard.frame_done([])
        if why:
            break
    assert why is not None and "per-file size limit" in why
    size, room = rec.stat().st_size, limit - FINISH_BYTES  # what finishing needs is kept free
    assert size + 4 * grow > room >= size - grow + 4 * grow, (k, size)  # now four more frames would not fit; a frame earlier they did


def _finished(folder, **summary):
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps({"frames": 3, **summary}))
    for t in TABLES:
        getattr(RunFolder(folder), t).write_bytes(b"")


def test_a_video_counts_as_done_only_when_its_run_finished(tmp_path):
    assert incomplete(tmp_path / "none") == "no summary.json"
    _finished(tmp_path / "ok")
    assert incomplete(tmp_path / "ok") is None
    _finished(tmp_path / "ctrl-c", interrupted=True)
    assert incomplete(tmp_path / "ctrl-c") == "the run was interrupted"
    _finished(tmp_path / "full", stopped="the disk is nearly full")
    assert incomplete(tmp_path / "full") == "the run stopped early: the disk is nearly full"
    _finished(tmp_path / "lost")
    RunFolder(tmp_path / "lost").choices.unlink()
    assert incomplete(tmp_path / "lost") == "no choices.parquet"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text("{not json")
    assert incomplete(tmp_path / "bad").startswith("summary.json unreadable")


@pytest.mark.parametrize(
    "before, now, changed",
    [
        (["--frontend", "simulated"], ["--frontend", "simulated"], None),
        (["--frontend", "simulated"], ["--frontend", "simulated", "-n", "3"], "was: --frontend simulated; now: --frontend simulated -n 3"),
        ([], ["--icp"], "was: none; now: --icp"),
        (None, ["--icp"], None),  # a folder process made itself: counts as done
    ],
)
def test_a_rerun_knows_which_videos_ran_with_other_options(tmp_path, before, now, changed):
    if before is not None:
        (tmp_path / OPTIONS).write_text(json.dumps({"options": before}))
    assert other_options(tmp_path, now) == changed


def _listening(port: int) -> set[str]:
    """The local addresses listening on TCP `port` (from /proc/net/tcp and tcp6)."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            addr, p = local.rsplit(":", 1)
            if int(p, 16) == port and state == "0A":  # LISTEN
                out.add(addr)
    return out


def test_serve_listens_on_the_loopback_unless_told_and_a_busy_port_is_one_line(tmp_path):
    """--serve hands Rerun's gRPC server 127.0.0.1 (it defaults to every interface); --serve-bind
    says otherwise; a port already in use is refused in one line before the run starts."""
    import socket

    from workbench import recording
    from workbench.core.errors import OutputError

    if _listening(recording.SERVE_PORT):
        pytest.skip(f"port {recording.SERVE_PORT} is in use on this machine")
    rec = recording._open_stream(str(tmp_path / "r.rrd"), None, "127.0.0.1")
    try:
        import time

        deadline = time.monotonic() + 20
        while not _listening(recording.SERVE_PORT) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _listening(recording.SERVE_PORT) == {"0100007F"}  # 127.0.0.1 only, not 00000000 (every interface)
        with pytest.raises(OutputError) as err:
            recording.check_serve_address("127.0.0.1")
        assert "port 9876 on 127.0.0.1 is in use" in str(err.value) and "\n" not in str(err.value)
    finally:
        rec.set_sinks(rr_file_sink(tmp_path / "r2.rrd"))  # replacing the sinks shuts the server down
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        with pytest.raises(OutputError, match="is in use"):
            recording.check_serve_address("127.0.0.1", s.getsockname()[1])
    finally:
        s.close()


def rr_file_sink(path):
    import rerun as rr

    return rr.FileSink(str(path))
