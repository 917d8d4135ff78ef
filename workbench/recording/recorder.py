"""The run's side of the recording: `Recorder` turns each FrameResult into messages for the writer process."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.core.records import FrameResult
from workbench.recording.messages import CloseMessage, FailureMarks, FinalMessage, FrameMessage, Message, RecordingLayout, StepMessage, TextMessage
from workbench.recording.writer import _open_stream, _Writer, _writer_main, check_serve_address

log = logging.getLogger("workbench.recording")


class Recorder:
    """The run's side of the recording: turns results into plain arrays for the writer process.

    Why a process: a .rrd file is only valid (`rerun rrd verify`) once its writer closes it. If
    the run is killed (SIGKILL), the pipe's write end closes, the writer reads everything already
    sent, logs what it buffered, closes the file properly and exits: the recording keeps every
    frame sent before the kill. The writer ignores SIGINT so that Ctrl-C reaches only the run.
    in_process=True logs in this process instead (no kill safety; tests, debugging).
    hold: the run folder's lock (`workbench.core.runlock.FolderLock.inherit()`), kept by the writer until
    it exits: a killed run's folder stays locked while its recording is still being closed.
    """

    def __init__(
        self, path: Path, layout: RecordingLayout, connect_url: str | None = None, serve: str | None = None, in_process: bool = False, hold=None
    ):
        """serve: the address to serve the recording on over gRPC (None: not served)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if serve is not None:
            check_serve_address(serve)
        if connect_url is not None or serve is not None:
            layout.columns_seconds = 0.5  # a live viewer should not wait for a whole batch
        self.layout = layout
        self.path = path
        self.dead = False
        if in_process:
            self._writer = _Writer(_open_stream(str(path), connect_url, serve), layout)
            self._proc = self._w = None
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # a clean interpreter: no torch, EGL or gtsam state copied
        r, self._w = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_writer_main, args=(r, str(path), connect_url, serve, layout, hold), daemon=False, name="rrd-writer")
        self._proc.start()
        r.close()
        self._writer = None

    @property
    def writer_pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _send(self, msg: Message) -> None:
        if self._writer is not None:
            self._writer.handle(msg)
            return
        if self.dead:
            return
        try:
            self._w.send(msg)
        except (BrokenPipeError, OSError):
            # The writer died (e.g. a script without `if __name__ == "__main__":` cannot spawn it):
            # say so once and let the run go on without its recording rather than lose the run.
            self.dead = True
            log.error("the recording writer process stopped (exit code %s); the run goes on without recording.rrd", self._proc.exitcode)

    def log_text(self, text: str, level: str = "INFO") -> None:
        self._send(TextMessage(text, level))

    def log_frame(self, res: FrameResult) -> None:
        """One frame, on its way to the file when the run moves on (one pipe message)."""
        f, step = res.frame, self.layout.depth_step
        gt = f.gt_camera_pose
        steps = {n: StepMessage(s.camera, s.landmarks, s.active, s.has_branches, tuple(s.switches), s.errors) for n, s in res.steps.items()}
        self._send(
            FrameMessage(
                frame=f.index,
                time=f.timestamp,
                intrinsics=f.intrinsics,
                gt_camera=gt,
                rgb=f.rgb,
                depth=None if f.depth is None else np.ascontiguousarray(f.depth[::step, ::step]),
                detections=tuple(f.detections),
                gt_objects={n: gt @ T for n, T in f.gt_object_poses.items()} if gt is not None else {},
                frontend=tuple(res.frontend),
                hypotheses=tuple(res.hypotheses),
                odometry_camera=res.odometry_camera,
                steps=steps,
            )
        )

    def log_final(
        self, trajectories: dict[str, np.ndarray], landmarks: dict[str, dict[str, np.ndarray]], switches: dict[str, list] | None = None
    ) -> None:
        """Each back end's final smoothed trajectory (positions) and landmarks, and the switches its
        final re-check made (in the log, at the last frame)."""
        self._send(FinalMessage(trajectories, landmarks, {n: tuple(v) for n, v in (switches or {}).items()}))

    def log_failures(self, marks: FailureMarks) -> None:
        """The run's failures on the `frame` timeline (workbench.recording.marks)."""
        self._send(marks)

    def close(self, timeout: float = 600) -> str | None:
        """Finish the recording; returns why it is incomplete (its writer process died or hung), or None."""
        if self._writer is not None:
            self._writer.close()
            return None
        try:
            self._w.send(CloseMessage())
            self._w.close()
        except OSError:
            pass
        self._proc.join(timeout)
        if self.dead or self._proc.exitcode != 0:
            code = self._proc.exitcode
            return f"the recording writer process {'did not finish' if code is None else f'stopped with exit code {code}'} before the end of the run: {self.path} is incomplete"
        return None
