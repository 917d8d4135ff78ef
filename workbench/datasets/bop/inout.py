"""BOP files, one read/write pair per format as the toolkit's inout.py: camera.json,
scene_camera.json, scene_gt.json, scene_gt_info.json, models_info.json, model PLYs. Records are in
metres; millimetres exist only in the files. A malformed file is a DatasetError naming the file
(and the image, instance or object)."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh

from workbench.core.errors import OutputError
from workbench.core.geometry import make_pose, project_to_so3
from workbench.core.records import Appearance, CameraIntrinsics
from workbench.datasets.base import DatasetError

MM = 1000.0  # BOP millimetres per metre
ROTATION_TOL = 1e-3  # files store rotations with few digits: closer than this is projected onto SO(3), farther refused
NO_BOX = (-1, -1, -1, -1)
MAX_OBJ_ID = 999_999  # obj_XXXXXX.ply has six digits; a larger id is damage (and would size the class list)


def scene_dir(root: Path, split: str, scene: int) -> Path:
    return Path(root) / split / f"{int(scene):06d}"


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


# --- JSON helpers ---------------------------------------------------------------------------


def load_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path}: file does not exist")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({str(exc)[:120]})") from None


def write_text(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None


def save_json(path: Path, content: dict) -> None:
    """As the toolkit's save_json: one top-level entry per line, in key order (image ids numerically)."""
    lines = [f'  "{k}": {json.dumps(v, sort_keys=True, allow_nan=False)}' for k, v in sorted(content.items())]
    write_text(path, "{\n" + ",\n".join(lines) + "\n}")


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


def as_rotation(R: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=ROTATION_TOL) or np.linalg.det(R) < 0:
        raise ValueError(f"'{what}' is not a rotation matrix (9 values, row-major)")
    return project_to_so3(R)


def _pose_mm(entry: dict, r_key: str, t_key: str) -> np.ndarray:
    return make_pose(as_rotation(_numbers(entry, r_key, 9), r_key), _numbers(entry, t_key, 3) / MM)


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
        c = _entry(load_json(path))
        K = CameraIntrinsics(
            _number(c, "fx", True), _number(c, "fy", True), _number(c, "cx"), _number(c, "cy"), _whole(c, "width", 1), _whole(c, "height", 1)
        )
        scale = _number(c, "depth_scale", True) if "depth_scale" in c else None
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from None
    return K, scale


def write_camera(path: Path, K: CameraIntrinsics, depth_scale: float) -> None:
    save_json(Path(path), {"cx": K.cx, "cy": K.cy, "depth_scale": depth_scale, "fx": K.fx, "fy": K.fy, "height": K.height, "width": K.width})


def read_scene_camera(path: Path) -> dict[int, BopCamera]:
    path = Path(path)
    out = {}
    for im_id, e in _by_id(path, load_json(path), "image").items():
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
    save_json(Path(path), content)


# --- scene_gt.json, scene_gt_info.json ------------------------------------------------------


def _read_instances(path: Path, parse: Callable[[dict], Any]) -> dict[int, list]:
    """A per-image list of instances (scene_gt.json, scene_gt_info.json), each entry parsed by
    `parse` (which raises ValueError); an error names the file, image and instance."""
    path = Path(path)
    out = {}
    for im_id, items in _by_id(path, load_json(path), "image").items():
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
    save_json(Path(path), content)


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
    save_json(Path(path), content)


# --- models_info.json, model PLYs ---------------------------------------------------------


def read_models_info(path: Path) -> dict[int, BopModelInfo]:
    path = Path(path)
    out = {}
    for obj_id, e in _by_id(path, load_json(path), "object").items():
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
                discrete.append(make_pose(as_rotation(T[:3, :3], f"symmetries_discrete[{k}]"), T[:3, 3] / MM))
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
            e["symmetries_continuous"] = [
                {"axis": [float(v) for v in a], "offset": [float(v) * MM for v in o]} for a, o in info.symmetries_continuous
            ]
        content[int(obj_id)] = e
    save_json(Path(path), content)


def read_model_ply(path: Path) -> tuple[np.ndarray, trimesh.Trimesh | None, Appearance | None, str | None]:
    """Vertices (M, 3) and the mesh (None for a point cloud) of a model PLY, in metres, with its
    appearance (a `TextureFile` with per-vertex UVs, as BOP's own models, or vertex colours) and
    the problem with a texture it names (missing, unreadable, absurd: the model is then untextured)."""
    from workbench.core.objects import appearance_of

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: model file is missing")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a missing TextureFile: appearance_of names it
            loaded = trimesh.load(path, file_type="ply", process=False)
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_mesh() if loaded.geometry else None
    except Exception as exc:  # trimesh raises anything on damaged files
        raise DatasetError(f"{path}: cannot read PLY ({type(exc).__name__}: {str(exc)[:120]})") from None
    verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if verts.ndim != 2 or len(verts) == 0 or verts.shape[1] != 3 or not np.all(np.isfinite(verts)) or np.abs(verts).max() > 1e7:
        raise DatasetError(f"{path}: the model has no vertices, or NaN / absurd ones (BOP models are in mm)")
    verts = verts / MM
    mesh, appearance, problem = None, None, None
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        mesh = trimesh.Trimesh(vertices=verts, faces=np.asarray(loaded.faces), process=False)
        appearance, problem = appearance_of(loaded, path)
    return verts, mesh, appearance, problem


def write_model_ply(path: Path, points: np.ndarray, mesh: trimesh.Trimesh | None = None, appearance: Appearance | None = None) -> np.ndarray:
    """The mesh (with vertex normals, as BOP models have), else the points as a point cloud, in mm
    (ASCII PLY, as BOP ships them), with its appearance: a texture map written beside it (PNG,
    named in a `TextureFile` comment, UVs per vertex, as BOP's own models) or vertex colours.
    Returns the vertices written, in metres."""
    path = Path(path)
    texture = None
    if mesh is not None:
        visual = None
        if appearance is not None and appearance.texture is not None and appearance.uv is not None:
            visual = trimesh.visual.texture.TextureVisuals(uv=np.asarray(appearance.uv, np.float64))
            texture = path.with_suffix(".png")
        elif appearance is not None and appearance.vertex_colors is not None:
            visual = trimesh.visual.color.ColorVisuals(vertex_colors=np.asarray(appearance.vertex_colors))
        out = trimesh.Trimesh(vertices=np.asarray(mesh.vertices) * MM, faces=np.asarray(mesh.faces), visual=visual, process=False)
        data = out.export(file_type="ply", encoding="ascii", vertex_normal=True)
        if texture is not None:  # BOP's way of naming a model's texture map
            magic, fmt, rest = (data if isinstance(data, str) else data.decode()).split("\n", 2)  # "ply", "format ascii 1.0", the rest
            data = "\n".join([magic, fmt, f"comment TextureFile {texture.name}", rest])
        verts = np.asarray(mesh.vertices, dtype=np.float64)
    else:
        data = trimesh.PointCloud(np.asarray(points) * MM).export(file_type="ply", encoding="ascii")
        verts = np.asarray(points, dtype=np.float64)
    if texture is not None:
        import cv2

        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(texture), cv2.cvtColor(np.asarray(appearance.texture), cv2.COLOR_RGB2BGR)):
            raise OutputError(f"{texture}: cannot write the texture map")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return verts
