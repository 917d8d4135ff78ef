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
from workbench.core.records import MAX_TEXTURE_SIDE, Appearance, ObjectModel, Symmetry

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


def object_color(name: str) -> tuple[int, int, int]:
    """An object's colour in the recording and plots: a built-in shape's own, else one from its name."""
    return BUILTIN_COLORS.get(name) or color_for(name)


MESH_FILES = ("textured_simple.obj", "textured.obj", "*.ply", "*.obj", "*.glb", "*.gltf")  # a model folder's mesh, first match


def _mesh_file(folder: Path) -> Path | None:
    for pattern in MESH_FILES:
        hits = sorted(folder.glob(pattern))
        if hits:
            return hits[0]
    return None


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """A PLY, OBJ or glTF / GLB mesh (metres), read with trimesh; a ModelError naming the file otherwise."""
    return load_mesh_and_appearance(path)[0]


def load_mesh_and_appearance(path: Path, on_problem: str = "warn") -> tuple[trimesh.Trimesh, Appearance | None, str | None]:
    """A mesh file with what it looks like: (mesh, appearance or None, problem or None). An OBJ's
    MTL `map_Kd`, a glTF / GLB's base colour texture or a PLY's vertex colours give the appearance;
    a texture the file names but that is missing, unreadable or absurd is the problem (the mesh is
    then untextured), or a ModelError naming the file with `on_problem="error"`."""
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # trimesh warns of a missing map; texture_problem says it, naming the file
            loaded = _single_mesh(trimesh.load(path, process=False))
    except Exception as exc:
        raise ModelError(f"{path}: cannot read mesh ({str(exc)[:120]})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise ModelError(f"{path}: no mesh in the file")
    if not np.all(np.isfinite(loaded.vertices)) or np.abs(loaded.vertices).max() > 1e3:
        raise ModelError(
            f"{path}: vertices must be finite coordinates in metres (a model in millimetres? BOP models are read by workbench.datasets.bop.dataset)"
        )
    appearance, problem = appearance_of(loaded, path)
    if problem is not None and on_problem == "error":
        raise ModelError(problem)
    if isinstance(loaded.visual, trimesh.visual.texture.TextureVisuals):
        loaded.visual = trimesh.visual.ColorVisuals(loaded)  # the file's full-size map: the appearance holds its own, at most 2048²
    return loaded, appearance, problem


def _single_mesh(loaded):
    """A loaded file as one mesh: a scene of one untransformed geometry as that geometry itself
    (trimesh's to_mesh would deep-copy its texture twice: 1.2 of the 1.7 s of YCB-Video's five
    models), any other scene concatenated as trimesh does it."""
    if not isinstance(loaded, trimesh.Scene):
        return loaded
    if len(loaded.geometry) == 1 and len(loaded.graph.nodes_geometry) == 1:
        T, name = loaded.graph.get(loaded.graph.nodes_geometry[0])
        if np.allclose(T, np.eye(4)):
            return loaded.geometry[name]
    return loaded.to_mesh()


def _texture_files(path: Path) -> list[Path]:
    """The texture maps an OBJ's MTL files name (map_Kd), resolved beside the MTL, or a PLY's
    header names (`comment TextureFile`, BOP's models), resolved beside it."""
    if path.suffix.lower() == ".ply":
        try:
            with open(path, "rb") as f:
                head = f.read(4096).split(b"end_header")[0].decode("utf-8", "replace")
        except OSError:
            return []
        return [path.parent / ln.split("TextureFile", 1)[1].strip() for ln in head.splitlines() if "TextureFile" in ln]
    if path.suffix.lower() != ".obj":
        return []
    out = []
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            mtls = [line.split(None, 1)[1].strip() for line in f if line.startswith("mtllib ") and len(line.split(None, 1)) > 1]
    except OSError:
        return []
    for name in mtls:
        mtl = path.parent / name
        if not mtl.is_file():
            continue
        for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.strip().split()
            if parts and parts[0] == "map_Kd" and len(parts) > 1:
                out.append(mtl.parent / parts[-1])  # options (-s, -o ...) come before the file name
    return out


def texture_array(image, where: str) -> tuple[np.ndarray, bool]:
    """A texture map (PIL image or array) as (H, W, 3) uint8 at most MAX_TEXTURE_SIDE a side, and
    whether it was downsampled; ModelError naming `where` for an absurd one."""
    from PIL import Image

    if not isinstance(image, Image.Image):
        image = Image.fromarray(np.asarray(image))
    w, h = image.size
    if w < 2 or h < 2 or w > 32768 or h > 32768:
        raise ModelError(f"{where}: texture map of {w}x{h} pixels (absurd: expected 2-32768 a side)")
    factor = 1
    while max(w, h) // factor > MAX_TEXTURE_SIDE:
        factor *= 2
    try:
        if factor > 1:
            image = image.reduce(factor)  # box filter: what a mipmap level would hold
        arr = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except Exception as exc:  # a truncated or damaged file fails when its pixels are decoded
        raise ModelError(f"{where}: cannot read texture map ({type(exc).__name__}: {str(exc)[:100]})") from None
    return np.ascontiguousarray(arr), factor > 1


_downsampled_said: set[str] = set()


def appearance_of(mesh: trimesh.Trimesh, path: Path) -> tuple[Appearance | None, str | None]:
    """A loaded mesh's appearance (texture with UVs, or vertex colours), and the problem with a
    texture its file names (None where there is none)."""
    visual = mesh.visual
    named = _texture_files(path)
    missing = [f for f in named if not f.is_file()]
    if isinstance(visual, trimesh.visual.texture.TextureVisuals):
        material = visual.material
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)  # glTF's PBR material
        if missing:
            return None, f"{missing[0]}: texture map missing (named by {path.name}'s material); the model is rendered untextured"
        if image is None:
            if named:
                return None, f"{named[0]}: cannot read texture map (named by {path.name}'s material); the model is rendered untextured"
            return None, None
        uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float32)
        if uv is None or uv.shape != (len(mesh.vertices), 2) or not np.all(np.isfinite(uv)):
            return None, f"{path}: texture coordinates missing or not one finite pair per vertex; the model is rendered untextured"
        where = str(named[0]) if named else str(path)
        try:
            tex, reduced = texture_array(image, where)
        except ModelError as exc:
            return None, f"{exc}; the model is rendered untextured"
        if reduced and not _downsampled_said:  # said once a process: every YCB-Video map is 4096²
            _downsampled_said.add(where)
            logging.getLogger("workbench").info(
                "texture maps larger than %d² are downsampled on load (%s: %dx%d -> %dx%d)",
                MAX_TEXTURE_SIDE,
                where,
                *image.size,
                tex.shape[1],
                tex.shape[0],
            )
        return Appearance(texture=tex, uv=uv, source=where), None
    if missing:
        return None, f"{missing[0]}: texture map missing (named by {path.name}'s material); the model is rendered untextured"
    if isinstance(visual, trimesh.visual.color.ColorVisuals) and visual.kind == "vertex":
        vc = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
        if len(vc) == len(mesh.vertices):
            return Appearance(vertex_colors=np.ascontiguousarray(vc), source=str(path)), None
    return None, None


def mesh_with_appearance(model: ObjectModel) -> trimesh.Trimesh:
    """The model's mesh (a point cloud's hull where it has none) carrying its print as trimesh
    visuals, for writing: a texture map with its UVs, or vertex colours."""
    if model.mesh is None:
        return trimesh.PointCloud(model.points).convex_hull
    mesh = model.mesh.copy()
    look = model.appearance
    if look is not None and look.texture is not None and look.uv is not None:
        from PIL import Image

        mesh.visual = trimesh.visual.TextureVisuals(uv=np.asarray(look.uv, np.float64), image=Image.fromarray(look.texture))
    elif look is not None and look.vertex_colors is not None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.asarray(look.vertex_colors))
    return mesh


def write_model_folders(models: dict[str, ObjectModel], folder: Path) -> None:
    """Each model as folder/<name>/points.xyz and, where it has a mesh, textured_simple.obj with its
    print (the MTL and the map beside it, as trimesh writes them): what `load_models` reads back."""
    for name, model in models.items():
        d = Path(folder) / name
        d.mkdir(parents=True, exist_ok=True)
        np.savetxt(d / "points.xyz", model.points, fmt="%.6f")
        if model.mesh is not None:
            mesh_with_appearance(model).export(d / "textured_simple.obj")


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
    mesh, appearance, problem = None, None, None
    if mesh_file is not None and (load_mesh or not pts_file.is_file()):
        mesh, appearance, problem = load_mesh_and_appearance(mesh_file)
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
    if not load_mesh or mesh is None:
        return model_of(name, pts)
    return model_of(name, pts, mesh, appearance, problem)


def model_of(
    name: str, points: np.ndarray, mesh: trimesh.Trimesh | None = None, appearance: Appearance | None = None, problem: str | None = None
) -> ObjectModel:
    """An object model with its symmetry (from its name) and colour; `mesh` None: points only.
    `appearance`: its print (with the mesh); `problem`: why a texture it names is not used."""
    sym = symmetry_for(name)
    if sym.feature is not None and sym.axis is not None:
        sym = dataclasses.replace(sym, feature=feature_direction(points, np.asarray(sym.axis)))
    color = object_color(name)
    return ObjectModel(name, points, mesh, diameter_of(points), sym, color, appearance if mesh is not None else None, problem)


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
