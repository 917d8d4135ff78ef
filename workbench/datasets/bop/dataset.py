"""One scene of a BOP dataset as a workbench Dataset (`BopDataset`, the `bop` format's `open_bop`),
and a BOP root's models and class names."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from workbench.core.geometry import inv
from workbench.core.objects import (
    BUILTIN_SYMMETRIES,
    POSECNN_SYMMETRIC,
    YCB_SYMMETRIES,
    YCBV_CLASSES,
    diameter_of,
    feature_direction,
    object_color,
    sample_points,
    symmetry_for,
)
from workbench.core.records import CameraIntrinsics, Detection, Frame, ObjectModel, Symmetry
from workbench.datasets.base import DatasetDefaults, DatasetError, FrameError, FramesFromFiles, OdometryNoise
from workbench.datasets.bop.inout import (
    MM,
    BopModelInfo,
    read_camera,
    read_model_ply,
    read_models_info,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    scene_dir,
)
from workbench.datasets.images import image_size, read_color, read_depth, read_mask
from workbench.datasets.tum import read_tum
from workbench.datasets.ycbv import read_classes

log = logging.getLogger("workbench.bop")


def symmetry_from_info(info: BopModelInfo, where: str) -> Symmetry:
    """The geometric part of a Symmetry record from models_info (identity entries dropped). The record
    has one axis through the origin: a second continuous symmetry or an axis offset is dropped, with
    a warning."""
    discrete = [T for T in info.symmetries_discrete if not np.allclose(T, np.eye(4), atol=1e-9)]
    offsets = [tuple(float(v) for v in T[:3, 3]) for T in discrete]
    axis = None
    if info.symmetries_continuous:
        a, offset = info.symmetries_continuous[0]
        axis = tuple(float(v) for v in a)
        if len(info.symmetries_continuous) > 1:
            log.warning(
                "%s: %d continuous symmetries; the workbench keeps one axis (%s)", where, len(info.symmetries_continuous), np.round(a, 3).tolist()
            )
        if np.linalg.norm(offset) > 1e-6:
            log.warning(
                "%s: the continuous symmetry's axis passes %.4g m off the origin; the workbench's axes pass through it (offset dropped)",
                where,
                np.linalg.norm(offset),
            )
    return Symmetry(
        axis=axis,
        discrete=tuple(tuple(tuple(float(v) for v in row) for row in T[:3, :3]) for T in discrete),
        discrete_offsets=tuple(offsets) if any(np.linalg.norm(o) > 1e-12 for o in offsets) else (),
    )


def load_bop_model(root: Path, obj_id: int, name: str, models_info: dict[int, BopModelInfo]) -> ObjectModel:
    """One model of a BOP root (metres): its PLY, the eval points where models_eval/ has them, and
    the symmetries of models_info.json (by name where the file states none at all)."""
    where = f"{root / 'models' / 'models_info.json'}: object {obj_id} ({name})"
    verts, mesh, appearance, problem = read_model_ply(root / "models" / f"obj_{obj_id:06d}.ply")
    eval_ply = root / "models_eval" / f"obj_{obj_id:06d}.ply"
    if eval_ply.is_file():  # the toolkit's error computation uses these ("uniformly" resampled)
        points = read_model_ply(eval_ply)[0]
    else:
        points = verts if mesh is None else sample_points(mesh)
    info = models_info.get(obj_id)
    known = name in BUILTIN_SYMMETRIES or name in YCB_SYMMETRIES or name in POSECNN_SYMMETRIC
    by_name = symmetry_for(name)
    if any(i.symmetries_discrete or i.symmetries_continuous for i in models_info.values()):
        sym = symmetry_from_info(info, where) if info is not None else Symmetry()
        # BOP has no feature or metric choice: those follow the name where it is one the workbench knows
        sym = dataclasses.replace(sym, adds=by_name.adds if known else sym.is_ambiguous)
        if by_name.feature is not None and by_name.axis is not None and sym.axis is not None and abs(np.dot(sym.axis, by_name.axis)) > 1 - 1e-6:
            sym = dataclasses.replace(sym, feature=by_name.feature, feature_hidden_cos=by_name.feature_hidden_cos)
    else:
        sym = by_name  # models_info.json states no symmetries at all: by name, where the name is known
    if sym.feature is not None and sym.axis is not None:
        sym = dataclasses.replace(sym, feature=feature_direction(points, np.asarray(sym.axis)))
    diameter = info.diameter if info is not None else diameter_of(points)
    return ObjectModel(name, points, mesh, diameter, sym, object_color(name), appearance, problem)


def bop_class_names(root: Path) -> list[str]:
    """Object names of a BOP root: its classes.txt (line i names obj_id i); for BOP's own ycbv
    (a root named ycbv without one) YCB-Video's class list, which its obj ids follow; else none."""
    root = Path(root)
    if (root / "classes.txt").is_file():
        return read_classes(root / "classes.txt")
    return list(YCBV_CLASSES) if root.resolve().name == "ycbv" else []


def load_bop_models(root: Path) -> dict[str, ObjectModel]:
    """Every model of a BOP root (models_info.json's objects, else every models/obj_*.ply), named by
    classes.txt where the root has one (as the dataset reader names them)."""
    root = Path(root)
    infos_path = root / "models" / "models_info.json"
    infos = read_models_info(infos_path) if infos_path.is_file() else {}
    ids = sorted(infos) or sorted(int(p.stem[4:]) for p in (root / "models").glob("obj_*.ply") if p.stem[4:].isdigit())
    if not ids:
        raise DatasetError(f"{root / 'models'}: no models (models_info.json or obj_XXXXXX.ply)")
    names = bop_class_names(root)
    return {(nm := names[i - 1] if i <= len(names) else f"obj_{i:06d}"): load_bop_model(root, i, nm, infos) for i in ids}


def is_bop_root(path: Path) -> bool:
    path = Path(path)
    return (path / "models").is_dir() and any(path.glob("*/[0-9][0-9][0-9][0-9][0-9][0-9]/scene_camera.json"))


def _find(folder: Path, im_id: int, exts: tuple[str, ...]) -> Path:
    for ext in exts:
        p = folder / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    raise FrameError(f"{folder.name}/{im_id:06d}{exts[0]} is missing" + (f" (nor {', '.join(exts[1:])})" if len(exts) > 1 else ""))


class BopDataset(FramesFromFiles, DatasetDefaults):
    """One scene of a BOP dataset as a workbench Dataset.

    Object names are `obj_XXXXXX`, or the names in ROOT/classes.txt (line i = obj_id i), so
    `classes[obj_id - 1]` is always the object of obj_id, and Frame.label holds obj_ids (composed
    from mask_visib). Detections are the instances with visib_fract > min_visib_fract and a visible
    box; the workbench tracks one instance per object, so a second instance of an object in an image
    is left out (with a frame warning).

    Camera poses come from scene_camera's cam_R_w2c / cam_t_w2c where present, else from a TUM
    `trajectory`; without either the frames carry none (and gt_landmarks stays empty), as in
    ycbv.py. TUM rows (trajectory, odometry): row k is the scene's k-th image in im_id order (the
    file must have one row per image), or, with `tum_first_im_id`, row im_id - tum_first_im_id
    (BOP's ycbv with YCB-Video's full-video trajectories: 1).
    """

    @property
    def scene_id(self) -> int:
        return self.scene

    def __init__(
        self,
        root: Path,
        scene: int,
        split: str = "test",
        frames: int | None = None,
        load_images: bool = True,
        odometry: Path | None = None,
        trajectory: Path | None = None,
        tum_first_im_id: int | None = None,
        min_visib_fract: float = 0.0,
        odometry_noise: OdometryNoise | None = None,
    ):
        self.root = root = Path(root)
        if not root.exists():
            raise DatasetError(f"{root}: path does not exist")
        self.dir = scene_dir(root, split, scene)
        if not self.dir.is_dir():
            scenes = sorted(p.name for p in (root / split).iterdir() if p.is_dir()) if (root / split).is_dir() else []
            raise DatasetError(
                f"{self.dir}: scene {int(scene)} of split {split!r} not found; {root / split} has {', '.join(scenes[:20]) or 'no scenes'}"
            )
        self.scene, self.split = int(scene), split
        self.name = f"bop/{root.name}/{split}/{self.scene:06d}"
        self.load_images = load_images
        self.min_visib_fract = min_visib_fract
        self.odometry_noise = odometry_noise or OdometryNoise()
        self.cameras = read_scene_camera(self.dir / "scene_camera.json")
        if not self.cameras:
            raise DatasetError(f"{self.dir / 'scene_camera.json'}: no images")
        self.gt = self._optional(read_scene_gt, "scene_gt.json", "the frames carry no ground-truth poses")
        self.gt_info = self._optional(read_scene_gt_info, "scene_gt_info.json", "the frames carry no detections")
        self.all_ids = sorted(self.cameras)
        self._position = {im_id: k for k, im_id in enumerate(self.all_ids)}
        self.ids = self.all_ids[: max(0, int(frames))] if frames is not None else self.all_ids
        self.camera_size, self.camera_depth_scale = self._camera()
        self.tum_first_im_id = tum_first_im_id
        self.trajectory = self.traj_stamps = self.odometry = self.odo_stamps = None
        if trajectory is not None:
            self.traj_stamps, self.trajectory = self._tum(Path(trajectory))
        if odometry is not None:
            self.odo_stamps, self.odometry = self._tum(Path(odometry))
        present = sorted({g.obj_id for i in self.all_ids for g in self.gt.get(i, [])})
        infos_path = root / "models" / "models_info.json"
        self.models_info = read_models_info(infos_path) if infos_path.is_file() else {}
        ids = present or sorted(self.models_info)
        if not ids:
            raise DatasetError(f"{self.dir}: no objects: scene_gt.json annotates none and {infos_path} lists none")
        self.classes, self.obj_names = _class_names(root, ids, self.models_info)
        self._obj_ids = {name: i for i, name in self.obj_names.items()}
        self.models = {self.obj_names[i]: self._model(i) for i in ids}
        K = self.cameras[self.all_ids[0]].K
        self.intrinsics = CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), *self.camera_size)
        self.gt_landmarks = self._landmarks()

    @property
    def obj_ids(self) -> dict[str, int]:
        return self._obj_ids  # its own, from models_info.json (the base class's is class index + 1)

    def _landmarks(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for im_id in self.all_ids:
            T_wc = self._camera_pose(im_id)
            for g in self.gt.get(im_id, []) if T_wc is not None else []:
                out.setdefault(self.obj_names[g.obj_id], T_wc @ g.T_co)  # BOP scenes are static
        return out

    @property
    def has_object_truth(self) -> bool:
        return bool(self.gt)  # a test split without scene_gt.json

    @property
    def has_camera_truth(self) -> bool:
        return self._camera_pose(self.all_ids[0]) is not None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def has_odometry(self) -> bool:
        return self.odometry is not None

    def _optional(self, reader, filename: str, consequence: str) -> dict:
        path = self.dir / filename
        if not path.is_file():
            log.warning("%s: no %s: %s", self.dir, filename, consequence)
            return {}
        return reader(path)

    def _camera(self) -> tuple[tuple[int, int], float | None]:
        """Image size and depth_scale: camera.json's, else the size of the first image."""
        if (self.root / "camera.json").is_file():
            K, scale = read_camera(self.root / "camera.json")
            return (K.width, K.height), scale
        for im_id in self.all_ids:
            for ext in (".png", ".jpg"):
                size = image_size(self.dir / "rgb" / f"{im_id:06d}{ext}")
                if size is not None:
                    return size, None
        raise DatasetError(f"{self.root}: no camera.json and no readable image under {self.dir / 'rgb'}: the image size is unknown")

    def _tum(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        stamps, poses = read_tum(path)
        if self.tum_first_im_id is None:
            # by position only where the file is one row per image: a full-video file beside a
            # scene of keyframes would otherwise be matched to the wrong images without a word
            if len(poses) != len(self.all_ids):
                raise DatasetError(
                    f"{path}: has {len(poses)} poses, the scene {len(self.all_ids)} images: with row k = the k-th image they must match "
                    "(a file with one row per video frame needs tum_first_im_id, the im_id of its first row: 1 for BOP's ycbv)"
                )
        else:
            rows = [self._row(i) for i in self.ids]
            if min(rows, default=0) < 0 or max(rows, default=-1) >= len(poses):
                raise DatasetError(
                    f"{path}: has {len(poses)} poses, but the run's images (im_id {self.ids[0]}..{self.ids[-1]}) need rows "
                    f"{min(rows)}..{max(rows)} (row = im_id - {self.tum_first_im_id})"
                )
        return stamps, poses

    def _row(self, im_id: int) -> int:
        return self._position[im_id] if self.tum_first_im_id is None else im_id - self.tum_first_im_id

    def _model(self, obj_id: int) -> ObjectModel:
        return load_bop_model(self.root, obj_id, self.obj_names[obj_id], self.models_info)

    def _camera_pose(self, im_id: int) -> np.ndarray | None:
        cam = self.cameras[im_id]
        if cam.T_cw is not None:
            return inv(cam.T_cw)
        if self.trajectory is not None and 0 <= self._row(im_id) < len(self.trajectory):
            return self.trajectory[self._row(im_id)]
        return None

    def _timestamp(self, im_id: int) -> float | None:
        for stamps in (self.traj_stamps, self.odo_stamps):
            if stamps is not None:
                return float(stamps[self._row(im_id)])
        return None

    def _frame(self, k: int, im_id: int) -> Frame:
        cam = self.cameras[im_id]
        W, H = self.camera_size
        frame = Frame(index=k, image_id=im_id, timestamp=self._timestamp(im_id), source=f"{self.dir}/{im_id:06d}")
        frame.intrinsics = CameraIntrinsics(float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]), float(cam.K[1, 2]), W, H)
        frame.gt_camera_pose = self._camera_pose(im_id)
        if self.odometry is not None:
            frame.odometry_pose = self.odometry[self._row(im_id)]
        gts = self.gt.get(im_id, [])
        infos = self.gt_info.get(im_id)
        if infos is not None and len(infos) != len(gts):
            raise FrameError(f"scene_gt_info.json has {len(infos)} instances for image {im_id}, scene_gt.json {len(gts)}")
        # one instance per object: the first of each (gt index, object)
        first: dict[str, int] = {}
        for idx, g in enumerate(gts):
            name = self.obj_names[g.obj_id]
            if name in first:
                frame.warnings.append(f"{name} is annotated more than once; the workbench tracks one instance per object: gt {idx} left out")
            else:
                first[name] = idx
        for name, idx in first.items():
            frame.gt_object_poses[name] = gts[idx].T_co
        if self.load_images:
            scale = cam.depth_scale if cam.depth_scale is not None else self.camera_depth_scale
            if scale is None:
                raise FrameError(f"scene_camera.json gives image {im_id} no depth_scale (nor does camera.json)")
            rgb_path = _find(self.dir / "rgb", im_id, (".png", ".jpg", ".jpeg"))
            depth_path = _find(self.dir / "depth", im_id, (".png", ".tif"))
            try:
                frame.rgb = read_color(rgb_path, W, H)
            except FrameError as exc:  # the image readers name the file only: say which folder
                raise FrameError(f"rgb/{exc}") from None
            try:
                frame.depth, warnings = read_depth(depth_path, W, H, MM / scale)
            except FrameError as exc:
                raise FrameError(f"depth/{exc}") from None
            frame.warnings.extend(f"depth/{w}" for w in warnings)
            if (self.dir / "mask_visib").is_dir():
                frame.mask_visible = {name: read_mask(self.dir / "mask_visib" / f"{im_id:06d}_{idx:06d}.png", W, H) for name, idx in first.items()}
                frame.label = np.zeros((H, W), np.uint16)
                for name, mask in frame.mask_visible.items():
                    frame.label[mask] = self.obj_ids[name]
        for name, idx in first.items():
            info = infos[idx] if infos is not None else None
            box = info.visible_box() if info is not None else None
            if box is None or info.visib_fract <= self.min_visib_fract:
                continue
            x1, y1, x2, y2 = min(box[0], W), min(box[1], H), min(box[2], W), min(box[3], H)
            frame.detections.append(Detection(name, (x1, y1, x2, y2), visibility=info.visib_fract))
        return frame


def _class_names(root: Path, ids: list[int], models_info: dict) -> tuple[list[str], dict[int, str]]:
    """The class list (obj_id i is classes[i - 1]: classes.txt's names, else obj_XXXXXX) and obj_id -> name."""
    names = bop_class_names(root)
    n = max(len(names), max(ids), max(models_info, default=0))
    classes = [names[i - 1] if i <= len(names) else f"obj_{i:06d}" for i in range(1, n + 1)]
    if len(set(classes)) != len(classes):
        raise DatasetError(f"{root / 'classes.txt'}: names must be unique (line i names obj_id i)")
    if len(names) and max(ids) > len(names):
        log.warning("%s: obj_id %d has no name (the class list has %d): named obj_XXXXXX", root, max(ids), len(names))
    obj_names = {i: classes[i - 1] for i in range(1, n + 1)}
    return classes, obj_names


def open_bop(spec: str, opts, own) -> BopDataset:
    """The `bop` dataset format (workbench.datasets.DATASETS): --scene, or the split's only scene."""
    root = Path(spec)
    scene = own.scene
    if scene is None:
        split_dir = root / own.split
        scenes = sorted(p.name for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()) if split_dir.is_dir() else []
        if len(scenes) != 1:
            raise DatasetError(f"{split_dir}: choose a scene with --scene ({', '.join(str(int(s)) for s in scenes[:30]) or 'none found'})")
        scene = int(scenes[0])
    return BopDataset(root, scene, split=own.split, frames=opts.frames, load_images=opts.images, odometry=own.odometry, trajectory=own.trajectory)
