"""Object models: the built-in ambiguous shapes, YCB-Video model folders, symmetry descriptions."""

from __future__ import annotations

import dataclasses
import logging
import warnings
import zlib
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from workbench.core.errors import InputError
from workbench.core.geometry import rotation_about
from workbench.core.records import ObjectModel, Symmetry

# YCB-Video's 21 classes in its own order (classes.txt of the YCB_Video_toolbox); BOP's ycbv numbers
# its objects obj_000001 ... obj_000021 in this order.
YCBV_CLASSES = (
    "002_master_chef_can",
    "003_cracker_box",
    "004_sugar_box",
    "005_tomato_soup_can",
    "006_mustard_bottle",
    "007_tuna_fish_can",
    "008_pudding_box",
    "009_gelatin_box",
    "010_potted_meat_can",
    "011_banana",
    "019_pitcher_base",
    "021_bleach_cleanser",
    "024_bowl",
    "025_mug",
    "035_power_drill",
    "036_wood_block",
    "037_scissors",
    "040_large_marker",
    "051_large_clamp",
    "052_extra_large_clamp",
    "061_foam_brick",
)

# The PoseCNN protocol's ADD-S set for YCB-Video (the BOP list also counts the can, mug and marker).
POSECNN_SYMMETRIC = ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")

N_MODEL_POINTS = 2620  # as YCB-Video's points.xyz


class ModelError(InputError):
    pass


def _flip(axis) -> tuple[tuple[float, ...], ...]:
    R = rotation_about(np.asarray(axis, float), np.pi)
    R[np.abs(R) < 1e-12] = 0.0
    return tuple(tuple(float(v) for v in row) for row in R)


def diameter_of(points: np.ndarray) -> float:
    pts = points
    if len(points) > 50:
        try:
            pts = points[ConvexHull(points).vertices]
        except Exception:  # flat or degenerate point sets: fall back to all points
            pts = points
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


class _EvenSamplingShortfall(logging.Filter):
    """trimesh's sample_surface_even says "only got N/M samples!" when its even spacing leaves it
    short; sample_points tops the rest up at once, so the line tells the user nothing."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "samples!" not in record.getMessage()


logging.getLogger("trimesh.sample").addFilter(_EvenSamplingShortfall())


def sample_points(mesh: trimesh.Trimesh, count: int = N_MODEL_POINTS, seed: int = 0) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    if len(pts) < count:  # even sampling may return fewer; top up with plain sampling
        logging.getLogger("workbench.core.objects").debug("even sampling gave %d of %d surface points; the rest sampled at random", len(pts), count)
        extra, _ = trimesh.sample.sample_surface(mesh, count - len(pts), seed=seed + 1)
        pts = np.vstack([pts, extra])
    return np.asarray(pts, dtype=np.float64)


# --- built-in shapes (YCB-like sizes in metres; the scene scales them up) ------------------


def _revolve(profile_rz: list[tuple[float, float]], sections: int = 48) -> trimesh.Trimesh:
    return trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=sections)


def _mug_mesh() -> trimesh.Trimesh:
    r, h, wall = 0.042, 0.10, 0.006
    body = _revolve([(0, -h / 2), (r, -h / 2), (r, h / 2), (r - wall, h / 2), (r - wall, -h / 2 + wall), (0, -h / 2 + wall)])
    handle = trimesh.creation.torus(major_radius=0.028, minor_radius=0.008, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # ring in the x-z plane
    handle.apply_translation([r + 0.012, 0, 0])
    return trimesh.util.concatenate([body, handle])


def _can_mesh() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.034, height=0.10, sections=48)


def _box_mesh() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=[0.16, 0.06, 0.21])


def _bowl_mesh() -> trimesh.Trimesh:
    prof = [(0.0, -0.028)]
    for a in np.linspace(0, np.pi / 2, 10):
        prof.append((0.03 + 0.05 * np.sin(a), -0.028 + 0.055 * (1 - np.cos(a))))
    for a in np.linspace(np.pi / 2, 0, 10):
        prof.append((0.03 + 0.044 * np.sin(a), -0.022 + 0.049 * (1 - np.cos(a))))
    prof.append((0.0, -0.022))
    return _revolve(prof)


def _clamp_mesh() -> trimesh.Trimesh:
    # A bar along x with a jaw block at +x, symmetric under a flip about x except a thin knob on
    # +z: seen from either side it looks the same (the mirror ambiguity of YCB's clamps).
    bar = trimesh.creation.box(extents=[0.20, 0.03, 0.025])
    jaw = trimesh.creation.box(extents=[0.04, 0.11, 0.025])
    jaw.apply_translation([0.08, 0, 0])
    knob = trimesh.creation.box(extents=[0.03, 0.02, 0.008])
    knob.apply_translation([-0.06, 0, 0.0165])
    return trimesh.util.concatenate([bar, jaw, knob])


BUILTIN_COLORS = {
    "mug": (200, 60, 50),
    "can": (60, 120, 200),
    "box": (220, 180, 60),
    "bowl": (80, 170, 90),
    "clamp": (160, 90, 200),
}

BUILTIN_SYMMETRIES = {
    "mug": Symmetry(axis=(0.0, 0.0, 1.0), feature=(1.0, 0.0, 0.0)),
    "can": Symmetry(axis=(0.0, 0.0, 1.0), adds=True),
    "box": Symmetry(discrete=(_flip([1, 0, 0]), _flip([0, 1, 0]), _flip([0, 0, 1])), adds=True),
    "bowl": Symmetry(axis=(0.0, 0.0, 1.0), adds=True),
    "clamp": Symmetry(discrete=(_flip([1, 0, 0]),), adds=True),
}

_BUILTIN_MESHES = {"mug": _mug_mesh, "can": _can_mesh, "box": _box_mesh, "bowl": _bowl_mesh, "clamp": _clamp_mesh}
BUILTIN_NAMES = tuple(_BUILTIN_MESHES)


def builtin_model(name: str, scale: float = 1.0, seed: int = 0) -> ObjectModel:
    if name not in _BUILTIN_MESHES:
        raise ModelError(f"unknown built-in object {name!r}; choose from {', '.join(BUILTIN_NAMES)}")
    mesh = _BUILTIN_MESHES[name]()
    mesh.apply_scale(scale)
    pts = sample_points(mesh, seed=seed)
    return ObjectModel(name, pts, mesh, diameter_of(pts), BUILTIN_SYMMETRIES[name], BUILTIN_COLORS[name])


def builtin_models(scale: float = 1.0) -> dict[str, ObjectModel]:
    return {n: builtin_model(n, scale) for n in BUILTIN_NAMES}


def scaled(model: ObjectModel, scale: float) -> ObjectModel:
    mesh = None
    if model.mesh is not None:
        mesh = model.mesh.copy()
        mesh.apply_scale(scale)
    return dataclasses.replace(model, points=model.points * scale, mesh=mesh, diameter=model.diameter * scale)


# --- YCB-Video models --------------------------------------------------------------------

# Symmetry of the YCB-Video classes in their model frames (checked on points.xyz: the cans,
# bowl and mug have their axis along z, the marker along y; boxes are flipped about their axes;
# the clamps about their long axis, y).
_Z, _Y = (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
_BOX_FLIPS = (_flip([1, 0, 0]), _flip([0, 1, 0]), _flip([0, 0, 1]))
YCB_SYMMETRIES = {
    "002_master_chef_can": Symmetry(axis=_Z),
    "003_cracker_box": Symmetry(discrete=_BOX_FLIPS),
    "004_sugar_box": Symmetry(discrete=_BOX_FLIPS),
    "005_tomato_soup_can": Symmetry(axis=_Z),
    "007_tuna_fish_can": Symmetry(axis=_Z),
    "008_pudding_box": Symmetry(discrete=_BOX_FLIPS),
    "009_gelatin_box": Symmetry(discrete=_BOX_FLIPS),
    "024_bowl": Symmetry(axis=_Z, adds=True),
    "025_mug": Symmetry(axis=_Z, feature=(1.0, 0.0, 0.0)),
    "036_wood_block": Symmetry(discrete=_BOX_FLIPS, adds=True),
    "040_large_marker": Symmetry(axis=_Y),
    "051_large_clamp": Symmetry(discrete=(_flip([0, 1, 0]),), adds=True),
    "052_extra_large_clamp": Symmetry(discrete=(_flip([0, 1, 0]),), adds=True),
    "061_foam_brick": Symmetry(discrete=_BOX_FLIPS, adds=True),
}


def symmetry_for(name: str) -> Symmetry:
    if name in BUILTIN_SYMMETRIES:
        return BUILTIN_SYMMETRIES[name]
    return YCB_SYMMETRIES.get(name, Symmetry(adds=name in POSECNN_SYMMETRIC))


def feature_direction(points: np.ndarray, axis: np.ndarray) -> tuple[float, float, float]:
    """Direction (normal to the axis) of the points farthest from it: the mug's handle."""
    radial = points - np.outer(points @ axis, axis)
    far = radial[np.argsort(np.linalg.norm(radial, axis=1))[-50:]].mean(axis=0)
    far /= np.linalg.norm(far)
    return tuple(float(v) for v in far)


def color_for(name: str) -> tuple[int, int, int]:
    rng = np.random.default_rng(zlib.crc32(name.encode()))  # stable across runs, unlike hash()
    return tuple(int(v) for v in rng.integers(60, 230, 3))


MESH_FILES = ("textured_simple.obj", "textured.obj", "*.ply", "*.obj")  # a model folder's mesh, first match


def _mesh_file(folder: Path) -> Path | None:
    for pattern in MESH_FILES:
        hits = sorted(folder.glob(pattern))
        if hits:
            return hits[0]
    return None


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """A PLY or OBJ mesh (metres), read with trimesh; a ModelError naming the file otherwise."""
    try:
        loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as exc:
        raise ModelError(f"{path}: cannot read mesh ({str(exc)[:120]})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise ModelError(f"{path}: no mesh in the file")
    if not np.all(np.isfinite(loaded.vertices)) or np.abs(loaded.vertices).max() > 1e3:
        raise ModelError(
            f"{path}: vertices must be finite coordinates in metres (a model in millimetres? BOP models are read by workbench.datasets.bop.dataset)"
        )
    return loaded


def model_points(mesh: trimesh.Trimesh, count: int = N_MODEL_POINTS) -> np.ndarray:
    """The metric point set of a mesh: points sampled evenly on its surface (a point cloud's own vertices)."""
    if len(mesh.faces) == 0:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        return v[:: max(1, len(v) // count)]
    return sample_points(mesh, count)


def load_model_folder(folder: Path, name: str | None = None, load_mesh: bool = True) -> ObjectModel:
    """One model folder: points.xyz (YCB-Video's metric point set) and/or a mesh (textured_simple.obj,
    or any PLY / OBJ in it); without points.xyz the points are sampled on the mesh."""
    folder = Path(folder)
    name = name or folder.name
    pts_file = folder / "points.xyz"
    mesh_file = _mesh_file(folder)
    if not pts_file.is_file() and mesh_file is None:
        raise ModelError(f"{folder}: no model: neither points.xyz nor a mesh ({', '.join(MESH_FILES)})")
    mesh = None
    if mesh_file is not None and (load_mesh or not pts_file.is_file()):
        mesh = load_mesh_file(mesh_file)
    if pts_file.is_file():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # an empty file: reported below
                pts = np.loadtxt(pts_file, dtype=np.float64, ndmin=2)
        except Exception as exc:
            raise ModelError(f"{pts_file}: cannot read model points ({str(exc)[:120]})") from None
        if pts.shape[0] == 0 or pts.shape[1] < 3 or not np.all(np.isfinite(pts[:, :3])) or np.abs(pts[:, :3]).max() > 1e3:
            raise ModelError(
                f"{pts_file}: model points must be rows of 3 finite coordinates in metres (empty, NaN, too few columns or absurd values)"
            )
        pts = pts[:, :3]
    else:
        pts = model_points(mesh)
    if mesh is not None and len(mesh.faces) == 0:
        mesh = None  # a point cloud: no surface to render
    return model_of(name, pts, mesh if load_mesh else None)


def model_of(name: str, points: np.ndarray, mesh: trimesh.Trimesh | None = None) -> ObjectModel:
    """An object model with its symmetry (from its name) and colour; `mesh` None: points only."""
    sym = symmetry_for(name)
    if sym.feature is not None and sym.axis is not None:
        sym = dataclasses.replace(sym, feature=feature_direction(points, np.asarray(sym.axis)))
    return ObjectModel(name, points, mesh, diameter_of(points), sym, BUILTIN_COLORS.get(name) or color_for(name))


def model_folder_names(models_dir: Path) -> list[str]:
    """The model folders in `models_dir` (each with points.xyz or a PLY / OBJ mesh), by name."""
    return sorted(p.name for p in Path(models_dir).iterdir() if p.is_dir() and ((p / "points.xyz").is_file() or _mesh_file(p)))


def load_models(models_dir: Path, names: list[str] | None = None, load_mesh: bool = True) -> dict[str, ObjectModel]:
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise ModelError(f"{models_dir}: models folder does not exist")
    names = names if names is not None else model_folder_names(models_dir)
    if not names:
        raise ModelError(f"{models_dir}: no model folders (with points.xyz or a PLY / OBJ mesh)")
    return {n: load_model_folder(models_dir / n, n, load_mesh) for n in names}


def _axis_rotations() -> list[np.ndarray]:
    """The 24 rotations that map the coordinate axes onto each other (identity first)."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    out.sort(key=lambda R: -np.trace(R))
    return out


def model_offset(trained: np.ndarray, model: np.ndarray, diameter: float, iterations: int = 40) -> tuple[np.ndarray, float] | None:
    """The rigid offset T (4x4) that takes a dataset's model frame to the frame a network was
    trained in (x_trained = T x_model), and how well it fits: the mean distance (in diameters)
    from the trained points, moved, to the model's points. Found by ICP of the trained points
    onto the model from the 24 axis-aligned starts. Another dataset's copy of the same mesh (BOP's
    ycbv models are YCB-Video's, re-centred, in mm) fits to 1-2 % of its diameter with a sparse
    model (points.xyz), better with points sampled densely on its mesh; None where nothing fits
    within 1 % plus 1.5 x the model's own point spacing, or the sizes differ (another object)."""
    from scipy.spatial import cKDTree

    if abs(diameter_of(model) / diameter - 1) > 0.05:
        return None
    tree = cKDTree(model)
    # how well a right fit can do is set by how densely the model is sampled (points.xyz: 2,620
    # points, ~1-2 % of the diameter apart): the tolerance grows with the model's own spacing
    spacing = float(tree.query(model[:: max(1, len(model) // 2000)], k=2)[0][:, 1].mean() / diameter)
    tol = 0.01 + 1.5 * spacing
    src = trained[:: max(1, len(trained) // 600)]
    cs, cm = src.mean(axis=0), model.mean(axis=0)
    same = float(tree.query(src)[0].mean() / diameter)
    best = None
    starts = [(np.eye(3), np.zeros(3))] if same < tol else [(R0, cm - R0 @ cs) for R0 in _axis_rotations()]  # already aligned: only check it
    for R, t in starts:  # x_model = R x_trained + t
        for _ in range(iterations):
            moved = src @ R.T + t
            _, idx = tree.query(moved)
            tgt = model[idx]
            mu_s, mu_t = moved.mean(axis=0), tgt.mean(axis=0)
            U, _, Vt = np.linalg.svd((moved - mu_s).T @ (tgt - mu_t))
            D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
            dR = Vt.T @ D @ U.T
            R, t = dR @ R, dR @ (t - mu_s) + mu_t
        fit = float(tree.query(src @ R.T + t)[0].mean() / diameter)
        if best is None or fit < best[2] * 0.8:  # another start must fit clearly better than the identity's
            best = (R, t, fit)
        if best[2] < 0.005:
            break
    if best is None or best[2] > tol:
        return None
    R, t, fit = best
    turn = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if same <= 1.1 * fit or (same < tol and turn < 2 and np.linalg.norm(t) < 0.02 * diameter):
        return np.eye(4), same  # the same frame (ICP on a sparse model slides by a few mm): keep it exact
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ t
    return T, fit
