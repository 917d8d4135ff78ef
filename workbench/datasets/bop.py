"""The BOP format (thodan/bop_toolkit, docs/bop_datasets_format.md): every reader and writer of its
files, as the toolkit's inout.py has them, the dataset reader `BopDataset`, and `write_bop_dataset`,
which writes any project Dataset as a BOP dataset.

Layout: ROOT/camera.json; ROOT/models/{models_info.json, obj_XXXXXX.ply}; optional ROOT/models_eval/
(the point sets pose errors are computed on); optional ROOT/classes.txt (this project's extension:
line i names obj_id i, so YCB-Video names survive a round trip); per scene
ROOT/<split>/<scene:06d>/{scene_camera,scene_gt,scene_gt_info}.json, rgb/ (.png or .jpg), depth/,
mask_visib/<im_id:06d>_<gt_idx:06d>.png.

Units: BOP is millimetres (translations, model vertices, diameters; depth x depth_scale = mm). Every
function here converts at the edge, so the records it takes and returns are in metres.

Boxes: the toolkit's (x, y, w, h) has w = x_max - x_min over the pixels (misc.calc_2d_bbox), so the
workbench's pixel-edge box (x1, y1, x2, y2) is (x, y, x + w + 1, y + h + 1).

A dataset's own models go with its own poses: BOP's ycbv models sit in other frames than the original
YCB-Video models (a per-object offset, cosypose's make_ycbv_compat_models.py), so nothing here mixes
them; the by-name symmetries of workbench.objects are used only where models_info.json carries no
symmetries at all.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import trimesh
from tqdm import tqdm

from workbench.datasets.base import Dataset, DatasetError, FrameError, OdometryNoise
from workbench.datasets.images import image_size, read_color, read_depth, read_mask, write_image
from workbench.datasets.tum import read_tum, write_tum
from workbench.datasets.ycbv import read_classes
from workbench.errors import InputError, OutputError
from workbench.geometry import inv, make_pose, project_to_so3, transform_points
from workbench.objects import (
    BUILTIN_COLORS,
    BUILTIN_SYMMETRIES,
    POSECNN_SYMMETRIC,
    YCB_SYMMETRIES,
    YCBV_CLASSES,
    color_for,
    feature_direction,
    diameter_of,
    sample_points,
    symmetry_for,
)
from workbench.records import CameraIntrinsics, Detection, Frame, ObjectModel, PoseHypotheses, SkippedFrame, Symmetry

log = logging.getLogger("workbench.bop")

MM = 1000.0  # BOP millimetres per metre
ROTATION_TOL = 1e-3  # files store rotations with few digits: closer than this is projected onto SO(3), farther refused
DEPTH_SCALES = (0.1, 1.0, 10.0)  # mm per depth unit the writer tries, finest first (0.1 mm: YCB-Video's own)
NO_BOX = (-1, -1, -1, -1)
MAX_OBJ_ID = 999_999  # obj_XXXXXX.ply has six digits; a larger id is damage (and would size the class list)
RESULT_COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


class BopResultsError(InputError):
    """A BOP results file that cannot be read at all (missing, no header columns)."""


# --- records (metres) ----------------------------------------------------------------------


@dataclass
class BopCamera:
    """One image's entry of scene_camera.json."""

    K: np.ndarray  # 3x3 (cam_K)
    depth_scale: float | None  # depth image x depth_scale = mm
    T_cw: np.ndarray | None = None  # world -> camera (cam_R_w2c, cam_t_w2c), metres


@dataclass
class BopGt:
    """One annotated instance of scene_gt.json."""

    obj_id: int
    T_co: np.ndarray  # model -> camera (cam_R_m2c, cam_t_m2c), metres


@dataclass
class BopGtInfo:
    """One instance's entry of scene_gt_info.json (boxes x, y, w, h; -1s where nothing is visible)."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def visible_box(self) -> tuple[float, float, float, float] | None:
        """bbox_visib as a pixel-edge (x1, y1, x2, y2) box, or None where nothing is visible."""
        x, y, w, h = self.bbox_visib
        if min(x, y, w, h) < 0:
            return None
        return float(x), float(y), float(x + w + 1), float(y + h + 1)


@dataclass
class BopModelInfo:
    """One object's entry of models_info.json."""

    diameter: float  # metres
    min_xyz: np.ndarray | None = None  # (3,) metres
    size_xyz: np.ndarray | None = None  # (3,) metres
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)  # 4x4, translation in metres
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (axis, offset in metres)


@dataclass
class BopResult:
    """One row of a BOP results CSV (bop19 format)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_co: np.ndarray  # 4x4, metres
    time: float = -1.0  # seconds for the image; -1 = not measured (allowed by the toolkit)


# --- JSON helpers ---------------------------------------------------------------------------


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path}: file does not exist")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({str(exc)[:120]})") from None


def _write_text(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _save_json(path: Path, content: dict) -> None:
    """As the toolkit's save_json: one top-level entry per line, in key order (image ids numerically)."""
    lines = [f'  "{k}": {json.dumps(v, sort_keys=True, allow_nan=False)}' for k, v in sorted(content.items())]
    _write_text(path, "{\n" + ",\n".join(lines) + "\n}")


def _by_id(path: Path, content: Any, what: str) -> dict[int, Any]:
    """A top-level object keyed by image or object ids."""
    if not isinstance(content, dict):
        raise DatasetError(f"{path}: expected a JSON object keyed by {what} id, found {type(content).__name__}")
    out = {}
    for key, value in content.items():
        if not (key.strip().isascii() and key.strip().isdigit()):
            raise DatasetError(f"{path}: key {key[:40]!r} is not a {what} id (a whole number >= 0)")
        out[int(key)] = value
    return out


def _entry(e: Any) -> dict:
    if not isinstance(e, dict):
        raise ValueError(f"expected a JSON object, found {type(e).__name__}")
    return e


def _list_of(value: Any, what: str, n: int) -> np.ndarray:
    """`n` finite numbers, else ValueError saying what is wrong."""
    if not isinstance(value, list) or len(value) != n or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise ValueError(f"'{what}' must be a list of {n} numbers")
    a = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.abs(a).max(initial=0) > 1e9:
        raise ValueError(f"'{what}' has NaN, infinite or absurd values")
    return a


def _numbers(entry: dict, key: str, n: int) -> np.ndarray:
    if key not in entry:
        raise ValueError(f"no '{key}'")
    return _list_of(entry[key], key, n)


def _number(entry: dict, key: str, positive: bool = False) -> float:
    value = entry.get(key)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value) or abs(value) > 1e9:
        raise ValueError(f"'{key}' must be a finite number")
    if positive and value <= 0:
        raise ValueError(f"'{key}' must be > 0, found {value}")
    return float(value)


def _whole(entry: dict, key: str, minimum: int, maximum: float = 1e9) -> int:
    v = _number(entry, key)
    if v != round(v) or not minimum <= v <= maximum:
        raise ValueError(f"'{key}' must be a whole number in {minimum}..{maximum:.0f}, found {v}")
    return int(v)


def _rotation(R: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=ROTATION_TOL) or np.linalg.det(R) < 0:
        raise ValueError(f"'{what}' is not a rotation matrix (9 values, row-major)")
    return project_to_so3(R)


def _pose_mm(entry: dict, r_key: str, t_key: str) -> np.ndarray:
    return make_pose(_rotation(_numbers(entry, r_key, 9), r_key), _numbers(entry, t_key, 3) / MM)


def _scaled_translation(T: np.ndarray, factor: float) -> np.ndarray:
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= factor
    return out


def _pose_fields(T: np.ndarray, r_key: str, t_key: str) -> dict[str, list[float]]:
    return {r_key: [float(v) for v in T[:3, :3].reshape(-1)], t_key: [float(v) * MM for v in T[:3, 3]]}


# --- camera.json, scene_camera.json ---------------------------------------------------------


def read_camera(path: Path) -> tuple[CameraIntrinsics, float | None]:
    """camera.json: the sensor's intrinsics and image size, and its depth_scale where given."""
    path = Path(path)
    try:
        c = _entry(_load_json(path))
        K = CameraIntrinsics(
            _number(c, "fx", True), _number(c, "fy", True), _number(c, "cx"), _number(c, "cy"), _whole(c, "width", 1), _whole(c, "height", 1)
        )
        scale = _number(c, "depth_scale", True) if "depth_scale" in c else None
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None
    return K, scale


def write_camera(path: Path, K: CameraIntrinsics, depth_scale: float) -> None:
    _save_json(Path(path), {"cx": K.cx, "cy": K.cy, "depth_scale": depth_scale, "fx": K.fx, "fy": K.fy, "height": K.height, "width": K.width})


def read_scene_camera(path: Path) -> dict[int, BopCamera]:
    path = Path(path)
    out = {}
    for im_id, e in _by_id(path, _load_json(path), "image").items():
        try:
            e = _entry(e)
            if "cam_model" in e and "cam_K" not in e:
                raise ValueError("has a 'cam_model' (BOP24 non-pinhole camera): only pinhole 'cam_K' is supported")
            K = _numbers(e, "cam_K", 9).reshape(3, 3)
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ValueError("'cam_K' must have positive focal lengths")
            scale = _number(e, "depth_scale", True) if "depth_scale" in e else None
            T_cw = _pose_mm(e, "cam_R_w2c", "cam_t_w2c") if "cam_R_w2c" in e or "cam_t_w2c" in e else None
        except ValueError as exc:
            raise DatasetError(f"{path}: image {im_id}: {exc}") from None
        out[im_id] = BopCamera(K, scale, T_cw)
    return out


def write_scene_camera(path: Path, cameras: dict[int, BopCamera]) -> None:
    content = {}
    for im_id, cam in cameras.items():
        e: dict[str, Any] = {"cam_K": [float(v) for v in np.asarray(cam.K).reshape(-1)]}
        if cam.depth_scale is not None:
            e["depth_scale"] = float(cam.depth_scale)
        if cam.T_cw is not None:
            e |= _pose_fields(cam.T_cw, "cam_R_w2c", "cam_t_w2c")
        content[int(im_id)] = e
    _save_json(Path(path), content)


# --- scene_gt.json, scene_gt_info.json ------------------------------------------------------


def _read_instances(path: Path, parse: Callable[[dict], Any]) -> dict[int, list]:
    """A per-image list of instances (scene_gt.json, scene_gt_info.json), each entry parsed by
    `parse` (which raises ValueError); an error names the file, image and instance."""
    path = Path(path)
    out = {}
    for im_id, items in _by_id(path, _load_json(path), "image").items():
        if not isinstance(items, list):
            raise DatasetError(f"{path}: image {im_id}: expected a list of instances, found {type(items).__name__}")
        parsed = []
        for k, e in enumerate(items):
            try:
                parsed.append(parse(_entry(e)))
            except ValueError as exc:
                raise DatasetError(f"{path}: image {im_id}, instance {k}: {exc}") from None
        out[im_id] = parsed
    return out


def read_scene_gt(path: Path) -> dict[int, list[BopGt]]:
    return _read_instances(path, lambda e: BopGt(_whole(e, "obj_id", 1, MAX_OBJ_ID), _pose_mm(e, "cam_R_m2c", "cam_t_m2c")))


def write_scene_gt(path: Path, scene_gt: dict[int, list[BopGt]]) -> None:
    content = {int(i): [{"obj_id": int(g.obj_id)} | _pose_fields(g.T_co, "cam_R_m2c", "cam_t_m2c") for g in gts] for i, gts in scene_gt.items()}
    _save_json(Path(path), content)


def _box(e: Any, key: str) -> tuple[int, int, int, int]:
    a = _numbers(e, key, 4)
    if np.any(a != np.round(a)):
        raise ValueError(f"'{key}' must be 4 whole numbers (x, y, width, height)")
    return tuple(int(v) for v in a)


def _parse_gt_info(e: dict) -> BopGtInfo:
    # bbox_obj and the pixel counts are informative only: older files may lack them
    count = {c: _whole(e, c, -1) if c in e else -1 for c in ("px_count_all", "px_count_valid", "px_count_visib")}
    frac = _number(e, "visib_fract")
    if not 0.0 <= frac <= 1.0:
        raise ValueError(f"'visib_fract' must lie in 0..1, found {frac}")
    return BopGtInfo(_box(e, "bbox_obj") if "bbox_obj" in e else NO_BOX, _box(e, "bbox_visib"), **count, visib_fract=frac)


def read_scene_gt_info(path: Path) -> dict[int, list[BopGtInfo]]:
    return _read_instances(path, _parse_gt_info)


def write_scene_gt_info(path: Path, scene_gt_info: dict[int, list[BopGtInfo]]) -> None:
    content = {
        int(i): [
            {
                "bbox_obj": [int(v) for v in g.bbox_obj],
                "bbox_visib": [int(v) for v in g.bbox_visib],
                "px_count_all": int(g.px_count_all),
                "px_count_valid": int(g.px_count_valid),
                "px_count_visib": int(g.px_count_visib),
                "visib_fract": float(g.visib_fract),
            }
            for g in infos
        ]
        for i, infos in scene_gt_info.items()
    }
    _save_json(Path(path), content)


# --- models_info.json and model PLYs ---------------------------------------------------------


def read_models_info(path: Path) -> dict[int, BopModelInfo]:
    path = Path(path)
    out = {}
    for obj_id, e in _by_id(path, _load_json(path), "object").items():
        try:
            if not 1 <= obj_id <= MAX_OBJ_ID:
                raise ValueError(f"obj_id must lie in 1..{MAX_OBJ_ID}")
            e = _entry(e)
            has_box = all(k in e for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"))
            disc = e.get("symmetries_discrete", [])
            cont = e.get("symmetries_continuous", [])
            if not isinstance(disc, list) or not isinstance(cont, list):
                raise ValueError("'symmetries_discrete' and 'symmetries_continuous' must be lists")
            discrete = []
            for k, s in enumerate(disc):
                T = _list_of(s, f"symmetries_discrete[{k}]", 16).reshape(4, 4)
                if not np.allclose(T[3], [0, 0, 0, 1]):
                    raise ValueError(f"symmetries_discrete[{k}] is not a rigid 4x4 transform (last row must be 0 0 0 1)")
                discrete.append(make_pose(_rotation(T[:3, :3], f"symmetries_discrete[{k}]"), T[:3, 3] / MM))
            continuous = []
            for k, s in enumerate(cont):
                s = _entry(s)
                axis = _numbers(s, "axis", 3)
                if np.linalg.norm(axis) < 1e-9:
                    raise ValueError(f"symmetries_continuous[{k}]: 'axis' is zero")
                offset = _numbers(s, "offset", 3) / MM if "offset" in s else np.zeros(3)
                continuous.append((axis / np.linalg.norm(axis), offset))
            out[obj_id] = BopModelInfo(
                diameter=_number(e, "diameter", True) / MM,
                min_xyz=np.array([_number(e, f"min_{a}") for a in "xyz"]) / MM if has_box else None,
                size_xyz=np.array([_number(e, f"size_{a}") for a in "xyz"]) / MM if has_box else None,
                symmetries_discrete=discrete,
                symmetries_continuous=continuous,
            )
        except ValueError as exc:
            raise DatasetError(f"{path}: object {obj_id}: {exc}") from None
    return out


def write_models_info(path: Path, infos: dict[int, BopModelInfo]) -> None:
    content = {}
    for obj_id, info in infos.items():
        e: dict[str, Any] = {"diameter": info.diameter * MM}
        if info.min_xyz is not None and info.size_xyz is not None:
            e |= {f"min_{a}": float(v) * MM for a, v in zip("xyz", info.min_xyz)}
            e |= {f"size_{a}": float(v) * MM for a, v in zip("xyz", info.size_xyz)}
        if info.symmetries_discrete:
            e["symmetries_discrete"] = [[float(v) for v in _scaled_translation(T, MM).reshape(-1)] for T in info.symmetries_discrete]
        if info.symmetries_continuous:
            e["symmetries_continuous"] = [{"axis": [float(v) for v in a], "offset": [float(v) * MM for v in o]} for a, o in info.symmetries_continuous]
        content[int(obj_id)] = e
    _save_json(Path(path), content)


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
            log.warning("%s: %d continuous symmetries; the workbench keeps one axis (%s)", where, len(info.symmetries_continuous), np.round(a, 3).tolist())
        if np.linalg.norm(offset) > 1e-6:
            log.warning("%s: the continuous symmetry's axis passes %.4g m off the origin; the workbench's axes pass through it (offset dropped)", where, np.linalg.norm(offset))
    return Symmetry(
        axis=axis,
        discrete=tuple(tuple(tuple(float(v) for v in row) for row in T[:3, :3]) for T in discrete),
        discrete_offsets=tuple(offsets) if any(np.linalg.norm(o) > 1e-12 for o in offsets) else (),
    )


def read_model_ply(path: Path) -> tuple[np.ndarray, trimesh.Trimesh | None]:
    """Vertices (M, 3) and the mesh (None for a point cloud) of a model PLY, in metres."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: model file is missing")
    try:
        loaded = trimesh.load(path, file_type="ply", process=False, skip_materials=True)
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_mesh() if loaded.geometry else None
    except Exception as exc:  # trimesh raises anything on damaged files
        raise DatasetError(f"{path}: cannot read PLY ({type(exc).__name__}: {str(exc)[:120]})") from None
    verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if verts.ndim != 2 or len(verts) == 0 or verts.shape[1] != 3 or not np.all(np.isfinite(verts)) or np.abs(verts).max() > 1e7:
        raise DatasetError(f"{path}: the model has no vertices, or NaN / absurd ones (BOP models are in mm)")
    verts = verts / MM
    mesh = None
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        mesh = trimesh.Trimesh(vertices=verts, faces=np.asarray(loaded.faces), process=False)
    return verts, mesh


def write_model_ply(path: Path, points: np.ndarray, mesh: trimesh.Trimesh | None = None) -> np.ndarray:
    """The mesh (with vertex normals, as BOP models have), else the points as a point cloud, in mm
    (ASCII PLY, as BOP ships them). Returns the vertices written, in metres."""
    path = Path(path)
    if mesh is not None:
        out = trimesh.Trimesh(vertices=np.asarray(mesh.vertices) * MM, faces=np.asarray(mesh.faces), process=False)
        data = out.export(file_type="ply", encoding="ascii", vertex_normal=True)
        verts = np.asarray(mesh.vertices, dtype=np.float64)
    else:
        data = trimesh.PointCloud(np.asarray(points) * MM).export(file_type="ply", encoding="ascii")
        verts = np.asarray(points, dtype=np.float64)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return verts


# --- results CSV ----------------------------------------------------------------------------


def read_bop_results(path: Path) -> tuple[list[BopResult], dict[str, int]]:
    """Rows of a BOP results CSV (`scene_id,im_id,obj_id,score,R,t,time`; R 9 values row-major, t in
    mm, space-separated inside their fields) and counts of the rows dropped: wrong field count or a
    field that is not a number (bad_fields), NaN / infinite values (nan), R not a rotation within
    ROTATION_TOL (not_rotation). The header may be left out, as the toolkit allows; `time` is optional."""
    path = Path(path)
    if not path.is_file():
        raise BopResultsError(f"{path}: BOP results file does not exist")
    try:
        lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise BopResultsError(f"{path}: cannot read ({exc.strerror})") from None
    lines = [(n, ln) for n, ln in enumerate(lines, 1) if ln.strip()]
    if lines:
        lines[0] = (lines[0][0], lines[0][1].lstrip("\ufeff"))
    cols = list(RESULT_COLUMNS)
    if lines and not lines[0][1].split(",")[0].strip().lstrip("-").isdigit():
        cols = [c.strip() for c in lines.pop(0)[1].split(",")]
        missing = [c for c in RESULT_COLUMNS[:6] if c not in cols]
        if missing:
            raise BopResultsError(f"{path}: header lacks column(s) {', '.join(missing)} (need {','.join(RESULT_COLUMNS)})")
    at = {c: cols.index(c) for c in RESULT_COLUMNS if c in cols}
    counts = {"rows": len(lines), "dropped_bad_fields": 0, "dropped_nan": 0, "dropped_not_rotation": 0}
    rows = []
    for lineno, line in lines:
        f = line.split(",")
        try:
            if len(f) != len(cols):
                raise ValueError
            ids = [int(f[at[c]]) for c in ("scene_id", "im_id", "obj_id")]
            score = float(f[at["score"]])
            R = np.array([float(v) for v in f[at["R"]].split()])
            t = np.array([float(v) for v in f[at["t"]].split()])
            run_time = float(f[at["time"]]) if "time" in at else -1.0
            if R.size != 9 or t.size != 3:
                raise ValueError
        except ValueError:
            counts["dropped_bad_fields"] += 1
            continue
        if not (np.isfinite(score) and np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.abs(t).max() < 1e9):
            counts["dropped_nan"] += 1
            continue
        try:
            R = _rotation(R, "R")
        except ValueError:
            counts["dropped_not_rotation"] += 1
            continue
        rows.append(BopResult(ids[0], ids[1], ids[2], score, make_pose(R, t / MM), run_time))
    dropped = {k: v for k, v in counts.items() if k != "rows" and v}
    if dropped:
        log.warning("%s: %s", path, ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in dropped.items()))
    return rows, counts


def _result_line(r: BopResult) -> str:
    R = " ".join(repr(float(v)) for v in r.T_co[:3, :3].reshape(-1))
    t = " ".join(repr(float(v) * MM) for v in r.T_co[:3, 3])
    run_time = repr(float(r.time)) if r.time >= 0 else "-1"
    return f"{r.scene_id},{r.im_id},{r.obj_id},{float(r.score)!r},{R},{t},{run_time}"


def write_bop_results(path: Path, rows: Iterable[BopResult]) -> None:
    """A results CSV the toolkit's load_bop_results reads (t in mm, time -1 where not measured)."""
    _write_text(Path(path), "\n".join([",".join(RESULT_COLUMNS), *map(_result_line, rows)]) + "\n")


class BopResultsStream:
    """A results CSV written frame by frame (a killed run keeps the frames it finished)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf8")
        self._f.write(",".join(RESULT_COLUMNS) + "\n")

    def add(self, rows: Iterable[BopResult]) -> None:
        lines = [_result_line(r) for r in rows]
        if lines:
            self._f.write("\n".join(lines) + "\n")
            self._f.flush()

    def close(self) -> None:
        self._f.close()


def bop_scene_id(dataset: Dataset) -> int:
    """The scene id a dataset's results rows carry: a BOP dataset's own, a YCB-Video video's
    number (BOP's ycbv scene i is video i), else 0 (the built-in scene as `generate --format bop` writes it)."""
    scene = getattr(dataset, "scene", None)
    video = getattr(dataset, "video", None)
    if scene is None and isinstance(video, str) and video.isdigit():
        scene = int(video)
    return int(scene) if scene is not None else 0


def bop_result_rows(scene_id: int, im_id: int, hypotheses: Iterable[PoseHypotheses], obj_ids: dict[str, int], time: float = -1.0) -> list[BopResult]:
    """Every hypothesis of one image as a results row; score = its weight (equal weights where none)."""
    rows = []
    for h in hypotheses:
        if h.object not in obj_ids:
            raise InputError(f"object {h.object!r} has no BOP obj_id (known: {', '.join(sorted(obj_ids)) or 'none'})")
        for T, w in zip(h.poses, h.weights_or_equal()):
            rows.append(BopResult(int(scene_id), int(im_id), obj_ids[h.object], float(w), np.array(T, dtype=np.float64), time))
    return rows


def bop_obj_ids(dataset: Dataset) -> dict[str, int]:
    """name -> BOP obj_id: a BOP dataset's own ids, else class index + 1 (YCB-Video class i is ycbv obj_id i)."""
    ids = getattr(dataset, "obj_ids", None)
    return dict(ids) if ids is not None else {n: i + 1 for i, n in enumerate(dataset.classes)}


# --- the dataset ----------------------------------------------------------------------------


def load_bop_model(root: Path, obj_id: int, name: str, models_info: dict[int, BopModelInfo]) -> ObjectModel:
    """One model of a BOP root (metres): its PLY, the eval points where models_eval/ has them, and
    the symmetries of models_info.json (by name where the file states none at all)."""
    where = f"{root / 'models' / 'models_info.json'}: object {obj_id} ({name})"
    verts, mesh = read_model_ply(root / "models" / f"obj_{obj_id:06d}.ply")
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
    return ObjectModel(name, points, mesh, diameter, sym, BUILTIN_COLORS.get(name) or color_for(name))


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


def scene_dir(root: Path, split: str, scene: int) -> Path:
    return Path(root) / split / f"{int(scene):06d}"


def is_bop_root(path: Path) -> bool:
    path = Path(path)
    return (path / "models").is_dir() and any(path.glob("*/[0-9][0-9][0-9][0-9][0-9][0-9]/scene_camera.json"))


def _find(folder: Path, im_id: int, exts: tuple[str, ...]) -> Path:
    for ext in exts:
        p = folder / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    raise FrameError(f"{folder.name}/{im_id:06d}{exts[0]} is missing" + (f" (nor {', '.join(exts[1:])})" if len(exts) > 1 else ""))


class BopDataset:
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
            raise DatasetError(f"{self.dir}: scene {int(scene)} of split {split!r} not found; {root / split} has {', '.join(scenes[:20]) or 'no scenes'}")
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
        names = bop_class_names(root)
        n = max(len(names), max(ids), max(self.models_info, default=0))
        self.classes = [names[i - 1] if i <= len(names) else f"obj_{i:06d}" for i in range(1, n + 1)]
        if len(set(self.classes)) != len(self.classes):
            raise DatasetError(f"{root / 'classes.txt'}: names must be unique (line i names obj_id i)")
        if len(names) and max(ids) > len(names):
            log.warning("%s: obj_id %d has no name (the class list has %d): named obj_XXXXXX", root, max(ids), len(names))
        self.obj_names = {i: self.classes[i - 1] for i in range(1, n + 1)}
        self.obj_ids = {name: i for i, name in self.obj_names.items()}
        self.models = {self.obj_names[i]: self._model(i) for i in ids}
        K = self.cameras[self.all_ids[0]].K
        self.intrinsics = CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), *self.camera_size)
        self.gt_landmarks: dict[str, np.ndarray] = {}
        for im_id in self.all_ids:
            T_wc = self._camera_pose(im_id)
            for g in self.gt.get(im_id, []) if T_wc is not None else []:
                self.gt_landmarks.setdefault(self.obj_names[g.obj_id], T_wc @ g.T_co)  # BOP scenes are static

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

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        for k, im_id in enumerate(self.ids):
            try:
                yield self._frame(k, im_id)
            except FrameError as exc:
                yield SkippedFrame(k, f"{self.dir}/{im_id:06d}", str(exc))


# --- writing any dataset as BOP -------------------------------------------------------------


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
    front = pc[pc[:, 2] > 1e-3]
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
    _write_text(root / "classes.txt", "\n".join(dataset.classes) + "\n")
    infos = {}
    for name, model in dataset.models.items():
        if name not in obj_ids:
            raise DatasetError(f"{dataset.name}: model {name!r} is not among the dataset's classes, so it has no BOP obj_id")
        fname = f"obj_{obj_ids[name]:06d}.ply"
        verts = write_model_ply(root / "models" / fname, model.points, model.mesh)
        write_model_ply(root / "models_eval" / fname, model.points)
        infos[obj_ids[name]] = model_info_for(model, verts)
    write_models_info(root / "models" / "models_info.json", infos)
    write_models_info(root / "models_eval" / "models_info.json", infos)

    cameras: dict[int, BopCamera] = {}
    scene_gt: dict[int, list[BopGt]] = {}
    scene_gt_info: dict[int, list[BopGtInfo]] = {}
    skipped: list[SkippedFrame] = []
    odo_stamps: list[float] = []
    odo_poses: list[np.ndarray] = []
    limit = None if frames is None else max(0, int(frames))
    total = len(dataset) if limit is None else min(len(dataset), limit)
    for item in tqdm(islice(dataset, limit), total=total, desc=f"write BOP {out_dir.name}", unit="frame", disable=not progress):
        if isinstance(item, SkippedFrame):
            skipped.append(item)
            continue
        frame: Frame = item
        missing = [what for what, v in (("RGB", frame.rgb), ("depth", frame.depth)) if v is None]
        if frame.label is None and frame.mask_visible is None:
            missing.append("visible masks (a label image or mask_visible)")
        if missing:
            skipped.append(SkippedFrame(frame.index, frame.source, f"no {', '.join(missing)}: a BOP image needs them"))
            continue
        im_id = int(frame.image_id)
        if im_id in cameras:
            raise DatasetError(f"{frame.source}: image id {im_id} repeats (BOP im_ids are unique within a scene)")
        K = frame.intrinsics or dataset.intrinsics
        depth16, scale = _depth_image(frame.depth, frame.source)
        write_image(out_dir / "rgb" / f"{im_id:06d}.png", np.ascontiguousarray(frame.rgb[:, :, ::-1]))
        write_image(out_dir / "depth" / f"{im_id:06d}.png", depth16)
        T_cw = inv(frame.gt_camera_pose) if frame.gt_camera_pose is not None else None
        cameras[im_id] = BopCamera(K.K, scale, T_cw)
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
        scene_gt[im_id], scene_gt_info[im_id] = gts, gis
        if frame.odometry_pose is not None:
            odo_stamps.append(frame.timestamp if frame.timestamp is not None else float(frame.index))
            odo_poses.append(frame.odometry_pose)
    if not cameras:
        raise DatasetError(f"{dataset.name}: no frame could be written as a BOP image ({skipped[0] if skipped else 'the dataset has no frames'})")
    write_camera(root / "camera.json", dataset.intrinsics, cameras[min(cameras)].depth_scale)
    write_scene_camera(out_dir / "scene_camera.json", cameras)
    write_scene_gt(out_dir / "scene_gt.json", scene_gt)
    write_scene_gt_info(out_dir / "scene_gt_info.json", scene_gt_info)
    odo_path = None
    if dataset.has_odometry and len(odo_poses) == len(cameras):
        odo_path = root / "trajectories" / "odometry" / f"{int(scene):06d}.txt"
        write_tum(odo_path, np.array(odo_stamps), np.stack(odo_poses))
    for s in skipped:
        log.warning("BOP writer skipped %s", s)
    return BopWriteReport(out_dir, len(cameras), skipped, odo_path)


def open_bop(spec: str, opts) -> BopDataset:
    """The `bop` dataset format (workbench.datasets.DATASETS): --scene, or the split's only scene."""
    root = Path(spec)
    scene = opts.scene
    if scene is None:
        split_dir = root / opts.split
        scenes = sorted(p.name for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()) if split_dir.is_dir() else []
        if len(scenes) != 1:
            raise DatasetError(f"{split_dir}: choose a scene with --scene ({', '.join(str(int(s)) for s in scenes[:30]) or 'none found'})")
        scene = int(scenes[0])
    return BopDataset(root, scene, split=opts.split, frames=opts.frames, load_images=opts.images, odometry=opts.odometry, trajectory=opts.trajectory)
