"""Any project Dataset written as one scene of a BOP dataset (`write_bop_dataset`, in mm as BOP
is); `BopDataset` reads it back."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import numpy as np
from tqdm import tqdm

from workbench.core.geometry import inv, transform_points
from workbench.core.objects import diameter_of
from workbench.core.records import (
    IN_FRONT_M,
    CameraIntrinsics,
    Frame,
    ObjectModel,
    SkippedFrame,
)
from workbench.datasets.base import Dataset, DatasetError
from workbench.datasets.bop.inout import (
    MM,
    NO_BOX,
    BopCamera,
    BopGt,
    BopGtInfo,
    BopModelInfo,
    scene_dir,
    write_camera,
    write_model_ply,
    write_models_info,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_text,
)
from workbench.datasets.images import write_image
from workbench.datasets.tum import write_tum

log = logging.getLogger("workbench.bop")

DEPTH_SCALES = (0.1, 1.0, 10.0)  # mm per depth unit the writer tries, finest first (0.1 mm: YCB-Video's own)


def model_info_for(model: ObjectModel, vertices: np.ndarray) -> BopModelInfo:
    """models_info entry of a project model: its 3D box (of the PLY's vertices), diameter and symmetries
    (discrete as 4x4 with their offsets; the axis as a continuous symmetry through the origin)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    sym = model.symmetry
    return BopModelInfo(
        diameter=model.diameter if model.diameter > 0 else diameter_of(model.points),
        min_xyz=lo,
        size_xyz=hi - lo,
        symmetries_discrete=sym.discrete_transforms(),
        symmetries_continuous=[] if sym.axis is None else [(np.asarray(sym.axis, float) / np.linalg.norm(sym.axis), np.zeros(3))],
    )


@dataclass
class BopWriteReport:
    scene_dir: Path
    images: int
    skipped: list[SkippedFrame]
    odometry: Path | None  # the TUM odometry written beside the scene (BOP has no field for it), if any


def _xywh(xs: np.ndarray, ys: np.ndarray) -> tuple[int, int, int, int]:
    """misc.calc_2d_bbox of the toolkit, over pixel indices: (x_min, y_min, x_max - x_min, y_max - y_min)."""
    x0, y0 = int(xs.min()), int(ys.min())
    return x0, y0, int(xs.max()) - x0, int(ys.max()) - y0


def _visible_mask(frame: Frame, name: str, class_index: int) -> np.ndarray | None:
    if frame.mask_visible is not None and name in frame.mask_visible:
        return np.asarray(frame.mask_visible[name], dtype=bool)
    if frame.label is not None:
        return frame.label == class_index
    return None


def _gt_info(model: ObjectModel, T_co: np.ndarray, K: CameraIntrinsics, mask: np.ndarray, depth: np.ndarray, visibility: float | None) -> BopGtInfo:
    """scene_gt_info of one instance from its visible mask. The writer renders no silhouettes, so:
    visib_fract is the source's visibility where it has one, else the fraction of the model points
    that project onto the visible mask (59-99 % for unoccluded YCB-Video objects); px_count_all is
    px_count_visib / visib_fract; px_count_valid counts the visible mask's pixels with depth;
    bbox_obj is the box of the projected model points (unclipped, as the toolkit's)."""
    ys, xs = np.nonzero(mask)
    pc = transform_points(T_co, model.points)
    front = pc[pc[:, 2] > IN_FRONT_M]
    if visibility is None:
        uv = np.rint(K.project(front)).astype(np.int64) if len(front) else np.zeros((0, 2), np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        visibility = float(mask[uv[inside, 1], uv[inside, 0]].sum() / len(pc))
    visib = int(len(xs))
    frac = float(np.clip(visibility, 0.0, 1.0)) if visib else 0.0
    if not visib or not len(front):
        return BopGtInfo(NO_BOX, NO_BOX, 0, 0, visib, frac)
    uv = K.project(front)
    return BopGtInfo(
        bbox_obj=_xywh(np.rint(uv[:, 0]), np.rint(uv[:, 1])),  # pixel centres are at whole coordinates
        bbox_visib=_xywh(xs, ys),
        px_count_all=int(round(visib / frac)) if frac > 0 else visib,
        px_count_valid=int(np.count_nonzero(depth[mask] > 0)),
        px_count_visib=visib,
        visib_fract=frac,
    )


def _depth_image(depth: np.ndarray, where: str) -> tuple[np.ndarray, float]:
    """uint16 depth and its depth_scale: the finest of DEPTH_SCALES at which the image's range fits."""
    mm = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64) * MM
    far = float(mm.max(initial=0.0))
    scale = next((s for s in DEPTH_SCALES if far / s <= 65535), DEPTH_SCALES[-1])
    if far / scale > 65535:
        log.warning("%s: depth beyond %.0f m clipped (uint16 at %g mm)", where, 65535 * scale / MM, scale)
    return np.clip(np.rint(mm / scale), 0, 65535).astype(np.uint16), scale


@dataclass
class _SceneFiles:
    """What the scene's JSON files and the odometry get, image by image."""

    cameras: dict[int, BopCamera] = field(default_factory=dict)
    scene_gt: dict[int, list[BopGt]] = field(default_factory=dict)
    scene_gt_info: dict[int, list[BopGtInfo]] = field(default_factory=dict)
    skipped: list[SkippedFrame] = field(default_factory=list)
    odo_stamps: list[float] = field(default_factory=list)
    odo_poses: list[np.ndarray] = field(default_factory=list)


def write_bop_dataset(
    dataset: Dataset, root: Path, scene: int = 0, split: str = "test", frames: int | None = None, progress: bool = False
) -> BopWriteReport:
    """Write any project Dataset as one scene of a BOP dataset (in mm, as BOP is).

    obj_id = class index + 1 (YCB-Video class i is BOP ycbv obj_id i), classes.txt keeps the names;
    models/ holds the meshes (point clouds where a model has none), models_eval/ the model points the
    metrics use; camera poses go to cam_R_w2c / cam_t_w2c where the frames have them, and the
    odometry (BOP has no field for it) to ROOT/trajectories/odometry/<scene:06d>.txt (TUM, one row per
    written image, which BopDataset(odometry=...) reads back). Frames the source skips or that lack
    RGB, depth or visible masks (label image or mask_visible) are skipped and reported.
    """
    root = Path(root)
    out_dir = scene_dir(root, split, scene)
    obj_ids = {name: i + 1 for i, name in enumerate(dataset.classes)}
    _write_models(dataset, root, obj_ids)
    files = _SceneFiles()
    limit = None if frames is None else max(0, int(frames))
    total = len(dataset) if limit is None else min(len(dataset), limit)
    for item in tqdm(islice(dataset, limit), total=total, desc=f"write BOP {out_dir.name}", unit="frame", disable=not progress):
        skip = item if isinstance(item, SkippedFrame) else _unwritable(item)
        if skip is not None:
            files.skipped.append(skip)
        else:
            _write_image(dataset, item, out_dir, obj_ids, files)
    if not files.cameras:
        raise DatasetError(
            f"{dataset.name}: no frame could be written as a BOP image ({files.skipped[0] if files.skipped else 'the dataset has no frames'})"
        )
    odo_path = _write_scene_files(dataset, root, out_dir, int(scene), files)
    for s in files.skipped:
        log.warning("BOP writer skipped %s", s)
    return BopWriteReport(out_dir, len(files.cameras), files.skipped, odo_path)


def _write_models(dataset: Dataset, root: Path, obj_ids: dict[str, int]) -> None:
    """classes.txt, models/ and models_eval/ (PLYs and models_info.json)."""
    write_text(root / "classes.txt", "\n".join(dataset.classes) + "\n")
    infos = {}
    for name, model in dataset.models.items():
        if name not in obj_ids:
            raise DatasetError(f"{dataset.name}: model {name!r} is not among the dataset's classes, so it has no BOP obj_id")
        fname = f"obj_{obj_ids[name]:06d}.ply"
        verts = write_model_ply(root / "models" / fname, model.points, model.mesh, model.appearance)
        write_model_ply(root / "models_eval" / fname, model.points)
        infos[obj_ids[name]] = model_info_for(model, verts)
    write_models_info(root / "models" / "models_info.json", infos)
    write_models_info(root / "models_eval" / "models_info.json", infos)


def _unwritable(frame: Frame) -> SkippedFrame | None:
    """Why a frame cannot be a BOP image, if it cannot."""
    missing = [what for what, v in (("RGB", frame.rgb), ("depth", frame.depth)) if v is None]
    if frame.label is None and frame.mask_visible is None:
        missing.append("visible masks (a label image or mask_visible)")
    return SkippedFrame(frame.index, frame.source, f"no {', '.join(missing)}: a BOP image needs them") if missing else None


def _write_image(dataset: Dataset, frame: Frame, out_dir: Path, obj_ids: dict[str, int], files: _SceneFiles) -> None:
    """One frame's rgb/, depth/ and mask_visib/ images, and its entries of the scene files."""
    im_id = int(frame.image_id)
    if im_id in files.cameras:
        raise DatasetError(f"{frame.source}: image id {im_id} repeats (BOP im_ids are unique within a scene)")
    K = frame.intrinsics or dataset.intrinsics
    depth16, scale = _depth_image(frame.depth, frame.source)
    write_image(out_dir / "rgb" / f"{im_id:06d}.png", np.ascontiguousarray(frame.rgb[:, :, ::-1]))
    write_image(out_dir / "depth" / f"{im_id:06d}.png", depth16)
    T_cw = inv(frame.gt_camera_pose) if frame.gt_camera_pose is not None else None
    files.cameras[im_id] = BopCamera(K.K, scale, T_cw)
    files.scene_gt[im_id], files.scene_gt_info[im_id] = _write_instances(dataset, frame, K, out_dir, obj_ids)
    if frame.odometry_pose is not None:
        files.odo_stamps.append(frame.stamp)
        files.odo_poses.append(frame.odometry_pose)


def _write_instances(
    dataset: Dataset, frame: Frame, K: CameraIntrinsics, out_dir: Path, obj_ids: dict[str, int]
) -> tuple[list[BopGt], list[BopGtInfo]]:
    """The frame's annotated objects: a mask_visib/ image each, and their scene_gt, scene_gt_info entries."""
    im_id = int(frame.image_id)
    gts, gis = [], []
    for name, T_co in frame.gt_object_poses.items():
        if name not in dataset.models:
            log.warning("%s: %s has a pose but no model: left out of scene_gt.json", frame.source, name)
            continue
        mask = _visible_mask(frame, name, obj_ids[name])
        mask = np.zeros(frame.depth.shape, bool) if mask is None else mask
        det = frame.detection(name)
        write_image(out_dir / "mask_visib" / f"{im_id:06d}_{len(gts):06d}.png", mask.astype(np.uint8) * 255)
        gis.append(_gt_info(dataset.models[name], T_co, K, mask, frame.depth, det.visibility if det is not None else None))
        gts.append(BopGt(obj_ids[name], np.asarray(T_co, dtype=np.float64)))
    return gts, gis


def _write_scene_files(dataset: Dataset, root: Path, out_dir: Path, scene: int, files: _SceneFiles) -> Path | None:
    """camera.json, the scene's JSON files, and the odometry where every written image has one; its path."""
    write_camera(root / "camera.json", dataset.intrinsics, files.cameras[min(files.cameras)].depth_scale)
    write_scene_camera(out_dir / "scene_camera.json", files.cameras)
    write_scene_gt(out_dir / "scene_gt.json", files.scene_gt)
    write_scene_gt_info(out_dir / "scene_gt_info.json", files.scene_gt_info)
    if not (dataset.has_odometry and len(files.odo_poses) == len(files.cameras)):
        return None
    odo_path = root / "trajectories" / "odometry" / f"{scene:06d}.txt"
    write_tum(odo_path, np.array(files.odo_stamps), np.stack(files.odo_poses))
    return odo_path
