"""Random RGB-D training scenes of any set of object meshes (YCB-Video, BOP, a folder of PLY / OBJ).

Only the meshes are used: no real image, pose or depth statistic of any dataset enters a render,
so every real frame stays a measurement. What a render randomises, and why:
- a table plane with 3-7 of the objects on it, standing, lying or tumbled (poses over the whole
  view sphere), a few untextured distractor boxes and cylinders: clutter and occlusion;
- the camera on a hemisphere around the table, 0.4-1.5 m away (YCB-Video's range), looking at a
  jittered point;
- colours: a model with a texture map or vertex colours is rendered with its print (sampled per
  pixel, mipmapped), so the network can learn which side of a box it sees; a model without one
  gets a random procedural pattern per scene (smooth patches in its own frame), so it reads shape
  and depth, not one colour it could not know;
- lighting (direction, ambient, a specular highlight of random strength), background (a random
  smooth texture), and what a camera does to colour: brightness, contrast, gamma, saturation,
  hue, white balance, blur and noise, so the print is learned, not one lighting of it;
- depth like a structured-light camera (YCB-Video's Asus Xtion): axial noise growing with z^2,
  disparity quantisation, a shadow band beside depth edges (projector baseline), invalid pixels on
  edges, random holes and dropouts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
import trimesh

from workbench.core.geometry import look_at, make_pose
from workbench.core.objects import ModelError
from workbench.core.records import CameraIntrinsics, ObjectModel
from workbench.datasets.base import whole_box
from workbench.datasets.render import face_corners, pattern_colors, sensor_depth, smooth_texture
from workbench.frontends.mhpe.sample import Sample

# YCB-Video's camera: what the shipped YCB-Video model is trained for.
YCB_CAMERA = CameraIntrinsics(1066.778, 1067.487, 312.9869, 241.3109, 640, 480)


@dataclass(frozen=True)
class SceneConfig:
    objects: tuple[int, int] = (3, 7)  # objects per scene (fewer where the set is smaller)
    distance: tuple[float, float] = (0.4, 1.5)  # camera to the look-at point, metres
    elevation_deg: tuple[float, float] = (8.0, 85.0)
    table_radius: float = 0.3  # objects are placed within this disc
    p_lying: float = 0.35  # an object lies on a random side
    p_tumbled: float = 0.2  # an object has a uniformly random rotation (rests on others / floats)
    distractors: tuple[int, int] = (0, 4)
    min_pixels: int = 250  # visible pixels for an object to get a box
    views_per_scene: int = 8
    visible_box_rate: float = 0.3  # boxes of the visible part (BOP's bbox_visib) instead of the whole object's


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _distractor(rng: np.random.Generator, scale: float) -> trimesh.Trimesh:
    s = rng.uniform(0.3, 1.2, 3) * scale
    if rng.uniform() < 0.5:
        return trimesh.creation.box(extents=s)
    return trimesh.creation.cylinder(radius=s[0] / 2, height=s[2], sections=24)


class MeshScenes:
    """Endless, seeded stream of random RGB-D views of random scenes of `models` (Samples)."""

    def __init__(
        self,
        models: dict[str, ObjectModel],
        classes: list[str] | None = None,
        seed: int = 0,
        intrinsics: CameraIntrinsics = YCB_CAMERA,
        config: SceneConfig = SceneConfig(),
    ):
        self.models = models
        self.classes = list(classes or models)
        missing = [c for c in self.classes if models[c].mesh is None]
        if missing:
            raise ModelError(f"no mesh to render for {', '.join(missing[:5])}: training renders need PLY / OBJ meshes, not point sets")
        self.seed, self.intrinsics, self.cfg = seed, intrinsics, config
        # distances and the table are for objects up to ~0.3 m across (YCB-Video's); larger ones
        # (the built-in scene's x5 shapes) push the camera and the objects apart in proportion
        self.scale = max(1.0, float(np.median([models[c].diameter for c in self.classes])) / 0.3)
        self.views_per_scene = config.views_per_scene
        self._renderer = None
        self._points = {c: np.unique(np.asarray(models[c].mesh.vertices, np.float64), axis=0) for c in self.classes}
        self._corners = {c: face_corners(models[c].mesh) for c in self.classes}
        self.textured = any(models[c].appearance is not None for c in self.classes)

    def renderer(self):
        if self._renderer is None:
            from workbench.datasets.render import Renderer

            self._renderer = Renderer(self.intrinsics, near=0.05, far=20.0 * self.scale)
        return self._renderer

    def _layout(self, rng: np.random.Generator):
        """Object poses on the table (z-up world, table at z = 0): list of (class, T_wo)."""
        cfg = self.cfg
        lo, hi = cfg.objects
        k = int(rng.integers(min(lo, len(self.classes)), min(hi, len(self.classes)) + 1))
        chosen = rng.choice(len(self.classes), k, replace=False)
        placed, out = [], []
        for ci in chosen:
            name = self.classes[ci]
            m = self.models[name]
            u = rng.uniform()
            if u < cfg.p_tumbled:
                R = _random_rotation(rng)
            elif u < cfg.p_tumbled + cfg.p_lying:
                axis = [np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])][int(rng.integers(2))]
                R = _rot_z(rng.uniform(0, 2 * np.pi)) @ axis @ (np.diag([1, 1, 1.0]) if rng.uniform() < 0.5 else np.diag([1, -1, -1.0]))
            else:
                R = _rot_z(rng.uniform(0, 2 * np.pi)) @ (np.eye(3) if rng.uniform() < 0.85 else np.diag([1, -1, -1.0]))
            r = 0.5 * m.diameter
            for _ in range(20):  # rejection: objects may touch and hide each other, not intersect much
                xy = rng.uniform(-cfg.table_radius, cfg.table_radius, 2) * self.scale
                if all(np.linalg.norm(xy - p) > 0.6 * (r + q) for p, q in placed):
                    break
            placed.append((xy, r))
            zmin = (self._corners[name] @ R.T)[:, 2].min()
            lift = 0.0 if u >= cfg.p_tumbled else rng.uniform(0, 0.5 * m.diameter)
            out.append((name, make_pose(R, np.array([xy[0], xy[1], -zmin + lift]))))
        return out

    def samples(self, count: int, offset: int = 0) -> Iterator:
        """`count` Samples; the same (seed, offset) gives the same samples."""
        made, scene = 0, offset // self.views_per_scene
        r = self.renderer()
        while made < count:
            rng = np.random.default_rng([self.seed, scene, 11])  # one stream per scene: a scene's views follow from its index
            layout = self._layout(rng)
            self._stage(r, rng, layout)
            for _ in range(self.views_per_scene):
                sample = self._view(r, rng, layout)
                if sample is None:
                    continue
                yield sample
                made += 1
                if made >= count:
                    break
            scene += 1

    def _stage(self, r, rng: np.random.Generator, layout: list) -> None:
        """The scene into the renderer: a patterned table, random distractors, the objects."""
        r.clear()
        table = trimesh.creation.box(extents=(3.0 * self.scale, 3.0 * self.scale, 0.02))
        r.add_mesh(
            table,
            make_pose(np.eye(3), np.array([0, 0, -0.0101])),
            (255, 255, 255),
            0,
            vertex_colors=pattern_colors(rng, face_corners(table), 0.5 * self.scale),
        )
        for _ in range(int(rng.integers(*self.cfg.distractors) if self.cfg.distractors[1] > 0 else 0)):
            dm = _distractor(rng, 0.12 * self.scale)
            xy = rng.uniform(-1.6 * self.cfg.table_radius, 1.6 * self.cfg.table_radius, 2) * self.scale
            zmin = np.asarray(dm.vertices)[:, 2].min()
            r.add_mesh(
                dm,
                make_pose(_rot_z(rng.uniform(0, 6.3)), np.array([xy[0], xy[1], -zmin])),
                (255, 255, 255),
                0,
                vertex_colors=pattern_colors(rng, face_corners(dm), 0.1 * self.scale),
            )
        for label, (name, T_wo) in enumerate(layout, start=1):
            m = self.models[name]
            if m.appearance is not None:  # its print; the same draws of the stream as a pattern's, so untextured sets render as before
                pattern_colors(rng, self._corners[name][:1], m.diameter)
                r.add_mesh(m.mesh, T_wo, (255, 255, 255), label, appearance=m.appearance)
            else:
                r.add_mesh(m.mesh, T_wo, (255, 255, 255), label, vertex_colors=pattern_colors(rng, self._corners[name], m.diameter))

    def _view(self, r, rng: np.random.Generator, layout: list):
        """One random view of the staged scene as a Sample, or None where no object is seen well enough."""
        cfg, K = self.cfg, self.intrinsics
        dist = rng.uniform(*cfg.distance) * self.scale
        el = np.deg2rad(rng.uniform(*cfg.elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        target = np.array([*rng.uniform(-0.6, 0.6, 2) * cfg.table_radius, rng.uniform(0.0, 0.1)]) * self.scale
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        T_wc = look_at(eye, target)
        T_wc = T_wc @ make_pose(_rot_z(rng.normal(0, 0.15)), np.zeros(3))  # camera roll
        light = rng.normal(size=3) + np.array([0, 0, 1.5])
        ambient = float(rng.uniform(0.2, 0.7))
        if self.textured:  # highlights and a camera's colour: only where there is print to learn (untextured sets render as before)
            spec = float(rng.uniform(0.0, 0.4)) if rng.uniform() < 0.5 else 0.0
            rgb, depth, lab = r.render(T_wc, (0, 0, 0), light, ambient, specular=spec, shininess=float(rng.uniform(8, 64)))
            rgb = camera_colour(_photometric(rgb, lab, depth, rng), rng)
        else:
            rgb, depth, lab = r.render(T_wc, background=(0, 0, 0), light_dir_c=light, ambient=ambient)
            rgb = _photometric(rgb, lab, depth, rng)
        T_cw = np.linalg.inv(T_wc)
        boxes, cls, Rs, ts, names = [], [], [], [], []
        for label, (name, T_wo) in enumerate(layout, start=1):
            ys, xs = np.nonzero(lab == label)
            if len(xs) < cfg.min_pixels:
                continue
            T_co = T_cw @ T_wo
            x1, y1, x2, y2 = whole_box(K, self._points[name], T_co)
            if x2 - x1 < 8 or y2 - y1 < 8:
                continue
            if rng.uniform() < cfg.visible_box_rate:  # BOP readers give the visible box (bbox_visib): learn both
                x1, y1, x2, y2 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
            boxes.append([x1, y1, x2, y2])
            cls.append(self.classes.index(name))
            Rs.append(T_co[:3, :3])
            ts.append(T_co[:3, 3])
            names.append(name)
        if not boxes:
            return None
        d = sensor_depth(depth, rng, K)
        return Sample(
            rgb,
            np.asarray(boxes, np.float32),
            np.asarray(cls),
            np.asarray(Rs),
            np.asarray(ts),
            np.array([K.fx, K.fy, K.cx, K.cy], np.float32),
            names,
            d,
        )

    def release(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None


def _photometric(rgb: np.ndarray, label: np.ndarray, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Background texture where nothing was rendered, then sensor noise, blur and colour cast."""
    import cv2

    h, w = rgb.shape[:2]
    img = rgb.astype(np.float32)
    empty = depth <= 0
    if empty.any():
        img[empty] = smooth_texture(rng, h, w)[empty]
    img *= rng.uniform(0.8, 1.2, 3)[None, None]
    if rng.uniform() < 0.6:
        s = rng.uniform(0.3, 1.3)
        img = cv2.GaussianBlur(img, (0, 0), s)
    img += rng.normal(0, rng.uniform(1, 8), img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def camera_colour(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a camera's exposure and colour processing do to a render: brightness, contrast about
    the mean, gamma, saturation, a small hue turn and a white balance off neutral (each drawn per
    view, in ranges a real RGB-D camera's auto exposure and white balance span)."""
    import cv2

    img = rgb.astype(np.float32) / 255.0
    img = img * rng.uniform(0.7, 1.3)  # brightness
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean  # contrast
    img = np.clip(img, 0, 1) ** rng.uniform(0.75, 1.35)  # gamma
    hsv = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2HSV)  # H in degrees, S and V in [0, 1]
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 360.0  # hue: small, the print's colours are part of what is learned
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.3), 0, 1)  # saturation
    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    img = img * rng.uniform(0.85, 1.15, 3)[None, None]  # white balance
    return (np.clip(img, 0, 1) * 255.0 + 0.5).astype(np.uint8)
