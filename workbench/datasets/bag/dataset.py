"""The bag as a workbench Dataset."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from workbench.core.geometry import inv
from workbench.core.records import Detection, Frame, ObjectModel, PoseHypotheses, SkippedFrame
from workbench.datasets.bag.camera import camera_of
from workbench.datasets.bag.decoding import decode_color, decode_depth
from workbench.datasets.bag.messages import HYPOTHESIS_COUNTS, boxes_of, hypotheses_of
from workbench.datasets.bag.options import BagOptions
from workbench.datasets.bag.poses import PoseSeries, TfTree, pair_stamps
from workbench.datasets.bag.reader import ODOMETRY, ODOMETRY_MAX_GAP_S, POSE_STAMPED, TF, _why, open_reader, pose_matrix, raw_stamp
from workbench.datasets.bag.topics import scan, select
from workbench.datasets.base import DatasetDefaults, DatasetError, FrameError, OdometryNoise
from workbench.datasets.user_objects import BoxTable, load_model_set, nearest_index

log = logging.getLogger("workbench.bag")


# --- the dataset ----------------------------------------------------------------------------------


@dataclass
class Entry:
    """One frame: its colour message (and depth partner) by position in their topics, its stamp."""

    color: int
    depth: int | None
    stamp: int  # ns
    skip: str | None = None  # why it is skipped (stamps going backwards, no odometry at its stamp)
    odometry: np.ndarray | None = None
    gt_camera: np.ndarray | None = None
    gt_objects: dict[str, np.ndarray] = field(default_factory=dict)
    boxes: list[Detection] = field(default_factory=list)


class BagDataset(DatasetDefaults):
    """A bag's frames (see the module's docstring). `warnings`: what the reader counted or worked
    around (also the first frame's warnings); `hypotheses`: image_id -> the Detection3DArray's
    PoseHypotheses where the bag has that topic, with `hypothesis_counts`."""

    absolute_stamps = True  # header stamps, epoch seconds: the recording's `timestamp` timeline

    def __init__(self, path: Path, own: BagOptions | None = None, frames: int | None = None, load_images: bool = True):
        self.path = path = Path(path)
        self.own = own = own or BagOptions()
        self.load_images = load_images
        self.name = f"bag/{path.stem if path.is_file() else path.name}"
        if own.odometry_sigmas is None or len(own.odometry_sigmas) != 2 or not all(np.isfinite(s) and s > 0 for s in own.odometry_sigmas):
            raise DatasetError(f"--odometry-sigmas {own.odometry_sigmas}: two finite values > 0 (rad, m per frame)")
        self.odometry_noise = OdometryNoise(rotation=float(own.odometry_sigmas[0]), translation=float(own.odometry_sigmas[1]))
        self.tolerance_ns = int(round(own.sync_tolerance * 1e9))
        reader = open_reader(path)
        try:
            self.topics, self.warnings = scan(reader, path)
            self.ros2 = bool(reader.is2)
        finally:
            reader.close()
        self.sel = sel = select(path, self.topics, own)
        self.classes, self.models = self._models()
        self.intrinsics, self.undistort = camera_of(path, sel.camera_info, sel.color.size)
        if sel.depth is not None and sel.depth.size is not None and sel.depth.size != (self.intrinsics.width, self.intrinsics.height):
            raise DatasetError(
                f"{path}: mismatched colour and depth sizes: {sel.color.describe()} but {sel.depth.describe()}: "
                "the depth must be registered to the colour camera (e.g. a RealSense's aligned_depth_to_color)"
            )
        self.tf = TfTree([t for t in self.topics.values() if t.msgtype == TF])
        self.camera_frame = sel.color.frame_id or ""
        self.entries = self._pair(frames)
        self._odometry()
        self._ground_truth()
        self._boxes()
        self.hypotheses, self.hypothesis_counts = self._hypotheses()
        for w in self.warnings:
            log.warning("%s", w)

    # what the run reads
    def __len__(self) -> int:
        return len(self.entries)

    @property
    def has_odometry(self) -> bool:
        return self._odometry_source is not None

    @property
    def odometry_source(self) -> str | None:
        return self._odometry_source

    @property
    def has_boxes(self) -> bool:
        return self.own.boxes is not None or self.sel.detections is not None

    @property
    def default_frontend(self) -> str | None:
        return "bag-hypotheses" if self.sel.hypotheses is not None else None

    def _models(self) -> tuple[list[str], dict[str, ObjectModel]]:
        if self.own.models is None:
            return [], {}
        try:
            return load_model_set(self.own.models)
        except DatasetError:
            raise
        except Exception as exc:  # ModelError and what a model file's reader raises
            raise DatasetError(f"--models {self.own.models}: {exc}") from None

    def _pair(self, frames: int | None) -> list[Entry]:
        """Colour messages with their depth partners (counting the unpaired), in bag order; a stamp
        not after the last frame's is a skipped frame."""
        color, depth = self.sel.color, self.sel.depth
        partner = pair_stamps(color.stamps, depth.stamps, self.tolerance_ns) if depth is not None else None
        entries, last = [], None
        for i, stamp in enumerate(color.stamps):
            j = None if partner is None else int(partner[i])
            if j is not None and j < 0:
                continue
            e = Entry(i, j, stamp)
            if last is not None and stamp <= last:
                e.skip = f"its stamp {stamp / 1e9:.6f} s is not after the previous frame's {last / 1e9:.6f} s (stamps going backwards)"
            else:
                last = stamp
            entries.append(e)
        if partner is not None:
            n_c, n_d = int((partner < 0).sum()), len(depth.stamps) - int((partner >= 0).sum())
            if n_c or n_d:
                self.warnings.append(
                    f"{self.path.name}: {n_c} of {len(color.stamps)} colour messages ({color.name}) and {n_d} of {len(depth.stamps)} "
                    f"depth messages ({depth.name}) have no partner within --sync-tolerance {self.own.sync_tolerance:g} s: left out"
                )
        else:
            odd = [t.describe() for t in self.topics.values() if t.role == "unreadable"]
            self.warnings.append(
                f"{self.path.name}: no depth topic: the frames have no depth"
                + (f" (images of encodings it cannot read: {'; '.join(odd)})" if odd else "")
            )
        if not entries:
            raise DatasetError(
                f"{self.path}: no frame: none of the {len(color.stamps)} colour messages of {color.name} has a depth partner "
                f"within --sync-tolerance {self.own.sync_tolerance:g} s"
                if color.stamps
                else f"{self.path}: {color.name} has no readable message"
            )
        return entries[: max(0, int(frames))] if frames is not None else entries

    def _offset(self, child: str | None) -> np.ndarray:
        """The camera's pose in `child` through tf_static (identity where it is the camera, or no chain links them)."""
        if not child or child == self.camera_frame:
            return np.eye(4)
        T = self.tf.static_offset(child, self.camera_frame)
        if T is None:
            self.warnings.append(
                f"{self.path.name}: no tf_static chain from {child} to the camera's frame {self.camera_frame or '(none)'}: "
                f"{child}'s pose is taken as the camera's"
            )
            return np.eye(4)
        return T

    def _odometry(self) -> None:
        """Each frame's odometry pose (camera in the odometry frame); a frame without one is skipped."""
        own, topic = self.own, self.sel.odometry
        self._odometry_source: str | None = None
        if own.odometry_frame is not None:
            if own.odometry_frame not in self.tf.parent:
                raise DatasetError(
                    f"{self.path}: --odometry-frame {own.odometry_frame}: no such tf child frame (the bag's tf frames: {', '.join(self.tf.frames()) or 'none'})"
                )
            self._odometry_source = f"bag tf frame {own.odometry_frame}"
            offset = self._offset(own.odometry_frame)

            def sample(t: int) -> np.ndarray | None:
                found = self.tf.root_pose(own.odometry_frame, t, self.tolerance_ns)
                return None if found is None else found[1] @ offset
        elif topic is not None:
            self._odometry_source = f"bag topic {topic.name}"
            pairs = []
            for stamp, msg in topic.messages:
                try:
                    pairs.append((stamp, pose_matrix(msg.pose if topic.msgtype == POSE_STAMPED else msg.pose.pose)))
                except Exception:
                    topic.damaged += 1
            child = str(topic.messages[0][1].child_frame_id).lstrip("/") if topic.msgtype == ODOMETRY and topic.messages else None
            series, offset = PoseSeries.of(pairs), self._offset(child)

            def sample(t: int) -> np.ndarray | None:
                T = series.at(t, self.tolerance_ns)
                return None if T is None else T @ offset
        else:
            return
        for e in self.entries:
            e.odometry = sample(e.stamp)
            if e.odometry is None and e.skip is None:
                e.skip = (
                    f"no odometry at its stamp {e.stamp / 1e9:.6f} s ({self._odometry_source}: none within {ODOMETRY_MAX_GAP_S:g} s on both sides)"
                )

    def _ground_truth(self) -> None:
        """With --groundtruth-frame: the camera's true pose per frame, the objects' (tf frames named after classes)."""
        self.gt_landmarks: dict[str, np.ndarray] = {}
        g = self.own.groundtruth_frame
        self.has_camera_truth = self.has_object_truth = g is not None
        if g is None:
            return
        if g not in self.tf.parent:
            raise DatasetError(
                f"{self.path}: --groundtruth-frame {g}: no such tf child frame (the bag's tf frames: {', '.join(self.tf.frames()) or 'none'})"
            )
        root = self.tf.root_of(g)
        objects = [c for c in self.classes if c in self.tf.parent and self.tf.root_of(c) == root]
        for e in self.entries:
            found = self.tf.root_pose(g, e.stamp, self.tolerance_ns)
            if found is None:
                continue
            e.gt_camera = found[1]
            for c in objects:
                obj = self.tf.root_pose(c, e.stamp, self.tolerance_ns)
                if obj is not None:
                    self.gt_landmarks.setdefault(c, obj[1])
                    e.gt_objects[c] = inv(e.gt_camera) @ obj[1]
        self.has_object_truth = bool(self.gt_landmarks)  # the objects' tf frames, where the bag has them
        missing = sum(e.gt_camera is None for e in self.entries)
        if missing:
            self.warnings.append(
                f"{self.path.name}: {missing} of {len(self.entries)} frames have no ground truth (tf {g} has no pose near their stamps)"
            )

    def _boxes(self) -> None:
        counts = dict.fromkeys(
            ("boxes", "dropped_unreadable", "dropped_no_class", "dropped_unknown_class", "dropped_empty_box", "dropped_second_instance"), 0
        )
        size, known = (self.intrinsics.width, self.intrinsics.height), set(self.classes)
        if self.own.boxes is not None:
            table = BoxTable.read(self.own.boxes, self.classes if self.models else None)
            for e in self.entries:
                e.boxes = [
                    d for d in (self._undistorted(d) for d in table.at(e.stamp / 1e9, self.own.sync_tolerance)) if d is not None and d.object in known
                ]
            if not self.models:
                self.warnings.append(f"{self.own.boxes}: no --models: its boxes are left out (every class is unknown)")
            return
        topic = self.sel.detections
        if topic is None:
            return
        series = _Nearest(topic.messages)
        for e in self.entries:
            msg = series.at(e.stamp, self.tolerance_ns)
            if msg is not None:
                e.boxes = [d for d in (self._undistorted(d) for d in boxes_of(msg, known, size, counts)) if d is not None]
        dropped = {k: v for k, v in counts.items() if k != "boxes" and v}
        if dropped:
            self.warnings.append(
                f"{self.path.name}: {topic.name}: of {counts['boxes']} boxes, "
                + ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items())
                + ("" if self.models else " (no --models: every class is unknown)")
            )

    def _undistorted(self, det: Detection) -> Detection | None:
        if self.undistort is None:
            return det
        box = self.undistort.box(det.box)
        return None if box is None else dataclasses.replace(det, box=box)

    def _hypotheses(self) -> tuple[dict[int, list[PoseHypotheses]], dict[str, int] | None]:
        topic = self.sel.hypotheses
        if topic is None:
            return {}, None
        counts = dict.fromkeys(HYPOTHESIS_COUNTS, 0)
        series, known, out = _Nearest(topic.messages), set(self.classes), {}
        for e in self.entries:
            msg = series.at(e.stamp, self.tolerance_ns)
            if msg is not None:
                out[e.stamp] = hypotheses_of(msg, known, counts)
        return out, counts

    # --- frames ---------------------------------------------------------------------------------

    def frame(self, k: int, rgb: np.ndarray | None = None, depth: np.ndarray | None = None) -> Frame:
        e = self.entries[k]
        return Frame(
            index=k,
            image_id=e.stamp,
            timestamp=e.stamp / 1e9,
            rgb=rgb,
            depth=depth,
            detections=list(e.boxes),
            gt_camera_pose=e.gt_camera,
            gt_object_poses=dict(e.gt_objects),
            odometry_pose=e.odometry,
            source=self._source(e),
            intrinsics=self.intrinsics,
        )

    def _source(self, e: Entry) -> str:
        return f"{self.path.name} {self.sel.color.name} #{e.color} ({e.stamp / 1e9:.6f} s)"

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        first = True
        for item in self._frames():
            if isinstance(item, Frame) and first:
                item.warnings[:0] = self.warnings  # the reader's counts reach summary.json with the first frame
                first = False
            yield item

    def _frames(self) -> Iterator[Frame | SkippedFrame]:
        if not self.load_images:
            for k, e in enumerate(self.entries):
                yield SkippedFrame(k, self._source(e), e.skip) if e.skip else self.frame(k)
            return
        yield from _ImageStream(self).frames()


class _Nearest:
    """Messages by stamp: the one nearest a stamp, within a tolerance."""

    def __init__(self, messages: list[tuple[int, Any]]):
        order = sorted(range(len(messages)), key=lambda i: messages[i][0])
        self.stamps = np.array([messages[i][0] for i in order], dtype=np.int64)
        self.messages = [messages[i][1] for i in order]

    def at(self, t: int, tolerance_ns: int) -> Any | None:
        if not len(self.stamps):
            return None
        j = int(nearest_index(self.stamps, np.array([t]))[0])
        return self.messages[j] if abs(int(self.stamps[j]) - t) <= tolerance_ns else None


class _ImageStream:
    """The second read: the colour and depth messages of the frames, in bag order, each frame yielded
    (decoded) once both its messages have come; a frame whose images cannot be used is skipped."""

    def __init__(self, ds: BagDataset):
        self.ds = ds
        sel = ds.sel
        self.want: dict[tuple[str, int], int] = {}
        for k, e in enumerate(ds.entries):
            if e.skip is None:
                self.want[(sel.color.name, e.color)] = k
                if e.depth is not None:
                    self.want[(sel.depth.name, e.depth)] = k
        self.raw: dict[int, dict[str, tuple[str, bytes]]] = {}
        ends = [sel.color.logtimes[e.color] for e in ds.entries] + [sel.depth.logtimes[e.depth] for e in ds.entries if e.depth is not None]
        self.stop = max(ends) + 1

    def frames(self) -> Iterator[Frame | SkippedFrame]:
        ds, sel = self.ds, self.ds.sel
        topics = [sel.color] + ([sel.depth] if sel.depth is not None else [])
        seen = {t.name: 0 for t in topics}
        nxt, broken = 0, None
        reader = open_reader(ds.path)
        try:
            names = {t.name for t in topics}  # this reader's connections (those of the first read belong to its reader)
            for conn, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic in names], stop=self.stop):
                if raw_stamp(raw, reader.is2) is None:
                    continue  # not counted in the first read either
                key = (conn.topic, seen[conn.topic])
                seen[conn.topic] += 1
                k = self.want.get(key)
                if k is not None:
                    self.raw.setdefault(k, {})["color" if conn.topic == sel.color.name else "depth"] = (conn.msgtype, raw)
                while nxt < len(ds.entries) and self._ready(nxt):
                    yield self._item(reader, nxt)
                    nxt += 1
        except Exception as exc:
            broken = f"the bag cannot be read past this point ({_why(exc)})"
        finally:
            reader.close()
        for k in range(nxt, len(ds.entries)):
            yield self._item(None, k, broken or "its images were not found on the second read")

    def _ready(self, k: int) -> bool:
        e = self.ds.entries[k]
        got = self.raw.get(k, {})
        return e.skip is not None or ("color" in got and (e.depth is None or "depth" in got))

    def _item(self, reader, k: int, missing: str | None = None) -> Frame | SkippedFrame:
        ds, e = self.ds, self.ds.entries[k]
        got = self.raw.pop(k, {})
        if e.skip is not None:
            return SkippedFrame(k, ds._source(e), e.skip)
        if reader is None or "color" not in got or (e.depth is not None and "depth" not in got):
            return SkippedFrame(k, ds._source(e), missing or "its images are missing")
        try:
            rgb, depth = self._decode(reader, got)
        except FrameError as exc:
            return SkippedFrame(k, ds._source(e), str(exc))
        return ds.frame(k, rgb, depth)

    def _decode(self, reader, got: dict[str, tuple[str, bytes]]) -> tuple[np.ndarray, np.ndarray | None]:
        ds = self.ds
        K = ds.intrinsics
        try:
            msgtype, raw = got["color"]
            rgb = decode_color(reader.deserialize(raw, msgtype), msgtype)
            depth = None
            if "depth" in got:
                msgtype, raw = got["depth"]
                depth = decode_depth(reader.deserialize(raw, msgtype), msgtype)
        except FrameError:
            raise
        except Exception as exc:
            raise FrameError(f"a damaged image message ({_why(exc)})") from None
        if rgb.shape[:2] != (K.height, K.width):
            raise FrameError(f"its colour image is {rgb.shape[1]}x{rgb.shape[0]}, the camera info's {K.width}x{K.height}")
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise FrameError(
                f"its depth image is {depth.shape[1]}x{depth.shape[0]}, its colour image {rgb.shape[1]}x{rgb.shape[0]} (mismatched colour / depth sizes)"
            )
        if ds.undistort is not None:
            rgb, depth = ds.undistort.color(rgb), None if depth is None else ds.undistort.depth(depth)
        return rgb, depth


def open_bag(spec: str, opts, own: BagOptions | None) -> BagDataset:
    """The `bag` format (workbench.datasets.DATASETS)."""
    return BagDataset(Path(spec), own or BagOptions(), frames=opts.frames, load_images=opts.images)
