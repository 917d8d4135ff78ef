"""The writer process: all Rerun work (archetypes, encoding, columns) for the messages it receives."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from workbench.core import entities as E
from workbench.core.records import IN_FRONT_M, CameraIntrinsics, Detection, PoseHypotheses, SwitchEvent
from workbench.recording.blueprint import ACTIVE, APP_ID, BEFORE_ICP, ERROR_SERIES, INACTIVE, blueprint
from workbench.recording.marks import log_failure_marks
from workbench.recording.messages import CloseMessage, FailureMarks, FinalMessage, FrameMessage, Message, RecordingLayout, StepMessage, TextMessage

log = logging.getLogger("workbench.recording")

SERVE_PORT = 9876  # Rerun's gRPC server port (rr.GrpcServerSink's default)


def check_serve_address(addr: str, port: int = SERVE_PORT) -> None:
    """OutputError in one line where --serve could not listen on addr:port (in use, or not this machine's)."""
    import socket

    from workbench.core.errors import OutputError

    family = socket.AF_INET6 if ":" in addr else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((addr, port))
        except OSError as exc:
            why = "is in use (another run or viewer serving?)" if exc.errno in (98, 48) else f"cannot be listened on ({exc.strerror})"
            raise OutputError(
                f"--serve: port {port} on {addr} {why}: stop the other server, or run without --serve and open the recording afterwards"
            ) from None


def _open_stream(path: str, connect_url: str | None, serve: str | None):
    import rerun as rr

    rec = rr.RecordingStream(APP_ID)
    sinks = [rr.FileSink(path)]
    if connect_url is not None:
        sinks.append(rr.GrpcSink(connect_url) if connect_url else rr.GrpcSink())
    if serve is not None:
        sinks.append(rr.GrpcServerSink(bind_ip=serve, port=SERVE_PORT))
    rec.set_sinks(*sinks)
    return rec


def _writer_main(conn, path: str, connect_url: str | None, serve: str | None, layout: RecordingLayout, hold: int | None = None) -> None:
    import signal

    # hold: the run folder's lock descriptor, left open on purpose: it is let go when this process exits
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    writer = _Writer(_open_stream(path, connect_url, serve), layout)
    try:
        while True:
            msg = conn.recv()
            if isinstance(msg, CloseMessage):
                break
            writer.handle(msg)
    except (EOFError, OSError):
        pass  # the run ended without closing (killed): keep what arrived
    finally:
        writer.close()


def _emit(rec, entity: str, archetype, static: bool = False) -> None:
    """Every `log` of the writer goes through here (the browser test breaks it on purpose)."""
    rec.log(entity, archetype, static=static)


def switch_text(backend: str, e: SwitchEvent) -> str:
    """A switch as the recording's log says it."""
    when = f"at the end (frame {e.frame})" if e.final else f"frame {e.frame}"
    return f"{when}: {backend}: {e.object} (observed at frame {e.observed_at}) switched from branch {e.old} to {e.new}"


class _Columns:
    """Per-entity buffers of transforms and scalars, sent with send_columns."""

    def __init__(self, absolute_time: bool = False) -> None:
        self.transforms: dict[str, tuple[list, list, list]] = {}  # entity -> (frames, times, 4x4s)
        self.scalars: dict[str, tuple[list, list, list]] = {}
        self.absolute_time = absolute_time

    def transform(self, entity: str, frame: int, t: float | None, T: np.ndarray) -> None:
        b = self.transforms.setdefault(entity, ([], [], []))
        b[0].append(frame), b[1].append(t), b[2].append(T)

    def scalar(self, entity: str, frame: int, t: float | None, v: float) -> None:
        b = self.scalars.setdefault(entity, ([], [], []))
        b[0].append(frame), b[1].append(t), b[2].append(v)

    def send(self, rec) -> None:
        import rerun as rr

        def index(frames, times):
            idx = [rr.TimeColumn("frame", sequence=frames)]
            if all(t is not None for t in times):
                idx.append(rr.TimeColumn("time", duration=np.asarray(times, dtype=np.float64)))
                if self.absolute_time:
                    idx.append(rr.TimeColumn("timestamp", timestamp=np.asarray(times, dtype=np.float64)))
            return idx

        for ent, (frames, times, Ts) in self.transforms.items():
            T = np.asarray(Ts)
            rec.send_columns(ent, indexes=index(frames, times), columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]))
        for ent, (frames, times, vs) in self.scalars.items():
            rec.send_columns(ent, indexes=index(frames, times), columns=rr.Scalars.columns(scalars=np.asarray(vs, dtype=np.float64)))
        self.transforms.clear()
        self.scalars.clear()


class _Writer:
    """Turns the run's messages into Rerun calls (in the writer process)."""

    def __init__(self, rec, layout: RecordingLayout):
        import rerun as rr

        self.rr, self.rec, self.layout = rr, rec, layout
        self.cols = _Columns(layout.absolute_time)
        self._static: set[str] = set()
        self._color: dict[str, tuple] = {}  # entity -> colour logged last (logged again on change)
        self._shown: dict[str, set[str]] = {}  # entity prefix -> objects shown in the last frame
        self._last_pose: dict[str, np.ndarray] = {}  # entities whose pose is logged on change only
        self._paths: dict[str, list] = {}  # trajectory -> camera positions so far
        self._K = None
        self._frames_buffered = 0
        self._last_send = time.monotonic()
        self.frame = 0
        self.time: float | None = None
        rec.send_blueprint(blueprint(layout.backends, layout.focus, layout.objects, layout.absent, layout.failures))
        _emit(rec, E.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for name in layout.models:  # the ground truth's colour, as its trajectory: estimates wear their back end's
            self._static_points(E.points(E.gt_object(name)), name, self._c(E.GROUND_TRUTH), self._model_radius(name))
        for key, why in layout.absent.items():
            _emit(
                rec,
                E.errors(key),
                rr.TextDocument(f"No ground truth: {why}. The run's other outputs need none (summary.json ground_truth)."),
                static=True,
            )
        for series in ERROR_SERIES:
            if series.key in layout.absent:
                continue
            for b in layout.backends:
                _emit(rec, E.errors(series.key, b), rr.SeriesLines(colors=[self._c(b)], names=[b], widths=[1.5]), static=True)

    def _model_radius(self, obj: str) -> float:
        """Model points (ground truth, landmark estimates) in world units: small beside the hypotheses."""
        return 0.006 * max(self.layout.models[obj].diameter, 0.05) if obj in self.layout.models else 0.01

    def _c(self, name: str) -> tuple[int, int, int]:
        return tuple(self.layout.colors.get(name, (0, 0, 0)))

    # -- messages -------------------------------------------------------------------------
    def handle(self, msg: Message) -> None:
        if isinstance(msg, FrameMessage):
            self._frame(msg)
        elif isinstance(msg, TextMessage):
            _emit(self.rec, E.LOG, self.rr.TextLog(msg.text, level=msg.level))
        elif isinstance(msg, FinalMessage):
            self._final(msg.trajectories, msg.landmarks)
            self._final_switches(msg.switches)
        elif isinstance(msg, FailureMarks):
            self.cols.send(self.rec)  # the frames' columns first: the marks come after the last frame
            try:
                log_failure_marks(self.rec, msg)
            except Exception as exc:  # the marks must not cost the recording its close
                log.error(
                    "the failure marks could not be logged (%s: %s); python -m workbench.failures RUN --mark adds them", type(exc).__name__, exc
                )

    def close(self) -> None:
        self.cols.send(self.rec)
        self.rec.flush()
        self.rec.disconnect()

    def _frame(self, m: FrameMessage) -> None:
        rec, L = self.rec, self.layout
        self.frame, self.time = m.frame, m.time
        rec.set_time("frame", sequence=self.frame)
        if self.time is not None:
            rec.set_time("time", duration=float(self.time))
            if L.absolute_time:
                rec.set_time("timestamp", timestamp=float(self.time))
        K = m.intrinsics or L.intrinsics
        self._pinholes(K)
        if m.gt_camera is not None:
            self._pose(E.GT_CAMERA, m.gt_camera)
        if m.rgb is not None:
            self._image(m.rgb)
        if m.depth is not None:
            self._depth(m.depth)
        self._boxes(m.detections)
        for name, T in m.gt_objects.items():
            self._pose_on_change(E.gt_object(name), T)
        if m.gt_camera is not None:
            if L.show_frontend:  # the front end's hypotheses before ICP: the back ends' copy shows them otherwise
                self._hypotheses_3d(E.FRONTEND_HYPOTHESES, m.frontend, None, BEFORE_ICP)
            self._path(E.GROUND_TRUTH, m.gt_camera)
        if m.odometry_camera is not None:
            self._path(E.ODOMETRY_INPUT, m.odometry_camera)
        for name, s in m.steps.items():
            self._step(name, s, m.hypotheses, K)
        self._frames_buffered += 1
        late = L.columns_seconds is not None and time.monotonic() - self._last_send > L.columns_seconds
        if self._frames_buffered >= L.columns_every or late:
            self.cols.send(rec)
            self._frames_buffered, self._last_send = 0, time.monotonic()
            rec.flush()  # no flush per frame: the writer outlives a killed run and writes what it holds

    def _step(self, name: str, s: StepMessage, hyps: tuple[PoseHypotheses, ...], K: CameraIntrinsics | None) -> None:
        """One back end's estimates, hypotheses, switches and errors at this frame."""
        self._pose(E.camera(name), s.camera)
        self._path(name, s.camera)
        self._active(name, s.active)
        if s.has_branches:
            self._hypotheses_3d(E.hypotheses(name), hyps, s.active)
        if name == self.layout.focus and K is not None:
            self._hypotheses_2d(name, hyps, K, s.active)
        for obj, T in s.landmarks.items():
            self._pose_on_change(E.landmark(name, obj), T)
            self._static_points(E.points(E.landmark(name, obj)), obj, self._c(name), self._model_radius(obj))
        for e in s.switches:
            _emit(self.rec, E.LOG, self.rr.TextLog(switch_text(name, e), level="INFO"))
        for series in ERROR_SERIES:
            v = series.value(s.errors)
            if v is not None and np.isfinite(v):
                self.cols.scalar(E.errors(series.key, name), self.frame, self.time, float(v))

    def _final(self, trajectories: dict[str, np.ndarray], landmarks: dict[str, dict[str, np.ndarray]]) -> None:
        for name, pos in trajectories.items():
            self._line(E.trajectory(name), pos, self._c(name))
        for name, lms in landmarks.items():
            for obj, T in lms.items():
                self._pose(E.final_landmark(name, obj), T)
                self._static_points(E.points(E.final_landmark(name, obj)), obj, self._c(name), self._model_radius(obj))

    def _final_switches(self, switches: dict[str, tuple[SwitchEvent, ...]]) -> None:
        """The final re-check's switches, in the log at the last frame."""
        for name, events in switches.items():
            for e in events:
                _emit(self.rec, E.LOG, self.rr.TextLog(switch_text(name, e), level="INFO"))

    # -- entities -------------------------------------------------------------------------
    def _pose(self, entity: str, T: np.ndarray) -> None:
        self.cols.transform(entity, self.frame, self.time, np.asarray(T, dtype=np.float64))

    def _pose_on_change(self, entity: str, T: np.ndarray, tol: float = 1e-6) -> None:
        last = self._last_pose.get(entity)
        if last is None or np.abs(last - T).max() > tol:
            self._last_pose[entity] = np.array(T)
            self._pose(entity, T)

    def _static_points(self, entity: str, obj: str, color=None, radius=None) -> None:
        """The model's points, logged once; color=None: coloured per frame instead (static data
        would shadow a per-frame colour)."""
        if entity in self._static or obj not in self.layout.models:
            return
        self._static.add(entity)
        m = self.layout.models[obj]
        r = self.rr.Radius.ui_points(2.5) if radius is None else radius
        _emit(self.rec, entity, self.rr.Points3D(m.points, radii=r, colors=color, labels=[obj], show_labels=False), static=True)

    def _pinholes(self, K: CameraIntrinsics | None) -> None:
        if K is None or K == self._K:
            return
        rr, s = self.rr, self.layout.depth_step
        # per frame where the camera changes (BOP: per image); never static, which would shadow later ones
        _emit(
            self.rec,
            E.IMAGE,
            rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5),
        )
        Kd = K.K.copy()
        Kd[:2] /= s
        _emit(
            self.rec,
            E.DEPTH,
            rr.Pinhole(image_from_camera=Kd, resolution=[K.width // s, K.height // s], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3),
        )
        self._K = K

    def _image(self, rgb: np.ndarray, quality: int = 80) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            _emit(self.rec, E.IMAGE_RGB, self.rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def _depth(self, depth: np.ndarray) -> None:
        """Depth as a 16-bit PNG in millimetres, under its own pinhole of that resolution so that
        the 3D view back-projects it correctly."""
        import cv2

        d = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
        ok, buf = cv2.imencode(".png", d)
        if ok:
            _emit(self.rec, E.DEPTH_IMAGE, self.rr.EncodedDepthImage(blob=buf.tobytes(), media_type="image/png", meter=1000.0))

    def _boxes(self, detections: tuple[Detection, ...]) -> None:
        rr = self.rr
        if not detections:
            _emit(self.rec, E.IMAGE_BOXES, rr.Clear(recursive=False))
            return
        models = self.layout.models
        colors = [models[d.object].color if d.object in models else (255, 255, 255) for d in detections]
        _emit(
            self.rec,
            E.IMAGE_BOXES,
            rr.Boxes2D(
                array=np.array([d.box for d in detections], dtype=np.float32),
                array_format=rr.Box2DFormat.XYXY,
                labels=[d.object if d.score is None else f"{d.object} {d.score:.2f}" for d in detections],
                colors=colors,
                radii=rr.Radius.ui_points(1.5),
            ),
        )

    def _clear_missing(self, prefix: str, present: set[str]) -> None:
        """Clear the objects logged under prefix in the last frame but absent now."""
        for obj in self._shown.get(prefix, set()) - present:
            _emit(self.rec, f"{prefix}/{obj}", self.rr.Clear(recursive=True))
            for ent in [e for e in self._color if e.startswith(f"{prefix}/{obj}/")]:
                del self._color[ent]  # cleared: log the colour again when the object is back
        self._shown[prefix] = set(present)

    def _hypotheses_3d(self, prefix: str, hyps: tuple[PoseHypotheses, ...], status: dict | None, color=None) -> None:
        """Each hypothesis as the model's points under `prefix/<obj>/<j>` (camera frame of prefix's
        parent), the active branch green, the others grey (or all `color`)."""
        present = set()
        for h in hyps:
            obj = h.object
            if obj not in self.layout.models:
                continue
            present.add(obj)
            act = None if status is None else status.get(obj)
            for j, T in enumerate(h.poses):
                ent = f"{prefix}/{obj}/{j}"
                self._static_points(E.points(ent), obj)  # screen-size points: visible from a camera metres away
                self._pose(ent, T)
                c = color or (ACTIVE if act == j else INACTIVE)
                if self._color.get(ent) != c:
                    self._color[ent] = c
                    _emit(self.rec, E.points(ent), self.rr.Points3D.from_fields(colors=[c]))
                if h.covariances is not None and prefix == self._uncertainty_prefix:
                    self._ellipsoid(E.uncertainty(ent), h.covariances[j], c)
        self._clear_missing(prefix, present)

    @property
    def _uncertainty_prefix(self) -> str | None:
        """Where the hypotheses' uncertainty is drawn: under the focus back end's hypotheses only
        (the same hypotheses under every back end; one copy keeps the recording small)."""
        return E.hypotheses(self.layout.focus) if self.layout.focus else None

    def _ellipsoid(self, entity: str, cov: np.ndarray, color) -> None:
        """The 1-sigma ellipsoid of a hypothesis's position (the covariance's translation block, in
        its object frame): a tight hypothesis draws a small one, a loose one a large one."""
        vals, vecs = np.linalg.eigh(np.asarray(cov)[3:, 3:])
        if np.linalg.det(vecs) < 0:
            vecs[:, 0] = -vecs[:, 0]
        from workbench.core.geometry import matrix_to_quat

        q = matrix_to_quat(vecs)  # w, x, y, z
        _emit(
            self.rec,
            entity,
            self.rr.Ellipsoids3D(
                half_sizes=[np.sqrt(np.clip(vals, 0, None))], quaternions=[[q[1], q[2], q[3], q[0]]], colors=[color], fill_mode="MajorWireframe"
            ),
        )

    def _hypotheses_2d(self, backend: str, hyps: tuple[PoseHypotheses, ...], K: CameraIntrinsics, status: dict) -> None:
        """Hypotheses projected onto the image; the active branch green, the others grey."""
        prefix = E.image_hypotheses(backend)
        present = set()
        for h in hyps:
            obj, poses = h.object, h.poses
            if obj not in self.layout.models:
                continue
            pts = self.layout.models[obj].points_2d
            pc = np.einsum("nij,mj->nmi", poses[:, :3, :3], pts) + poses[:, None, :3, 3]  # (N, M, 3)
            front = pc[..., 2] > IN_FRONT_M
            if not front.any():
                continue
            act = status.get(obj)
            branch = np.broadcast_to(np.arange(len(poses))[:, None], front.shape)[front]
            uv = K.project(pc[front])
            col = np.where((branch == act)[:, None], np.array(ACTIVE, np.uint8), np.array(INACTIVE, np.uint8))
            present.add(obj)
            _emit(
                self.rec,
                f"{prefix}/{obj}",
                self.rr.Points2D(uv.astype(np.float32), colors=col, class_ids=branch, radii=self.rr.Radius.ui_points(2.0)),
            )
        self._clear_missing(prefix, present)

    def _active(self, backend: str, active: dict) -> None:
        """The active branch of each observation as one point per frame (a line would join
        branches that are not neighbours); a switch shows as a jump between rows."""
        for obj, j in active.items():
            if j is None:
                continue
            ent = E.active(backend, obj)
            if ent not in self._static:
                self._static.add(ent)
                color = self.layout.models[obj].color if obj in self.layout.models else (200, 200, 200)
                _emit(self.rec, ent, self.rr.SeriesPoints(colors=[color], names=[obj], markers=["circle"], marker_sizes=[3.0]), static=True)
            self.cols.scalar(ent, self.frame, self.time, float(j))

    def _path(self, name: str, T_wc: np.ndarray) -> None:
        pts = self._paths.setdefault(name, [])
        pts.append(np.asarray(T_wc)[:3, 3].astype(np.float32))
        if len(pts) % self.layout.trajectory_every == 0:
            self._line(E.trajectory(name), np.array(pts), self._c(name))

    def _line(self, entity: str, positions: np.ndarray, color) -> None:
        if len(positions) >= 2:  # float32: the viewer rejects float64 line strips
            _emit(
                self.rec, entity, self.rr.LineStrips3D([np.asarray(positions, dtype=np.float32)], colors=[color], radii=self.rr.Radius.ui_points(1.5))
            )


def optimize_recording(path: Path) -> tuple[int, int] | None:
    """Compact a finished recording in place with `rerun rrd optimize` (merges the many small
    per-frame chunks: ~4x smaller). The original stays where optimisation fails. Returns the
    sizes before and after, or None."""
    job = Optimizing.start(path)
    return None if job is None else job.wait()


class Optimizing:
    """`rerun rrd optimize` of a finished recording, running while the caller does other work
    (the run's plots); `wait()` puts the result in place."""

    def __init__(self, path: Path, tmp: Path, proc):
        self.path, self.tmp, self.proc = path, tmp, proc

    @classmethod
    def start(cls, path: Path) -> Optimizing | None:
        """None where the `rerun` executable is missing or does not start."""
        import shutil
        import subprocess
        import sys

        exe = Path(sys.executable).parent / "rerun"
        exe_name = str(exe) if exe.exists() else shutil.which("rerun")
        if exe_name is None:
            return None
        tmp = path.with_suffix(".optimizing.rrd")
        try:
            proc = subprocess.Popen([exe_name, "rrd", "optimize", str(path), "-o", str(tmp)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError:
            return None
        return cls(path, tmp, proc)

    def wait(self, timeout: float = 3600) -> tuple[int, int] | None:
        """The sizes before and after, the optimised file in place; None (the original kept) if it failed."""
        import subprocess

        try:
            code = self.proc.wait(timeout=timeout)
            if code != 0 or not self.tmp.is_file() or self.tmp.stat().st_size == 0:
                self.tmp.unlink(missing_ok=True)
                return None
            before, after = self.path.stat().st_size, self.tmp.stat().st_size
            self.tmp.replace(self.path)  # atomic: a reader sees the old or the new file, never half of one
            return before, after
        except (OSError, subprocess.SubprocessError):
            self.cancel()
            return None

    def cancel(self) -> None:
        """Stop it (the run is ending another way); the original stays."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.tmp.unlink(missing_ok=True)
