"""Rerun logging: the blueprint and one small `log_*` function per entity. Reads results, computes nothing.

Entity tree:
  world/ground_truth/camera            ground-truth camera pose; .../image: pinhole, RGB (JPEG), depth, boxes
  world/ground_truth/objects/<name>    ground-truth object poses with their model points
  world/ground_truth/trajectory        ground-truth camera path so far
  world/odometry/trajectory            the odometry path (anchored at the first camera)
  world/<backend>/camera               the back end's online camera estimate after each update
  world/<backend>/trajectory           its online path; .../final_trajectory, .../landmarks/<name> at the end
  errors/<backend>/{rotation_deg,translation_m}   per-frame camera errors
  log                                  text log (skipped frames, warnings)
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from workbench.records import CameraIntrinsics, Frame, ObjectModel

APP_ID = "workbench"
IMAGE = "world/ground_truth/camera/image"


def blueprint(backends: list[str]) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="3D", origin="world"),
            rrb.Vertical(
                rrb.Spatial2DView(name="Image", origin=IMAGE),
                rrb.TimeSeriesView(name="Camera error", origin="errors"),
                rrb.TextLogView(name="Log", origin="log"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def open_recording(path: Path, backends: list[str], extra_sinks: tuple = (), recording_id: str | None = None) -> rr.RecordingStream:
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.set_sinks(rr.FileSink(str(path)), *extra_sinks)
    rec.send_blueprint(blueprint(backends))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def set_frame_time(rec: rr.RecordingStream, frame: Frame) -> None:
    rec.set_time("frame", sequence=frame.index)
    if frame.timestamp is not None:
        rec.set_time("time", duration=float(frame.timestamp))


def _transform(T: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def log_models(rec: rr.RecordingStream, models: dict[str, ObjectModel]) -> None:
    for name, m in models.items():
        pts = m.points[:: max(1, len(m.points) // 1000)]
        rec.log(f"world/ground_truth/objects/{name}/points", rr.Points3D(pts, colors=m.color, radii=0.004 * max(m.diameter, 0.1)), static=True)


def log_camera(rec: rr.RecordingStream, K: CameraIntrinsics, T_wc: np.ndarray | None) -> None:
    rec.log(IMAGE, rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.5))
    if T_wc is not None:
        rec.log("world/ground_truth/camera", _transform(T_wc))


def log_image(rec: rr.RecordingStream, rgb: np.ndarray, quality: int = 85) -> None:
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if ok:
        rec.log(f"{IMAGE}/rgb", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))


def log_depth(rec: rr.RecordingStream, depth: np.ndarray) -> None:
    # Millimetre uint16 keeps the recording small; 0 = no reading.
    rec.log(f"{IMAGE}/depth", rr.DepthImage(np.clip(depth * 1000.0, 0, 65535).astype(np.uint16), meter=1000.0))


def log_detections(rec: rr.RecordingStream, frame: Frame, models: dict[str, ObjectModel]) -> None:
    if not frame.detections:
        rec.log(f"{IMAGE}/boxes", rr.Clear(recursive=False))
        return
    boxes = np.array([d.box for d in frame.detections], dtype=np.float32)
    colors = [models[d.object].color if d.object in models else (255, 255, 255) for d in frame.detections]
    rec.log(f"{IMAGE}/boxes", rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=[d.object for d in frame.detections], colors=colors))


def log_ground_truth_objects(rec: rr.RecordingStream, frame: Frame) -> None:
    if frame.gt_camera_pose is None:
        return
    for name, T_co in frame.gt_object_poses.items():
        rec.log(f"world/ground_truth/objects/{name}", _transform(frame.gt_camera_pose @ T_co))


def log_path(rec: rr.RecordingStream, entity: str, positions: np.ndarray, color: tuple[int, int, int]) -> None:
    if len(positions) >= 2:
        rec.log(entity, rr.LineStrips3D([positions], colors=[color]))


def log_estimate_camera(rec: rr.RecordingStream, backend: str, T_wc: np.ndarray) -> None:
    rec.log(f"world/{backend}/camera", _transform(T_wc))


def log_errors(rec: rr.RecordingStream, backend: str, rot_deg: float, trans_m: float) -> None:
    rec.log(f"errors/{backend}/rotation_deg", rr.Scalars(rot_deg))
    rec.log(f"errors/{backend}/translation_m", rr.Scalars(trans_m))


def log_landmarks(rec: rr.RecordingStream, backend: str, landmarks: dict[str, np.ndarray], models: dict[str, ObjectModel]) -> None:
    for name, T in landmarks.items():
        rec.log(f"world/{backend}/landmarks/{name}", _transform(T))
        if name in models:
            m = models[name]
            pts = m.points[:: max(1, len(m.points) // 500)]
            rec.log(f"world/{backend}/landmarks/{name}/points", rr.Points3D(pts, colors=m.color, radii=0.003 * max(m.diameter, 0.1)), static=True)


def log_text(rec: rr.RecordingStream, text: str, level: str = "INFO") -> None:
    rec.log("log", rr.TextLog(text, level=level))


BACKEND_COLORS = {
    "max-mixture": (230, 60, 60),
    "averaging": (60, 130, 230),
    "random": (240, 170, 40),
    "single": (150, 80, 200),
    "oracle": (60, 180, 90),
    "odometry": (120, 120, 120),
    "ground_truth": (20, 20, 20),
}
