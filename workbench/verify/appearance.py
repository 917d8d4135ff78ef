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
    p = np.einsum("nij,mj->nmi", P[:, :3, :3], surface.points) + P[:, None, :3, 3]  # (N, M, 3)
    n = np.einsum("nij,mj->nmi", P[:, :3, :3], surface.normals)
    z = p[..., 2]
    ok = (z > 1e-3) & (np.einsum("nmi,nmi->nm", n, p) < 0)  # in front, facing the camera
    zs = np.where(ok, z, 1.0)
    u = K.fx * p[..., 0] / zs + K.cx
    v = K.fy * p[..., 1] / zs + K.cy
    ui, vi = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ok &= (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    # the model's own front surface: nearest in its cell, per pose (cells offset by pose)
    cw = W // check.cell_px + 1
    cells = cw * (H // check.cell_px + 1)
    cell = np.where(ok, (vi // check.cell_px) * cw + ui // check.cell_px, 0) + np.arange(N)[:, None] * cells
    front = np.full(N * cells, np.inf)
    np.minimum.at(front, cell[ok], z[ok])
    tol = check.tol_m + check.tol_rel * z
    ok &= z <= front[cell] + tol
    if depth is not None:  # hidden behind something nearer in the real depth: not this object's pixel
        d = depth[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]
        ok &= ~((d > 0) & (d < z - tol))
    scores = np.full(N, np.nan)
    counts = ok.sum(axis=1)
    img = np.asarray(rgb, np.float64)
    for j in np.flatnonzero(counts >= MIN_POINTS):
        m = ok[j]
        scores[j] = ncc(surface.colours[m], img[vi[j, m], ui[j, m]])
    return scores, counts


def twin_transforms(model: ObjectModel, about_axis: int = 8) -> np.ndarray:
    """The model's look-alike poses as (K, 4, 4) object-frame transforms, identity first: its
    discrete symmetries (a box's flips) and `about_axis` turns about a continuous axis (a can's)."""
    from workbench.core.geometry import make_pose, rotation_about

    sym = model.symmetry
    out = [np.eye(4), *sym.discrete_transforms()]
    if sym.axis is not None:
        out += [make_pose(rotation_about(np.asarray(sym.axis, float), 2 * np.pi * k / about_axis), np.zeros(3)) for k in range(1, about_axis)]
    return np.stack(out)
