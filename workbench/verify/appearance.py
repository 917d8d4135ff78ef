"""How well a hypothesis's print agrees with the image: the appearance half of the check.

Each model with an appearance (`ObjectModel.appearance`) is sampled once on its surface with the
print's colour at each sample (`coloured_surface`). A hypothesis is scored by projecting the
samples that face the camera into the frame, keeping those on the model's own front surface (a
z-buffer on small cells) and not hidden behind something nearer in the real depth, and correlating
their colours with the image's there (`masked_ncc`'s normalised cross-correlation, per channel: a
gain, an offset or a white balance off the render's cancels, the print's layout does not).

What it cannot tell: a shape-identical twin whose print is the same (a plain can turned about its
axis); a frame without colour, or a model without a print (the score is NaN and says so).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.core.records import CameraIntrinsics, ObjectModel

MIN_POINTS = 30  # visible samples for a score; fewer: NaN


def masked_ncc(rendered: np.ndarray, image: np.ndarray, mask: np.ndarray, min_pixels: int = MIN_POINTS) -> float:
    """Normalised cross-correlation of two colour images over `mask`, per channel and averaged:
    each channel's gain and offset cancel, so a white balance, an exposure or a black level off
    the render's do not count, while the print's layout does. NaN where fewer than `min_pixels`
    pixels are in the mask or a channel is flat in both."""
    m = np.asarray(mask, bool)
    if m.sum() < min_pixels:
        return float("nan")
    return float(ncc(np.asarray(rendered, np.float64)[m], np.asarray(image, np.float64)[m]))


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Per-channel normalised cross-correlation of (M, C) colour samples, averaged over the
    channels that vary (NaN where none does)."""
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    ok = den > 1e-9
    return float(np.mean((a * b).sum(axis=0)[ok] / den[ok])) if ok.any() else float("nan")


@dataclass(frozen=True)
class ColouredSurface:
    """Samples of a model's surface with its print: points and outward normals (object frame,
    metres) and colours (M, 3) in [0, 255]."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray


def coloured_surface(model: ObjectModel, count: int = 2000, seed: int = 0) -> ColouredSurface | None:
    """`count` samples of the model's mesh with the colour of its texture (UVs interpolated) or
    vertex colours at each; None for a model without a mesh or an appearance."""
    import trimesh

    look, mesh = model.appearance, model.mesh
    if look is None or mesh is None:
        return None
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    faces = np.asarray(mesh.faces)[face]
    bary = trimesh.triangles.points_to_barycentric(np.asarray(mesh.vertices)[faces], pts)
    if look.texture is not None and look.uv is not None:
        uv = np.einsum("mk,mkj->mj", bary, np.asarray(look.uv, np.float64)[faces])
        h, w = look.texture.shape[:2]
        u = np.mod(uv[:, 0], 1.0) * (w - 1)
        v = (1.0 - np.mod(uv[:, 1], 1.0)) * (h - 1)  # v = 0 is the map's bottom row
        colours = look.texture[np.rint(v).astype(int), np.rint(u).astype(int)].astype(np.float64)
    else:
        colours = np.einsum("mk,mkj->mj", bary, np.asarray(look.vertex_colors, np.float64)[faces])
    normals = np.asarray(mesh.face_normals, np.float64)[face]
    return ColouredSurface(np.asarray(pts, np.float64), normals, colours)


@dataclass(frozen=True)
class AppearanceCheck:
    """What the appearance score counts."""

    cell_px: int = 2  # z-buffer cells: a sample is on the model's front surface if nearest in its cell
    tol_m: float = 0.01  # a real depth nearer than the model by more than tol_m + tol_rel * z hides the sample
    tol_rel: float = 0.02
    # a pose a few centimetres off puts its print a few pixels off: the image is also read shifted
    # by up to shift_steps x shift x the projected size in u and v, and the best agreement counts
    shift: float = 0.0
    shift_steps: int = 1


def appearance_scores(
    surface: ColouredSurface,
    poses: np.ndarray,
    rgb: np.ndarray,
    depth: np.ndarray | None,
    K: CameraIntrinsics,
    check: AppearanceCheck = AppearanceCheck(),
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) NCC of each pose's visible print with the image (NaN where fewer than MIN_POINTS samples
    are visible), and (N,) how many samples were compared. poses (N, 4, 4) camera->object;
    rgb (H, W, 3); depth (H, W) metres, 0 = none, or None (no occlusion test)."""
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    N = len(P)
    H, W = rgb.shape[:2]
    R, t = P[:, :3, :3], P[:, :3, 3]
    p = np.matmul(surface.points[None], R.transpose(0, 2, 1)) + t[:, None]  # (N, M, 3); matmul, not einsum: 10x here
    # facing the camera: n . p < 0, in the object frame n . x + n . (R^T t)
    facing = (surface.normals * surface.points).sum(axis=1)[None] + np.einsum("nji,nj->ni", R, t) @ surface.normals.T
    z = p[..., 2]
    ok = (z > 1e-3) & (facing < 0)
    zs = np.where(ok, z, 1.0)
    u = K.fx * p[..., 0] / zs + K.cx
    v = K.fy * p[..., 1] / zs + K.cy
    ui, vi = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ok &= (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    ui, vi = np.where(ok, ui, 0), np.where(ok, vi, 0)
    # the model's own front surface: nearest in its cell, per pose (only the cells in use are kept)
    cw = W // check.cell_px + 1
    cells = cw * (H // check.cell_px + 1)
    key = (vi // check.cell_px) * cw + ui // check.cell_px + np.arange(N)[:, None] * cells
    used, inv = np.unique(key[ok], return_inverse=True)
    front = np.full(len(used), np.inf)
    np.minimum.at(front, inv, z[ok])
    tol = check.tol_m + check.tol_rel * z
    near = np.full(z.shape, np.inf)
    near[ok] = front[inv]
    ok &= z <= near + tol
    if depth is not None:  # hidden behind something nearer in the real depth: not this object's pixel
        d = depth[vi, ui]
        ok &= ~((d > 0) & (d < z - tol))
    counts = ok.sum(axis=1)
    img = np.asarray(rgb)
    if check.shift <= 0:
        return _masked_ncc_rows(surface.colours, img[vi, ui].astype(np.float64), ok, counts), counts
    w = ok.astype(np.float64)
    span = np.sqrt(np.maximum(((u - (w * u).sum(1, keepdims=True) / np.maximum(counts, 1)[:, None]) ** 2 * w).sum(1), 0) / np.maximum(counts, 1))
    step = np.maximum(1.0, check.shift * 4 * span)[:, None]  # 4 sigma of u ~ the projected width
    best = np.full(N, -np.inf)
    k = check.shift_steps
    for a in range(-k, k + 1):
        for b in range(-k, k + 1):
            us = np.clip(ui + np.rint(a * step).astype(np.int64), 0, W - 1)
            vs = np.clip(vi + np.rint(b * step).astype(np.int64), 0, H - 1)
            best = np.fmax(best, _masked_ncc_rows(surface.colours, img[vs, us].astype(np.float64), ok, counts))
    return np.where(np.isfinite(best), best, np.nan), counts


def _masked_ncc_rows(a: np.ndarray, b: np.ndarray, ok: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """`ncc` of a (M, C) against each row of b (N, M, C) over each row's mask ok (N, M), at once;
    NaN where fewer than MIN_POINTS samples are in the mask or no channel varies."""
    w = ok.astype(np.float64)[..., None]
    c = np.maximum(counts, 1)[:, None]
    ma = (w * a[None]).sum(axis=1) / c  # (N, C)
    mb = (w * b).sum(axis=1) / c
    da = (a[None] - ma[:, None]) * w
    db = (b - mb[:, None]) * w
    num = (da * db).sum(axis=1)
    den = np.sqrt((da * da).sum(axis=1) * (db * db).sum(axis=1))
    good = den > 1e-9
    per = np.where(good, num / np.where(good, den, 1.0), 0.0)
    n_good = good.sum(axis=1)
    out = np.where(n_good > 0, per.sum(axis=1) / np.maximum(n_good, 1), np.nan)
    return np.where(counts >= MIN_POINTS, out, np.nan)


def twin_transforms(model: ObjectModel, about_axis: int = 8) -> np.ndarray:
    """The model's look-alike poses as (K, 4, 4) object-frame transforms, identity first: its
    discrete symmetries (a box's flips) and `about_axis` turns about a continuous axis (a can's)."""
    from workbench.core.geometry import make_pose, rotation_about

    sym = model.symmetry
    out = [np.eye(4), *sym.discrete_transforms()]
    if sym.axis is not None:
        out += [make_pose(rotation_about(np.asarray(sym.axis, float), 2 * np.pi * k / about_axis), np.zeros(3)) for k in range(1, about_axis)]
    return np.stack(out)


TWIN_MARGIN = 0.05  # NCC by which a twin must beat the hypothesis to replace it; below: ambiguous (fitted on renders, benchmarks/README)


@dataclass(frozen=True)
class TwinChoice:
    """Each hypothesis's look-alike twin that its print agrees with best.

    twin (N,): the index into the twins chosen (0: the hypothesis as given); poses (N, 4, 4) the
    chosen poses; scores (N,) their appearance scores; margins (N,) the best twin's score less the
    runner-up's (NaN where fewer than two are scored): below the margin the print does not tell
    the twins apart, and the hypothesis is kept as given."""

    twin: np.ndarray
    poses: np.ndarray
    scores: np.ndarray
    margins: np.ndarray


def choose_twins(
    surface: ColouredSurface,
    poses: np.ndarray,
    twins: np.ndarray,
    rgb: np.ndarray,
    depth: np.ndarray | None,
    K: CameraIntrinsics,
    margin: float = TWIN_MARGIN,
    check: AppearanceCheck = AppearanceCheck(),
) -> TwinChoice:
    """Every hypothesis (poses (N, 4, 4)) and its twins (twins (T, 4, 4) object-frame transforms,
    identity first: `twin_transforms`) scored at once; a twin replaces its hypothesis where it
    scores more than `margin` above it."""
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    N, T = len(P), len(twins)
    s = appearance_scores(surface, (P[:, None] @ np.asarray(twins)[None]).reshape(-1, 4, 4), rgb, depth, K, check)[0].reshape(N, T)
    chosen = twin_rule(s, margin)
    filled = np.where(np.isfinite(s), s, -np.inf)
    top2 = np.sort(filled, axis=1)[:, -2:] if T > 1 else np.full((N, 2), -np.inf)
    margins = np.full(N, np.nan)
    two = np.isfinite(top2[:, 0])
    margins[two] = top2[two, 1] - top2[two, 0]
    return TwinChoice(chosen, P @ np.asarray(twins)[chosen], s[np.arange(N), chosen], margins)


def twin_rule(scores: np.ndarray, margin: float) -> np.ndarray:
    """Which twin each hypothesis becomes, from its twins' scores (..., T), identity first: the
    best-scoring one where it beats the hypothesis's own (finite) score by more than `margin`,
    else 0. The run's stage (`choose_twins`) and the calibration's fit share it."""
    filled = np.where(np.isfinite(scores), scores, -np.inf)
    k = filled.argmax(axis=-1)
    top = np.take_along_axis(filled, k[..., None], -1)[..., 0]
    own = scores[..., 0]
    return np.where((k != 0) & np.isfinite(own) & (top - own > margin), k, 0)
