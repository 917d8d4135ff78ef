"""The Rerun recording (.rrd): the default blueprint and the writer that logs FrameResults.

The run hands each frame's `FrameResult` to `Recorder.log_frame`, which turns it into plain arrays
and sends them to a writer process; all Rerun work (archetypes, encoding, JPEG/PNG) happens
there, off the run's critical path. Transforms and scalars are buffered in the writer and sent
as columns (`send_columns`, one call per entity for many frames); what does not change between
frames (a static object's pose, a hypothesis's colour) is logged when it changes only.

Timelines: `frame` (sequence) and `time` (the dataset's timestamps, where it has them).
Entity tree:
  world/ground_truth/camera                    ground-truth camera pose
  world/ground_truth/camera/image              pinhole; rgb (JPEG), boxes (class labels)
  world/ground_truth/camera/depth              half-resolution pinhole; depth (16-bit PNG, mm)
  world/ground_truth/camera/image/hypotheses/<backend>/<obj>   hypotheses projected on the image, coloured by status
  world/ground_truth/objects/<obj>             ground-truth object poses and model points
  world/ground_truth/trajectory                ground-truth camera path
  world/odometry_input/trajectory              the odometry given to the back ends, anchored at the first camera
  world/ground_truth/camera/hypotheses_frontend/<obj>/<j>   with --icp: the front end's hypotheses before ICP, placed by the ground-truth camera
  world/<backend>/camera                       the back end's online camera estimate after each update
  world/<backend>/camera/hypotheses/<obj>/<j>  hypotheses placed by that estimate; colour = status, label = branch
  world/<backend>/landmarks/<obj>              online landmark estimates; final/ the smoothed result at the end
  world/<backend>/trajectory                   the whole optimised trajectory (every few frames and at the end)
  active/<backend>/<obj>                       active component (branch index) of each new observation, as points
  errors/{camera_translation_m,camera_rotation_deg,landmark_m}/<backend>   per-frame errors against ground truth
  log                                          text log: skipped frames, warnings, component switches
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.records import CameraIntrinsics, FrameResult, ObjectModel

APP_ID = "workbench"
IMAGE = "world/ground_truth/camera/image"
DEPTH = "world/ground_truth/camera/depth"
ACTIVE = (40, 220, 60)
INACTIVE = (150, 150, 150)
BEFORE_ICP = (250, 160, 40)
ERROR_SERIES = (("camera_translation_m", "Camera translation error (m)"), ("camera_rotation_deg", "Camera rotation error (°)"),
                ("landmark_m", "Landmark translation error (m)"))  # fmt: skip

log = logging.getLogger("workbench.rrd")


def blueprint(backends: tuple[str, ...] = (), focus: str | None = None, objects: list | None = None):
    """The default layout, built for "where did ambiguity break the run?": the 3D view shows the
    objects, hypotheses and trajectories of the back end in focus (the others and the depth cloud
    are in the tree, hidden: one click shows them), the image with the hypotheses projected, the
    errors one quantity per plot, the focus back end's active branch per object as points, the
    log, on the `frame` timeline, paused. objects: world positions of the objects (ground-truth
    landmarks), where the 3D eye looks."""
    import rerun.blueprint as rrb

    hidden = {DEPTH: rrb.EntityBehavior(visible=False)}
    hidden |= {f"world/{b}": rrb.EntityBehavior(visible=False) for b in backends if b != focus}
    eye = None
    if objects:
        c = np.mean(objects, axis=0)
        d = max(2.5 * float(np.max(np.linalg.norm(np.asarray(objects) - c, axis=1))), 1.0)
        eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(c + np.array([d, -d, 0.8 * d])).tolist(), look_target=c.tolist(), eye_up=[0.0, 0.0, 1.0])
    plots = [rrb.TimeSeriesView(name=title, origin=f"errors/{key}") for key, title in ERROR_SERIES]
    right = [rrb.Spatial2DView(name="Image + hypotheses", origin=IMAGE), *plots]
    if focus is not None:
        right.append(rrb.TimeSeriesView(name=f"Active branch per object ({focus})", origin=f"active/{focus}"))
    right.append(rrb.TextLogView(name="Log", origin="log"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name=f"3D: objects, hypotheses, {focus or 'estimates'}", origin="world", overrides=hidden, eye_controls=eye),
            rrb.Vertical(*right, row_shares=[4] + [2] * (len(right) - 2) + [2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", play_state="paused", state="collapsed"),
        collapse_panels=True,
    )


@dataclass
class Layout:
    """What the writer needs to know once: the back ends and their colours, the models, the camera."""

    backends: tuple[str, ...] = ()
    focus: str | None = None  # the back end shown in 3D and projected on the image
    colors: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # back end / trajectory -> colour
    show_frontend: bool = False  # log the front end's hypotheses before ICP too (with --icp)
    objects: list | None = None  # ground-truth landmark positions (the 3D eye)
    models: dict[str, dict] = field(default_factory=dict)  # name -> points (3D subset), points_2d, color, diameter
    intrinsics: CameraIntrinsics | None = None
    depth_step: int = 2  # depth is logged at 1/depth_step resolution (keeps recordings small)
    trajectory_every: int = 10  # frames between whole-trajectory logs
    columns_every: int = 50  # frames of transforms / scalars buffered before one send_columns per entity
    columns_seconds: float | None = None  # ... or this long (set for a live viewer, so that it lags at most about this much)


def layout_models(models: dict[str, ObjectModel], points_3d: int = 100, points_2d: int = 40) -> dict[str, dict]:
    return {n: {"points": m.points[:: max(1, len(m.points) // points_3d)].astype(np.float32),
                "points_2d": m.points[:: max(1, len(m.points) // points_2d)].astype(np.float64),
                "color": tuple(int(c) for c in m.color), "diameter": float(m.diameter)} for n, m in models.items()}  # fmt: skip


class Recorder:
    """The run's side of the recording: turns results into plain arrays for the writer process.

    Why a process: a .rrd file is only valid (`rerun rrd verify`) once its writer closes it. If
    the run is killed (SIGKILL), the pipe's write end closes, the writer reads everything already
    sent, logs what it buffered, closes the file properly and exits: the recording keeps every
    frame sent before the kill. The writer ignores SIGINT so that Ctrl-C reaches only the run.
    in_process=True logs in this process instead (no kill safety; tests, debugging).
    hold: the run folder's lock (`workbench.runlock.FolderLock.inherit()`), kept by the writer until
    it exits: a killed run's folder stays locked while its recording is still being closed.
    """

    def __init__(self, path: Path, layout: Layout, connect_url: str | None = None, serve: bool = False, in_process: bool = False, hold=None):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if connect_url is not None or serve:
            layout.columns_seconds = 0.5  # a live viewer should not wait for a whole batch
        self.layout = layout
        self.path = path
        self.dead = False
        self._frames = 0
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

    def _send(self, msg: tuple) -> None:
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
        self._send(("text", text, level))

    def log_frame(self, res: FrameResult) -> None:
        """One frame, on its way to the file when the run moves on (one pipe message)."""
        f, step = res.frame, self.layout.depth_step
        msg = {
            "frame": f.index,
            "time": f.timestamp,
            "K": f.intrinsics,
            "gt_camera": f.gt_camera_pose,
            "rgb": f.rgb,
            "depth": None if f.depth is None else np.ascontiguousarray(f.depth[::step, ::step]),
            "boxes": [(d.object, d.box) for d in f.detections],
            "gt_objects": {n: f.gt_camera_pose @ T for n, T in f.gt_object_poses.items()} if f.gt_camera_pose is not None else {},
            "frontend": [(h.object, h.poses) for h in res.frontend],
            "refined": res.icp is not None,
            "hypotheses": [(h.object, h.poses) for h in res.hypotheses],
            "odometry_camera": res.odometry_camera,
            "steps": {n: {"camera": s.camera, "landmarks": s.landmarks, "active": s.active, "has_branches": s.has_branches,
                          "switches": [(e.frame, e.object, e.observed_at, e.old, e.new) for e in s.switches],
                          "errors": (s.errors.camera_translation_m, s.errors.camera_rotation_deg, s.errors.landmark_m)}
                      for n, s in res.steps.items()},
        }  # fmt: skip
        self._send(("frame", msg))

    def log_final(self, trajectories: dict[str, np.ndarray], landmarks: dict[str, dict[str, np.ndarray]]) -> None:
        """Each back end's final smoothed trajectory (positions) and landmarks."""
        self._send(("final", trajectories, landmarks))

    def close(self, timeout: float = 600) -> str | None:
        """Finish the recording; returns why it is incomplete (its writer process died or hung), or None."""
        if self._writer is not None:
            self._writer.close()
            return None
        try:
            self._w.send(("close",))
            self._w.close()
        except OSError:
            pass
        self._proc.join(timeout)
        if self.dead or self._proc.exitcode != 0:
            code = self._proc.exitcode
            return f"the recording writer process {'did not finish' if code is None else f'stopped with exit code {code}'} before the end of the run: {self.path} is incomplete"
        return None


def _open_stream(path: str, connect_url: str | None, serve: bool):
    import rerun as rr

    rec = rr.RecordingStream(APP_ID)
    sinks = [rr.FileSink(path)]
    if connect_url is not None:
        sinks.append(rr.GrpcSink(connect_url) if connect_url else rr.GrpcSink())
    if serve:
        sinks.append(rr.GrpcServerSink())
    rec.set_sinks(*sinks)
    return rec


def _writer_main(conn, path: str, connect_url: str | None, serve: bool, layout: Layout, hold: int | None = None) -> None:
    import signal

    # hold: the run folder's lock descriptor, left open on purpose: it is let go when this process exits
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    writer = _Writer(_open_stream(path, connect_url, serve), layout)
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            writer.handle(msg)
    except (EOFError, OSError):
        pass  # the run ended without closing (killed): keep what arrived
    finally:
        writer.close()


def _emit(rec, entity: str, archetype, static: bool = False) -> None:
    """Every `log` of the writer goes through here (the browser test breaks it on purpose)."""
    rec.log(entity, archetype, static=static)


class _Columns:
    """Per-entity buffers of transforms and scalars, sent with send_columns."""

    def __init__(self) -> None:
        self.transforms: dict[str, tuple[list, list, list]] = {}  # entity -> (frames, times, 4x4s)
        self.scalars: dict[str, tuple[list, list, list]] = {}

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

    def __init__(self, rec, layout: Layout):
        import rerun as rr

        self.rr, self.rec, self.layout = rr, rec, layout
        self.cols = _Columns()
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
        rec.send_blueprint(blueprint(layout.backends, layout.focus, layout.objects))
        _emit(rec, "world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for name in layout.models:  # the ground truth's colour, as its trajectory: estimates wear their back end's
            self._static_points(f"world/ground_truth/objects/{name}/points", name, self._c("ground_truth"), self._model_radius(name))
        for key, _ in ERROR_SERIES:
            for b in layout.backends:
                _emit(rec, f"errors/{key}/{b}", rr.SeriesLines(colors=[self._c(b)], names=[b], widths=[1.5]), static=True)

    def _model_radius(self, obj: str) -> float:
        """Model points (ground truth, landmark estimates) in world units: small beside the hypotheses."""
        return 0.006 * max(self.layout.models[obj]["diameter"], 0.05) if obj in self.layout.models else 0.01

    def _c(self, name: str) -> tuple[int, int, int]:
        return tuple(self.layout.colors.get(name, (0, 0, 0)))

    # -- messages -------------------------------------------------------------------------
    def handle(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "frame":
            self._frame(msg[1])
        elif kind == "text":
            _emit(self.rec, "log", self.rr.TextLog(msg[1], level=msg[2]))
        elif kind == "final":
            self._final(msg[1], msg[2])

    def close(self) -> None:
        self.cols.send(self.rec)
        self.rec.flush()
        self.rec.disconnect()

    def _frame(self, m: dict) -> None:
        rr, rec, L = self.rr, self.rec, self.layout
        self.frame, self.time = m["frame"], m["time"]
        rec.set_time("frame", sequence=self.frame)
        if self.time is not None:
            rec.set_time("time", duration=float(self.time))
        K = m["K"] or L.intrinsics
        self._pinholes(K)
        gt = m["gt_camera"]
        if gt is not None:
            self._pose("world/ground_truth/camera", gt)
        if m["rgb"] is not None:
            self._image(m["rgb"])
        if m["depth"] is not None:
            self._depth(m["depth"])
        self._boxes(m["boxes"])
        for name, T in m["gt_objects"].items():
            self._pose_on_change(f"world/ground_truth/objects/{name}", T)
        if gt is not None:
            if L.show_frontend:  # the front end's hypotheses before ICP: the back ends' copy shows them otherwise
                self._hypotheses_3d("world/ground_truth/camera/hypotheses_frontend", m["frontend"], None, BEFORE_ICP)
            self._path("ground_truth", gt)
        if m["odometry_camera"] is not None:
            self._path("odometry_input", m["odometry_camera"])
        for name, s in m["steps"].items():
            self._pose(f"world/{name}/camera", s["camera"])
            self._path(name, s["camera"])
            self._active(name, s["active"])
            if s["has_branches"]:  # per-branch status exists for max-mixture and hybrid only
                self._hypotheses_3d(f"world/{name}/camera/hypotheses", m["hypotheses"], s["active"])
            if name == L.focus and K is not None:
                self._hypotheses_2d(name, m["hypotheses"], K, s["active"])
            for obj, T in s["landmarks"].items():
                self._pose_on_change(f"world/{name}/landmarks/{obj}", T)
                self._static_points(f"world/{name}/landmarks/{obj}/points", obj, self._c(name), self._model_radius(obj))
            for f_now, obj, at, old, new in s["switches"]:
                _emit(rec, "log", rr.TextLog(f"frame {f_now}: {name}: {obj} (observed at frame {at}) switched from branch {old} to {new}", level="INFO"))
            for (key, _), v in zip(ERROR_SERIES, s["errors"]):
                if v is not None and np.isfinite(v):
                    self.cols.scalar(f"errors/{key}/{name}", self.frame, self.time, float(v))
        self._frames_buffered += 1
        late = L.columns_seconds is not None and time.monotonic() - self._last_send > L.columns_seconds
        if self._frames_buffered >= L.columns_every or late:
            self.cols.send(rec)
            self._frames_buffered, self._last_send = 0, time.monotonic()
            rec.flush()  # no flush per frame: the writer outlives a killed run and writes what it holds

    def _final(self, trajectories: dict[str, np.ndarray], landmarks: dict[str, dict[str, np.ndarray]]) -> None:
        for name, pos in trajectories.items():
            self._line(f"world/{name}/trajectory", pos, self._c(name))
        for name, lms in landmarks.items():
            for obj, T in lms.items():
                self._pose(f"world/{name}/final/landmarks/{obj}", T)
                self._static_points(f"world/{name}/final/landmarks/{obj}/points", obj, self._c(name), self._model_radius(obj))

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
        _emit(self.rec, entity, self.rr.Points3D(m["points"], radii=r, colors=color, labels=[obj], show_labels=False), static=True)

    def _pinholes(self, K: CameraIntrinsics | None) -> None:
        if K is None or K == self._K:
            return
        rr, s = self.rr, self.layout.depth_step
        # per frame where the camera changes (BOP: per image); never static, which would shadow later ones
        _emit(self.rec, IMAGE, rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5))
        Kd = K.K.copy()
        Kd[:2] /= s
        _emit(self.rec, DEPTH, rr.Pinhole(image_from_camera=Kd, resolution=[K.width // s, K.height // s], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
        self._K = K

    def _image(self, rgb: np.ndarray, quality: int = 80) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            _emit(self.rec, f"{IMAGE}/rgb", self.rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def _depth(self, depth: np.ndarray) -> None:
        """Depth as a 16-bit PNG in millimetres, under its own pinhole of that resolution so that
        the 3D view back-projects it correctly."""
        import cv2

        d = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
        ok, buf = cv2.imencode(".png", d)
        if ok:
            _emit(self.rec, f"{DEPTH}/depth", self.rr.EncodedDepthImage(blob=buf.tobytes(), media_type="image/png", meter=1000.0))

    def _boxes(self, boxes: list) -> None:
        rr = self.rr
        if not boxes:
            _emit(self.rec, f"{IMAGE}/boxes", rr.Clear(recursive=False))
            return
        models = self.layout.models
        colors = [models[o]["color"] if o in models else (255, 255, 255) for o, _ in boxes]
        _emit(self.rec, f"{IMAGE}/boxes", rr.Boxes2D(array=np.array([b for _, b in boxes], dtype=np.float32), array_format=rr.Box2DFormat.XYXY,
                                                     labels=[o for o, _ in boxes], colors=colors, radii=rr.Radius.ui_points(1.5)))  # fmt: skip

    def _clear_missing(self, prefix: str, present: set[str]) -> None:
        """Clear the objects logged under prefix in the last frame but absent now."""
        for obj in self._shown.get(prefix, set()) - present:
            _emit(self.rec, f"{prefix}/{obj}", self.rr.Clear(recursive=True))
            for ent in [e for e in self._color if e.startswith(f"{prefix}/{obj}/")]:
                del self._color[ent]  # cleared: log the colour again when the object is back
        self._shown[prefix] = set(present)

    def _hypotheses_3d(self, prefix: str, hyps: list, status: dict | None, color=None) -> None:
        """Each hypothesis as the model's points under `prefix/<obj>/<j>` (camera frame of prefix's
        parent), the active branch green, the others grey (or all `color`)."""
        present = set()
        for obj, poses in hyps:
            if obj not in self.layout.models:
                continue
            present.add(obj)
            act = None if status is None else status.get(obj)
            for j, T in enumerate(poses):
                ent = f"{prefix}/{obj}/{j}"
                self._static_points(f"{ent}/points", obj)  # screen-size points: visible from a camera metres away
                self._pose(ent, T)
                c = color or (ACTIVE if act == j else INACTIVE)
                if self._color.get(ent) != c:
                    self._color[ent] = c
                    _emit(self.rec, f"{ent}/points", self.rr.Points3D.from_fields(colors=[c]))
        self._clear_missing(prefix, present)

    def _hypotheses_2d(self, backend: str, hyps: list, K: CameraIntrinsics, status: dict) -> None:
        """Hypotheses projected onto the image; the active branch green, the others grey."""
        prefix = f"{IMAGE}/hypotheses/{backend}"
        present = set()
        for obj, poses in hyps:
            if obj not in self.layout.models:
                continue
            pts = self.layout.models[obj]["points_2d"]
            pc = np.einsum("nij,mj->nmi", poses[:, :3, :3], pts) + poses[:, None, :3, 3]  # (N, M, 3)
            front = pc[..., 2] > 1e-3
            if not front.any():
                continue
            act = status.get(obj)
            branch = np.broadcast_to(np.arange(len(poses))[:, None], front.shape)[front]
            uv = K.project(pc[front])
            col = np.where((branch == act)[:, None], np.array(ACTIVE, np.uint8), np.array(INACTIVE, np.uint8))
            present.add(obj)
            _emit(self.rec, f"{prefix}/{obj}", self.rr.Points2D(uv.astype(np.float32), colors=col, class_ids=branch, radii=self.rr.Radius.ui_points(2.0)))
        self._clear_missing(prefix, present)

    def _active(self, backend: str, active: dict) -> None:
        """The active branch of each observation as one point per frame (a line would join
        branches that are not neighbours); a switch shows as a jump between rows."""
        for obj, j in active.items():
            if j is None:
                continue
            ent = f"active/{backend}/{obj}"
            if ent not in self._static:
                self._static.add(ent)
                color = self.layout.models[obj]["color"] if obj in self.layout.models else (200, 200, 200)
                _emit(self.rec, ent, self.rr.SeriesPoints(colors=[color], names=[obj], markers=["circle"], marker_sizes=[3.0]), static=True)
            self.cols.scalar(ent, self.frame, self.time, float(j))

    def _path(self, name: str, T_wc: np.ndarray) -> None:
        pts = self._paths.setdefault(name, [])
        pts.append(np.asarray(T_wc)[:3, 3].astype(np.float32))
        if len(pts) % self.layout.trajectory_every == 0:
            self._line(f"world/{name}/trajectory", np.array(pts), self._c(name))

    def _line(self, entity: str, positions: np.ndarray, color) -> None:
        if len(positions) >= 2:  # float32: the viewer rejects float64 line strips
            _emit(self.rec, entity, self.rr.LineStrips3D([np.asarray(positions, dtype=np.float32)], colors=[color], radii=self.rr.Radius.ui_points(1.5)))


def optimize_recording(path: Path) -> tuple[int, int] | None:
    """Compact a finished recording in place with `rerun rrd optimize` (merges the many small
    per-frame chunks: ~4x smaller). The original stays where optimisation fails. Returns the
    sizes before and after, or None."""
    import shutil
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "rerun"
    exe = str(exe) if exe.exists() else shutil.which("rerun")
    if exe is None:
        return None
    tmp = path.with_suffix(".optimizing.rrd")
    try:
        p = subprocess.run([exe, "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True, text=True, timeout=3600)
        if p.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
            tmp.unlink(missing_ok=True)
            return None
        before, after = path.stat().st_size, tmp.stat().st_size
        tmp.replace(path)  # atomic: a reader sees the old or the new file, never half of one
        return before, after
    except (OSError, subprocess.SubprocessError):
        tmp.unlink(missing_ok=True)
        return None
