"""Rerun logging: the blueprint and one small `log_*` function per entity. Reads results, computes nothing
beyond placing points for display.

Timelines: `frame` (sequence) and `time` (the dataset's timestamps, where it has them).
Entity tree:
  world/ground_truth/camera                    ground-truth camera pose
  world/ground_truth/camera/image              pinhole; rgb (JPEG), boxes (class labels)
  world/ground_truth/camera/depth              half-resolution pinhole; depth (16-bit PNG, mm)
  world/ground_truth/camera/image/hypotheses/<backend>/<obj>   hypotheses projected on the image, coloured by status
  world/ground_truth/objects/<obj>             ground-truth object poses and model points
  world/ground_truth/trajectory                ground-truth camera path
  world/odometry_input/trajectory              the odometry given to the back ends, anchored at the first camera
  world/ground_truth/camera/hypotheses_frontend/<obj>/<j>   front-end hypotheses placed by the ground-truth camera (hidden unless --icp)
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
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from workbench.records import CameraIntrinsics, Frame, ObjectModel, PoseHypotheses

APP_ID = "workbench"
IMAGE = "world/ground_truth/camera/image"
DEPTH = "world/ground_truth/camera/depth"
ACTIVE = (40, 220, 60)
INACTIVE = (150, 150, 150)
BEFORE_ICP = (250, 160, 40)
BACKEND_COLORS = {
    "max-mixture": (230, 60, 60),
    "averaging": (60, 130, 230),
    "random": (240, 170, 40),
    "single": (150, 80, 200),
    "oracle": (60, 180, 90),
    "odometry": (120, 120, 120),
    "hybrid": (230, 90, 190),
    "ground_truth": (20, 20, 20),
    "odometry_input": (170, 170, 170),
}


ERROR_SERIES = (("camera_translation_m", "Camera translation error (m)"), ("camera_rotation_deg", "Camera rotation error (°)"),
                ("landmark_m", "Landmark translation error (m)"))


def blueprint(backends: tuple[str, ...] = (), focus: str | None = None, show_frontend: bool = False, objects: list | None = None) -> rrb.Blueprint:
    """The default layout, built for "where did ambiguity break the run?": the 3D view shows the
    objects, hypotheses and trajectories of the back end in focus (the others and the depth cloud
    are in the tree, hidden: one click shows them), the image with the hypotheses projected, the
    errors one quantity per plot, the focus back end's active branch per object as points, the
    log, on the `frame` timeline, paused. objects: world positions of the objects (ground-truth
    landmarks), where the 3D eye looks."""
    hidden = {DEPTH: rrb.EntityBehavior(visible=False)}
    hidden |= {f"world/{b}": rrb.EntityBehavior(visible=False) for b in backends if b != focus}
    if not show_frontend:  # the front end's hypotheses before ICP: only worth showing with --icp
        hidden["world/ground_truth/camera/hypotheses_frontend"] = rrb.EntityBehavior(visible=False)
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


class RecordingProcess:
    """A RecordingStream that lives in a child process, fed through a pipe.

    Why: a .rrd file is only valid (`rerun rrd verify`) once its writer closes it. If the run is
    killed (SIGKILL), the pipe's write end closes, the child reads everything already sent,
    closes the file properly and exits: the recording keeps every frame sent before the kill.
    The child ignores SIGINT so that Ctrl-C reaches only the run (which finishes its frame).
    """

    def __init__(self, path: Path, connect_url: str | None = None, serve: bool = False, layout: dict | None = None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # a clean interpreter: no torch, EGL or gtsam state copied
        r, self._w = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_writer_main, args=(r, str(path), connect_url, serve, layout or {}), daemon=False, name="rrd-writer")
        self._proc.start()
        r.close()
        self.dead = False
        self._buffer: list = []

    def _send(self, msg) -> None:
        if self.dead:
            return
        try:
            self._w.send(msg)
        except (BrokenPipeError, OSError):
            # The writer died (e.g. a script without `if __name__ == "__main__":` cannot spawn it):
            # say so once and let the run go on without its recording rather than lose the run.
            self.dead = True
            logging.getLogger("workbench.record").error(
                "the recording writer process stopped (exit code %s); the run goes on without recording.rrd", self._proc.exitcode
            )

    # Messages are buffered and cross the pipe once per flush (once per frame): one write instead
    # of ~150; a frame is on its way to the file when the run moves on to the next one.
    def log(self, entity: str, archetype, static: bool = False) -> None:
        self._buffer.append(("log", entity, _encode(archetype), static))

    def set_time(self, timeline: str, **kw) -> None:
        self._buffer.append(("time", timeline, kw))

    def flush(self) -> None:
        self._buffer.append(("flush",))
        batch, self._buffer = self._buffer, []
        self._send(("batch", batch))

    def close(self, timeout: float = 600) -> None:
        self.flush()
        try:
            self._w.send(("close",))
            self._w.close()
        except OSError:
            pass
        self._proc.join(timeout)


# Archetypes cross the pipe as their component batches in Arrow IPC: pickling pyarrow arrays drops
# the nullability of nested fields, and the viewer then refuses e.g. Points3D positions (seen with
# rerun-sdk 0.41 / pyarrow 26: nothing drawn, no error in the SDK).
def _ipc_bytes(array) -> bytes:
    import pyarrow as pa

    rb = pa.record_batch([array], names=["v"])
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, rb.schema) as w:
        w.write_batch(rb)
    return sink.getvalue().to_pybytes()


def _encode(archetype) -> list[tuple[str, str | None, str | None, bytes]]:
    out = []
    for c in archetype.as_component_batches():
        d = c.component_descriptor()
        out.append((d.component, d.archetype, d.component_type, _ipc_bytes(c.as_arrow_array())))
    return out


class _Batch:
    def __init__(self, array) -> None:
        self._array = array

    def as_arrow_array(self):
        return self._array


def _decode(encoded: list[tuple[str, str | None, str | None, bytes]]) -> list:
    import pyarrow as pa
    from rerun._baseclasses import ComponentDescriptor, DescribedComponentBatch

    out = []
    for component, archetype, component_type, data in encoded:
        arr = pa.ipc.open_stream(data).read_next_batch().column(0)
        out.append(DescribedComponentBatch(_Batch(arr), ComponentDescriptor(component, archetype=archetype, component_type=component_type)))
    return out


def _writer_main(conn, path: str, connect_url: str | None, serve: bool, layout: dict) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    rec = rr.RecordingStream(APP_ID)
    sinks = [rr.FileSink(path)]
    if connect_url is not None:
        sinks.append(rr.GrpcSink(connect_url) if connect_url else rr.GrpcSink())
    if serve:
        sinks.append(rr.GrpcServerSink())
    rec.set_sinks(*sinks)
    rec.send_blueprint(blueprint(**layout))
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            for m in msg[1] if msg[0] == "batch" else [msg]:
                kind = m[0]
                if kind == "log":
                    rec.log(m[1], _decode(m[2]), static=m[3])
                elif kind == "time":
                    rec.set_time(m[1], **m[2])
                elif kind == "flush":
                    rec.flush()
    except (EOFError, OSError):
        pass  # the run ended without closing (killed): keep what arrived
    finally:
        rec.flush()
        rec.disconnect()


class Recorder:
    """The recording (in its writer process) plus what has been logged statically."""

    def __init__(self, path: Path, connect_url: str | None = None, serve: bool = False, image_backend: str | None = None, points_per_hypothesis: int = 100, points_2d: int = 40,
                 backends: tuple[str, ...] = (), show_frontend: bool = False, objects: list | None = None):  # fmt: skip
        path.parent.mkdir(parents=True, exist_ok=True)
        layout = {"backends": tuple(backends), "focus": image_backend, "show_frontend": show_frontend, "objects": objects}
        self.rec = RecordingProcess(path, connect_url, serve, layout)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.n_points = points_per_hypothesis
        self.n_points_2d = points_2d
        self.image_backend = image_backend
        self._static: set[str] = set()
        self._shown: dict[str, set[str]] = {}  # entity prefix -> objects shown in the last frame

    def close(self) -> None:
        self.rec.close()

    def subset(self, model: ObjectModel) -> np.ndarray:
        return model.points[:: max(1, len(model.points) // self.n_points)]

    def static_points(self, entity: str, model: ObjectModel, label: str, color=None, radius=None, colored: bool = True) -> None:
        """colored=False: the colour is logged per frame (static data would shadow it)."""
        if entity in self._static:
            return
        self._static.add(entity)
        r = 0.006 * max(model.diameter, 0.05) if radius is None else radius
        colors = (color or model.color) if colored else None
        self.rec.log(entity, rr.Points3D(self.subset(model), radii=r, colors=colors, labels=[label], show_labels=False), static=True)

    def clear_missing(self, prefix: str, present: set[str]) -> None:
        """Clear the objects logged under prefix in the last frame but absent now."""
        for obj in self._shown.get(prefix, set()) - present:
            self.rec.log(f"{prefix}/{obj}", rr.Clear(recursive=True))
        self._shown[prefix] = set(present)


def _transform(T: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def set_frame_time(r: Recorder, frame: Frame) -> None:
    r.rec.set_time("frame", sequence=frame.index)
    if frame.timestamp is not None:
        r.rec.set_time("time", duration=float(frame.timestamp))


def log_models(r: Recorder, models: dict[str, ObjectModel]) -> None:
    for name, m in models.items():
        r.static_points(f"world/ground_truth/objects/{name}/points", m, name)


def log_camera(r: Recorder, K: CameraIntrinsics, T_wc: np.ndarray | None) -> None:
    if "pinhole" not in r._static:
        r._static.add("pinhole")
        r.rec.log(IMAGE, rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5), static=True)
    if T_wc is not None:
        r.rec.log("world/ground_truth/camera", _transform(T_wc))


def log_image(r: Recorder, rgb: np.ndarray, quality: int = 80) -> None:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if ok:
        r.rec.log(f"{IMAGE}/rgb", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))


def log_depth(r: Recorder, depth: np.ndarray, K: CameraIntrinsics, step: int = 2) -> None:
    """Depth as a 16-bit PNG in millimetres, every `step`-th pixel (keeps recordings small), under
    its own pinhole of that resolution so that the 3D view back-projects it correctly."""
    if "depth_pinhole" not in r._static:
        r._static.add("depth_pinhole")
        Kd = K.K.copy()
        Kd[:2] /= step
        r.rec.log(DEPTH, rr.Pinhole(image_from_camera=Kd, resolution=[K.width // step, K.height // step], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3), static=True)
    d = np.clip(np.rint(depth[::step, ::step] * 1000.0), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", d)
    if ok:
        r.rec.log(f"{DEPTH}/depth", rr.EncodedDepthImage(blob=buf.tobytes(), media_type="image/png", meter=1000.0))


def log_detections(r: Recorder, frame: Frame, models: dict[str, ObjectModel]) -> None:
    if not frame.detections:
        r.rec.log(f"{IMAGE}/boxes", rr.Clear(recursive=False))
        return
    boxes = np.array([d.box for d in frame.detections], dtype=np.float32)
    colors = [models[d.object].color if d.object in models else (255, 255, 255) for d in frame.detections]
    r.rec.log(f"{IMAGE}/boxes", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=[d.object for d in frame.detections], colors=colors, radii=rr.Radius.ui_points(1.5)))


def log_ground_truth_objects(r: Recorder, frame: Frame) -> None:
    if frame.gt_camera_pose is None:
        return
    for name, T_co in frame.gt_object_poses.items():
        r.rec.log(f"world/ground_truth/objects/{name}", _transform(frame.gt_camera_pose @ T_co))


def log_path(r: Recorder, entity: str, positions: np.ndarray, color: tuple[int, int, int]) -> None:
    if len(positions) >= 2:
        # float32: the viewer rejects float64 line strips
        r.rec.log(entity, rr.LineStrips3D([np.asarray(positions, dtype=np.float32)], colors=[color], radii=rr.Radius.ui_points(1.5)))


def log_estimate_camera(r: Recorder, backend: str, T_wc: np.ndarray) -> None:
    r.rec.log(f"world/{backend}/camera", _transform(T_wc))


def log_hypotheses(r: Recorder, prefix: str, hyps: list[PoseHypotheses], models: dict[str, ObjectModel], status: dict[str, int | None] | None, color=None) -> None:
    """Each hypothesis as the model's points under `prefix/<obj>/<j>` (camera frame of prefix's parent).
    status: object -> active branch (green) for back ends that have one; others grey."""
    present = set()
    for h in hyps:
        if h.object not in models:
            continue
        present.add(h.object)
        m = models[h.object]
        act = None if status is None else status.get(h.object)
        for j, T in enumerate(h.poses):
            ent = f"{prefix}/{h.object}/{j}"
            # screen-size points: a hypothesis stays visible from a camera metres away
            r.static_points(f"{ent}/points", m, f"{h.object} #{j}", None, rr.Radius.ui_points(2.5), colored=False)
            r.rec.log(ent, _transform(T))
            c = color or (ACTIVE if act == j else INACTIVE)
            r.rec.log(f"{ent}/points", rr.Points3D.from_fields(colors=[c]))
    r.clear_missing(prefix, present)


def log_hypotheses_2d(r: Recorder, backend: str, hyps: list[PoseHypotheses], models: dict[str, ObjectModel], K: CameraIntrinsics, status: dict[str, int | None]) -> None:
    """Hypotheses projected onto the image; the active branch green, the others grey."""
    prefix = f"{IMAGE}/hypotheses/{backend}"
    present = set()
    for h in hyps:
        if h.object not in models:
            continue
        m = models[h.object]
        pts = m.points[:: max(1, len(m.points) // r.n_points_2d)]
        uv, col, lab = [], [], []
        act = status.get(h.object)
        for j, T in enumerate(h.poses):
            pc = pts @ T[:3, :3].T + T[:3, 3]
            pc = pc[pc[:, 2] > 1e-3]
            uv.append(K.project(pc))
            col.append(np.tile(ACTIVE if act == j else INACTIVE, (len(pc), 1)))
            lab.append(np.full(len(pc), j))
        if not uv:
            continue
        present.add(h.object)
        r.rec.log(f"{prefix}/{h.object}", rr.Points2D(np.vstack(uv).astype(np.float32), colors=np.vstack(col).astype(np.uint8), class_ids=np.concatenate(lab), radii=rr.Radius.ui_points(2.0)))
    r.clear_missing(prefix, present)


def log_active(r: Recorder, backend: str, status: dict[str, int | None], models: dict[str, ObjectModel]) -> None:
    """The active branch of each observation as one point per frame (a line would join branches
    that are not neighbours); a switch shows as a jump between rows."""
    for obj, j in status.items():
        if j is None:
            continue
        ent = f"active/{backend}/{obj}"
        if ent not in r._static:
            r._static.add(ent)
            color = models[obj].color if obj in models else (200, 200, 200)
            r.rec.log(ent, rr.SeriesPoints(colors=[color], names=[obj], markers=["circle"], marker_sizes=[3.0]), static=True)
        r.rec.log(ent, rr.Scalars(float(j)))


def log_landmarks(r: Recorder, backend: str, landmarks: dict[str, np.ndarray], models: dict[str, ObjectModel], final: bool = False) -> None:
    base = f"world/{backend}/{'final/' if final else ''}landmarks"
    for name, T in landmarks.items():
        r.rec.log(f"{base}/{name}", _transform(T))
        if name in models:
            r.static_points(f"{base}/{name}/points", models[name], f"{backend} {name}", BACKEND_COLORS.get(backend))


def log_errors(r: Recorder, backend: str, rot_deg: float | None, trans_m: float | None, landmark_m: float | None) -> None:
    """One plot per quantity (units differ), one series per back end in its 3D colour."""
    for key, v in (("camera_rotation_deg", rot_deg), ("camera_translation_m", trans_m), ("landmark_m", landmark_m)):
        if v is None or not np.isfinite(v):
            continue
        ent = f"errors/{key}/{backend}"
        if ent not in r._static:
            r._static.add(ent)
            r.rec.log(ent, rr.SeriesLines(colors=[BACKEND_COLORS.get(backend, (0, 0, 0))], names=[backend], widths=[1.5]), static=True)
        r.rec.log(ent, rr.Scalars(float(v)))


def log_text(r: Recorder, text: str, level: str = "INFO") -> None:
    r.rec.log("log", rr.TextLog(text, level=level))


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
