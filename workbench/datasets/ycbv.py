"""YCB-Video reader: a root with data/<video>/<frame>-{color,depth,label}.png, -meta.mat, -box.txt,
models/<class>/points.xyz (+ textured_simple.obj), classes.txt and keyframe.txt.

Facts used (checked on the real frames in tests): depth in uint16 / `factor_depth` metres,
`poses[:, :, i]` is T_co of class `cls_indexes[i]` (1-based into classes.txt), and
`rotation_translation_matrix` is T_cw (world->camera), so the camera pose is its inverse.

With a ground-truth TUM trajectory (row i = frame i + 1) the sequence runs the video's whole
length; frames without images then carry ground truth only, and objects (static in YCB-Video)
are "detected" wherever at least half their model points project into the image.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.core.geometry import inv, make_pose, project_to_so3
from workbench.core.objects import ModelError, load_models
from workbench.core.records import CameraIntrinsics, Detection, Frame
from workbench.datasets.base import DatasetDefaults, DatasetError, FrameError, FramesFromFiles, OdometryNoise, in_view_detection
from workbench.datasets.images import image_size, read_color, read_depth, read_label
from workbench.datasets.matfile import MatFileError, loadmat
from workbench.datasets.tum import read_tum

log = logging.getLogger("workbench.ycbv")

YCB_INTRINSICS = CameraIntrinsics(1066.778, 1067.487, 312.9869, 241.3109, 640, 480)

# ORB-SLAM3 RGB-D odometry (../shared's trajectories) against the ground truth, on the videos 0000,
# 0002, 0048, 0051, 0054-0059 (0050, 0052 and 0053 are left out: the semi-real benchmark measures
# on them). Its frame-to-frame error is 2.8 mrad / 2.0 mm RMS per axis, but that jitter does not
# add up: over 100 frames the error is 6.3 mrad / 5.2 mm, a random walk of 0.63 mrad / 0.52 mm a
# frame (10 frames: 1.2 / 0.92; 200 frames: 0.54 / 0.46). A chain of between-factors is a random
# walk, so its sigmas are the drift's at 100 frames, the span over which objects are seen again
# (benchmarks/README.md). --odometry-sigmas overrides it.
ORBSLAM3_NOISE = OdometryNoise(rotation=0.0006, translation=0.0005)


def is_ycbv_root(path: Path) -> bool:
    return (path / "data").is_dir() and (path / "classes.txt").is_file()


def read_classes(path: Path) -> list[str]:
    try:
        names = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read class list ({exc.strerror})") from None
    if not names:
        raise DatasetError(f"{path}: class list is empty")
    return names


def root_classes(root: Path) -> list[str]:
    """A YCB-Video root's class names (classes.txt), [] where it has none."""
    return read_classes(root / "classes.txt") if (root / "classes.txt").is_file() else []


def _rigid(T34: np.ndarray) -> np.ndarray:
    """4x4 pose from a 3x4 [R | t] whose R is stored with few digits: re-orthonormalised, so
    that Lie-group code (gtsam, evo) accepts it (changes R by ~1e-6). A matrix far from any
    rotation is refused, not projected."""
    R = T34[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise np.linalg.LinAlgError("not a rotation")
    return make_pose(project_to_so3(R), T34[:3, 3])


def _numeric(meta: dict, key: str, path: Path) -> np.ndarray:
    a = np.asarray(meta[key])
    if a.dtype.kind not in "fiub":
        raise FrameError(f"{path.name}: '{key}' is not numeric (found {a.dtype})")
    return a.astype(np.float64)


META_KEYS = ["cls_indexes", "poses", "factor_depth", "intrinsic_matrix", "rotation_translation_matrix"]


def read_meta(path: Path, n_classes: int) -> dict:
    if not path.is_file():
        raise FrameError(f"{path.name} is missing")
    try:
        meta = loadmat(path, META_KEYS)  # in a helper process: scipy segfaults on some damaged files
    except MatFileError as exc:
        raise FrameError(str(exc)) from None
    for key in ("cls_indexes", "poses"):
        if key not in meta:
            raise FrameError(f"{path.name} has no '{key}'")
    cls_f = _numeric(meta, "cls_indexes", path).ravel()
    if not np.all(np.isfinite(cls_f)) or np.any(cls_f != np.round(cls_f)) or np.abs(cls_f).max(initial=0) > 1e6:
        raise FrameError(f"{path.name}: 'cls_indexes' must hold whole numbers")
    cls = cls_f.astype(int)
    poses = _numeric(meta, "poses", path)
    if poses.ndim == 2:
        poses = poses[:, :, None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4) or poses.shape[2] != len(cls):
        raise FrameError(f"{path.name}: 'poses' has shape {poses.shape}, expected 3x4x{len(cls)} for {len(cls)} classes")
    if np.any(cls < 1) or np.any(cls > n_classes):
        raise FrameError(f"{path.name}: class index out of 1..{n_classes} in 'cls_indexes'")
    if not np.all(np.isfinite(poses)) or np.abs(poses).max(initial=0) > 1e6:
        raise FrameError(f"{path.name}: 'poses' has NaN, infinite or absurd values")
    try:
        out = {"cls_indexes": cls, "poses": [_rigid(poses[:, :, i]) for i in range(len(cls))]}
        if "rotation_translation_matrix" in meta:
            rt = _numeric(meta, "rotation_translation_matrix", path)
            if rt.shape != (3, 4) or not np.all(np.isfinite(rt)) or np.abs(rt).max() > 1e6:
                raise FrameError(f"{path.name}: 'rotation_translation_matrix' is not a finite 3x4 matrix")
            out["T_cw"] = _rigid(rt)
    except np.linalg.LinAlgError:
        raise FrameError(f"{path.name}: a rotation in 'poses' or 'rotation_translation_matrix' is not a rotation matrix") from None
    if "factor_depth" in meta:
        f = _numeric(meta, "factor_depth", path).ravel()
        if f.size != 1 or not np.isfinite(f[0]) or f[0] <= 0:
            raise FrameError(f"{path.name}: 'factor_depth' must be one positive number, found {f[:3].tolist()}")
        out["factor_depth"] = float(f[0])
    if "intrinsic_matrix" in meta:
        K = _numeric(meta, "intrinsic_matrix", path)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FrameError(f"{path.name}: 'intrinsic_matrix' is not a 3x3 camera matrix with positive focal lengths")
        out["K"] = K
    return out


def read_boxes(path: Path, classes: list[str], width: int, height: int, warnings: list[str]) -> list[Detection]:
    """Detections of a -box.txt; unknown classes and empty or outside boxes are dropped with a warning."""
    if not path.is_file():
        raise FrameError(f"{path.name} is missing")
    dets = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            warnings.append(f"{path.name}:{lineno}: expected 'class x1 y1 x2 y2', dropped")
            continue
        name = parts[0]
        if name not in classes:
            warnings.append(f"{path.name}:{lineno}: unknown class {name!r}, dropped")
            continue
        try:
            x1, y1, x2, y2 = (float(v) for v in parts[1:])
        except ValueError:
            warnings.append(f"{path.name}:{lineno}: box is not 4 numbers, dropped")
            continue
        if not np.all(np.isfinite([x1, y1, x2, y2])):
            warnings.append(f"{path.name}:{lineno}: box has NaN values, dropped")
            continue
        cx1, cy1 = min(max(x1, 0.0), width), min(max(y1, 0.0), height)
        cx2, cy2 = min(max(x2, 0.0), width), min(max(y2, 0.0), height)
        if cx2 - cx1 < 1.0 or cy2 - cy1 < 1.0:
            warnings.append(f"{path.name}:{lineno}: box of {name} is empty or outside the {width}x{height} image, dropped")
            continue
        if (cx1, cy1, cx2, cy2) != (x1, y1, x2, y2):
            warnings.append(f"{path.name}:{lineno}: box of {name} clipped to the image")
        dets.append(Detection(name, (cx1, cy1, cx2, cy2)))
    return dets


class YcbvDataset(FramesFromFiles, DatasetDefaults):
    name = "ycbv"

    def __init__(
        self,
        root: Path,
        video: str | None = None,
        trajectory: Path | None = None,
        odometry: Path | None = None,
        frames: int | None = None,
        load_images: bool = True,
        min_in_view: float = 0.5,
    ):
        self.root = root = Path(root)
        if not root.exists():
            raise DatasetError(f"{root}: path does not exist")
        if not is_ycbv_root(root):
            raise DatasetError(f"{root}: not a YCB-Video root (expected data/ and classes.txt inside)")
        self.classes = read_classes(root / "classes.txt")
        videos = sorted(p.name for p in (root / "data").iterdir() if p.is_dir())
        if video is None:
            if len(videos) != 1:
                raise DatasetError(f"{root}: choose a video with --video ({', '.join(videos) or 'none found'})")
            video = videos[0]
        video = str(video)
        self.video = video
        self.dir = root / "data" / video
        if not self.dir.is_dir():
            raise DatasetError(f"{self.dir}: video {video} not found; this root has {', '.join(videos) or 'no videos'}")
        self.name = f"ycbv/{video}"
        self.load_images = load_images
        self.min_in_view = min_in_view
        self.image_ids = sorted(int(p.name.split("-")[0]) for p in self.dir.glob("*-color.png") if p.name.split("-")[0].isdigit())
        self.trajectory = None
        if trajectory is not None:
            self.traj_stamps, self.trajectory = read_tum(Path(trajectory))
        if self.trajectory is None and not self.image_ids:
            raise DatasetError(f"{self.dir}: no *-color.png frames (and no --trajectory to run without images)")
        # Frame k of the sequence is file id k + 1 with a trajectory, else the k-th annotated image.
        self.ids = list(range(1, len(self.trajectory) + 1)) if self.trajectory is not None else self.image_ids
        if frames is not None:
            self.ids = self.ids[: max(0, int(frames))]
        self.odometry = None
        self.odometry_noise = ORBSLAM3_NOISE
        if odometry is not None:
            _, self.odometry = read_tum(Path(odometry))
            if len(self.odometry) < len(self.ids):
                raise DatasetError(
                    f"{odometry}: has {len(self.odometry)} poses but the sequence has {len(self.ids)} frames "
                    "(one odometry pose per frame is needed; use --frames to run fewer)"
                )
        self._scan_annotations()

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def scene_id(self) -> int:
        return int(self.video) if self.video.isdigit() else 0  # BOP's ycbv scene i is video i

    @property
    def has_odometry(self) -> bool:
        return self.odometry is not None

    def _meta_path(self, fid: int) -> Path:
        return self.dir / f"{fid:06d}-meta.mat"

    def _scan_annotations(self) -> None:
        """Intrinsics, the classes in the video, and static object world poses from the metas."""
        self.intrinsics = YCB_INTRINSICS
        self.factor_depth = 10000.0
        self.gt_landmarks: dict[str, np.ndarray] = {}
        present: list[str] = []
        found_k = False
        for fid in self.image_ids:
            try:
                meta = read_meta(self._meta_path(fid), len(self.classes))
            except FrameError as exc:
                log.warning("%s: %s", self.dir, exc)
                continue
            if not found_k and "K" in meta:
                K = meta["K"]
                w, h = self._image_size(fid)
                self.intrinsics = CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)
                self.factor_depth = meta.get("factor_depth", self.factor_depth)
                found_k = True
            T_wc = self._camera_pose(fid, meta)
            for ci, i in zip(meta["cls_indexes"], range(len(meta["cls_indexes"]))):
                name = self.classes[ci - 1]
                if name not in present:
                    present.append(name)
                if T_wc is not None and name not in self.gt_landmarks:
                    self.gt_landmarks[name] = T_wc @ meta["poses"][i]
        if not present:
            raise DatasetError(f"{self.dir}: no readable -meta.mat, so no objects are known for video {self.video}")
        try:
            self.models = load_models(self.root / "models", present)  # meshes and their print: the appearance check reads them
        except ModelError as exc:
            raise DatasetError(str(exc)) from None

    def _image_size(self, fid: int) -> tuple[int, int]:
        return image_size(self.dir / f"{fid:06d}-color.png") or (YCB_INTRINSICS.width, YCB_INTRINSICS.height)

    def _camera_pose(self, fid: int, meta: dict | None) -> np.ndarray | None:
        if meta is not None and "T_cw" in meta:
            return inv(meta["T_cw"])
        if self.trajectory is not None and fid - 1 < len(self.trajectory):
            return self.trajectory[fid - 1]
        return None

    def _frame(self, k: int, fid: int) -> Frame:
        frame = Frame(index=k, image_id=fid, timestamp=self._timestamp(k, fid), source=f"{self.dir}/{fid:06d}", intrinsics=self.intrinsics)
        warnings = frame.warnings
        if self.odometry is not None:
            frame.odometry_pose = self.odometry[k]
        has_image = fid in self.image_ids
        meta = read_meta(self._meta_path(fid), len(self.classes)) if has_image else None
        frame.gt_camera_pose = self._camera_pose(fid, meta)
        W, H = self.intrinsics.width, self.intrinsics.height
        if has_image:
            if self.load_images:
                frame.rgb = read_color(self.dir / f"{fid:06d}-color.png", W, H)
                frame.depth, w = read_depth(self.dir / f"{fid:06d}-depth.png", W, H, float(meta.get("factor_depth", self.factor_depth)))
                warnings.extend(w)
                lab_path = self.dir / f"{fid:06d}-label.png"
                if lab_path.is_file():
                    frame.label = read_label(lab_path, W, H)
                    if frame.label is None:
                        warnings.append(f"{lab_path.name}: wrong size, ignored")
            for ci, i in zip(meta["cls_indexes"], range(len(meta["cls_indexes"]))):
                frame.gt_object_poses[self.classes[ci - 1]] = meta["poses"][i]
            frame.detections = [d for d in read_boxes(self.dir / f"{fid:06d}-box.txt", self.classes, W, H, warnings) if d.object in self.models]
        elif frame.gt_camera_pose is not None:
            T_cw = inv(frame.gt_camera_pose)
            for name, T_wo in self.gt_landmarks.items():
                T_co = T_cw @ T_wo
                frame.gt_object_poses[name] = T_co
                det = in_view_detection(self.intrinsics, name, self.models[name].points, T_co, self.min_in_view)
                if det is not None:
                    frame.detections.append(det)
        return frame

    def _timestamp(self, k: int, fid: int) -> float:
        if self.trajectory is not None and fid - 1 < len(self.traj_stamps):
            return float(self.traj_stamps[fid - 1])
        return (fid - 1) / 10.0


def open_ycbv(spec: str, opts, own):
    """The `ycbv` dataset format's video (workbench.datasets.DATASETS); --render-objects opens
    `workbench.datasets.semireal.open_semireal` instead."""
    return YcbvDataset(Path(spec), own.video, trajectory=own.trajectory, odometry=own.odometry, frames=opts.frames, load_images=opts.images)
