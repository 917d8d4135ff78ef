"""Headless CPU rendering of RGB, metric depth and instance labels (moderngl, EGL, Mesa llvmpipe).

Chosen over pyrender (~7x slower here) and open3d's renderer (needs Vulkan, slow shader compile).
Needs the Mesa EGL libraries (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.core.records import Appearance, CameraIntrinsics

_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
out vec3 v_pos;
out float v_depth;
void main() {
    vec4 pc = model_view * vec4(in_pos, 1.0);
    v_normal = mat3(model_view) * in_normal;
    v_depth = pc.z;
    v_pos = pc.xyz;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
_FS = """
#version 330
uniform vec3 color;
uniform float label;
uniform vec3 light_dir;
uniform float ambient;
uniform float specular;  // strength of a Blinn-Phong highlight (0: matte)
uniform float shininess;
uniform bool textured;
uniform sampler2D tex;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
in vec3 v_pos;
in float v_depth;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
layout(location = 2) out float out_label;
void main() {
    vec3 n = normalize(v_normal);
    vec3 view = normalize(-v_pos);
    if (dot(n, view) < 0.0) n = -n;  // two-sided: open meshes still shade
    float lambert = abs(dot(n, light_dir));
    vec3 albedo = textured ? texture(tex, v_uv).rgb : v_color;
    vec3 lit = color * albedo * (ambient + (1.0 - ambient) * lambert);
    float spec = specular * pow(max(dot(n, normalize(light_dir + view)), 0.0), shininess);
    out_color = vec4(min(lit + vec3(spec), vec3(1.0)), 1.0);
    out_depth = v_depth;
    out_label = label;
}
"""


class RenderError(RuntimeError):
    pass


def _load_triton_first() -> None:
    """Mesa's llvmpipe and triton (pulled in by torch/torchvision) bundle different LLVMs:
    importing triton after an EGL context exists segfaults the process (torch 2.14.1, triton
    3.8, Mesa 22.3). Loaded first, both live side by side."""
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def face_corners(mesh) -> np.ndarray:
    """The mesh's triangles as corner points (3 per face, in face order): what the renderer draws
    and what per-vertex colours are given for."""
    return np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)].reshape(-1, 3)


def _projection(K: CameraIntrinsics, near: float, far: float) -> np.ndarray:
    # Straight from OpenCV camera coordinates (x right, y down, z forward) to clip space with
    # w = z. Image row v maps to NDC y = 2(v + 0.5)/h - 1, so the framebuffer's first row read
    # back (NDC y = -1) is image row 0; the +0.5 puts pixel centres at integer (u, v) as in OpenCV.
    w, h = K.width, K.height
    return np.array(
        [
            [2 * K.fx / w, 0, (2 * K.cx + 1) / w - 1, 0],
            [0, 2 * K.fy / h, (2 * K.cy + 1) / h - 1, 0],
            [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, 1, 0],
        ]
    )


class Renderer:
    """Renders a set of meshes (each with a world pose, colour and integer label) from a camera."""

    def __init__(self, intrinsics: CameraIntrinsics, near: float = 0.05, far: float = 100.0):
        _load_triton_first()
        try:
            import moderngl

            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:
            raise RenderError(
                f"cannot open a headless EGL context ({exc}); install the Mesa EGL libraries "
                "(Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
            ) from None
        self.K = intrinsics
        self.near, self.far = near, far
        self.prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        size = (intrinsics.width, intrinsics.height)
        self.fbo = self.ctx.framebuffer(
            color_attachments=[
                self.ctx.renderbuffer(size, 4),
                self.ctx.renderbuffer(size, 1, dtype="f4"),
                self.ctx.renderbuffer(size, 1, dtype="f4"),
            ],
            depth_attachment=self.ctx.depth_renderbuffer(size),
        )
        self.P = _projection(intrinsics, near, far)
        self._meshes: list[_Drawn] = []
        self._textures: dict[int, tuple[object, np.ndarray]] = {}  # id(texture array) -> (GL texture, the array, kept alive)
        self._buffers: dict[tuple, tuple] = {}  # (id(mesh), id(appearance)) -> (vertex buffer, mesh, appearance), kept across clear()

    def add_mesh(
        self,
        mesh,
        pose_w: np.ndarray,
        color: tuple[int, int, int],
        label: int,
        vertex_colors: np.ndarray | None = None,
        appearance: Appearance | None = None,
    ) -> None:
        """Add a static mesh (trimesh) at world pose `pose_w` (T_wo); label 0 is background.
        `appearance` (the model's print: a texture sampled per pixel, mipmapped, or vertex colours)
        wins over `vertex_colors` (3 per face, in face order, [0, 1]: a pattern on the mesh); both
        multiply `color`. A textured mesh's vertex buffer and texture are uploaded once and kept
        across `clear()` (training scenes stage the same models again and again)."""
        texture = None
        key = (id(mesh), id(appearance)) if appearance is not None and vertex_colors is None else None
        hit = self._buffers.get(key) if key is not None else None
        if hit is not None and hit[1] is mesh and hit[2] is appearance:
            vbo = hit[0]
        else:
            vbo = self.ctx.buffer(mesh_vertex_data(mesh, vertex_colors, appearance).tobytes())
            if key is not None:
                self._buffers[key] = (vbo, mesh, appearance)  # the objects kept alive, so their ids stay theirs
        if appearance is not None and appearance.texture is not None:
            texture = self._texture(appearance.texture)
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")])
        self._meshes.append(
            _Drawn(vao, np.asarray(pose_w, dtype=np.float64), tuple(c / 255.0 for c in color), int(label), vbo, texture, key is not None)
        )

    def _texture(self, image: np.ndarray):
        """The GL texture of an (H, W, 3) uint8 map (row 0 its top), mipmapped; uploaded once."""
        hit = self._textures.get(id(image))
        if hit is not None and hit[1] is image:
            return hit[0]
        import moderngl

        h, w = image.shape[:2]
        # GL's first row is v = 0, the map's bottom row (OBJ's and trimesh's UV convention)
        tex = self.ctx.texture((w, h), 3, np.ascontiguousarray(image[::-1]).tobytes(), alignment=1)
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = True
        self._textures[id(image)] = (tex, image)
        return tex

    def clear(self) -> None:
        """Drop every mesh (the context, framebuffer, textures and textured models' buffers stay:
        cheaper than a new Renderer per scene)."""
        for d in self._meshes:
            d.vao.release()
            if not d.kept:
                d.vbo.release()
        self._meshes.clear()

    def render(
        self,
        T_wc: np.ndarray,
        background: tuple[int, int, int] = (235, 235, 235),
        light_dir_c: np.ndarray = np.array([0.3, 0.5, 1.0]),
        ambient: float = 0.35,
        specular: float = 0.0,
        shininess: float = 32.0,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8, depth (H, W) float32 metres (0 = none), label (H, W) uint16.
        `specular` > 0 adds a highlight of that strength (`shininess`: how tight) on every mesh."""
        T_cw = np.linalg.inv(T_wc)
        self.fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        self.fbo.clear(*(c / 255.0 for c in background), 1.0, depth=1.0)
        # clear() fills every attachment with the colour: depth and label are masked by zbuf below.
        ld = np.asarray(light_dir_c, dtype=np.float64)
        self.prog["light_dir"].value = tuple(-(ld / np.linalg.norm(ld)))
        self.prog["ambient"].value = float(ambient)
        self.prog["specular"].value = float(specular)
        self.prog["shininess"].value = float(shininess)
        self.prog["tex"].value = 0
        for d in self._meshes:
            mv = T_cw @ d.pose
            self.prog["model_view"].write(mv.T.astype("f4").tobytes())
            self.prog["mvp"].write((self.P @ mv).T.astype("f4").tobytes())
            self.prog["color"].value = d.color
            self.prog["label"].value = float(d.label)
            self.prog["textured"].value = d.texture is not None
            if d.texture is not None:
                d.texture.use(location=0)
            d.vao.render()
        w, h = self.K.width, self.K.height
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0), dtype=np.uint8).reshape(h, w, 3)
        depth = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="f4"), dtype=np.float32).reshape(h, w)
        label = np.frombuffer(self.fbo.read(components=1, attachment=2, dtype="f4"), dtype=np.float32).reshape(h, w)
        zbuf = np.frombuffer(self.fbo.read(components=1, attachment=-1, dtype="f4"), dtype=np.float32).reshape(h, w)
        hit = zbuf < 1.0
        depth = np.where(hit, depth, 0.0).astype(np.float32)
        label = np.where(hit, np.rint(label), 0).astype(np.uint16)
        return rgb.copy(), depth, label

    def release(self) -> None:
        self.ctx.release()


@dataclass
class _Drawn:
    """A mesh in the renderer: its vertex array and buffer, pose, colour, label and texture."""

    vao: object
    pose: np.ndarray
    color: tuple
    label: int
    vbo: object
    texture: object | None
    kept: bool  # its buffer is cached across clear()


def mesh_vertex_data(mesh, vertex_colors: np.ndarray | None = None, appearance: Appearance | None = None) -> np.ndarray:
    """The renderer's vertex buffer of a mesh: per face corner position, face normal, colour and UV
    (N*3, 11) float32. `appearance` gives the UVs (texture) or the colours (vertex colours); else
    `vertex_colors` (per corner, [0, 1]) or white."""
    faces = np.asarray(mesh.faces)
    tri = face_corners(mesh).astype(np.float32)
    nrm = np.repeat(np.asarray(mesh.face_normals, dtype=np.float32), 3, axis=0)
    uv = np.zeros((len(tri), 2), np.float32)
    if appearance is not None and appearance.texture is not None and appearance.uv is not None:
        uv = np.asarray(appearance.uv, np.float32)[faces].reshape(-1, 2)
        col = np.ones_like(tri)
    elif appearance is not None and appearance.vertex_colors is not None:
        col = (np.asarray(appearance.vertex_colors, np.float32)[faces].reshape(-1, 3)) / 255.0
    elif vertex_colors is not None:
        col = np.asarray(vertex_colors, dtype=np.float32).reshape(-1, 3)
    else:
        col = np.ones_like(tri)
    return np.hstack([tri, nrm, col, uv]).astype("f4")


# --- what a real camera and real objects add to a perfect render (training scenes, semi-real sequences) ---


def _hsv_colors(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random colours in [0, 1], spread in hue, saturation and value (greys and darks included)."""
    import colorsys

    out = []
    for _ in range(n):
        h, s, v = rng.uniform(), rng.uniform(0, 1) ** 0.7, rng.uniform(0.15, 1.0)
        out.append(colorsys.hsv_to_rgb(h, s, v))
    return np.asarray(out)


def pattern_colors(rng: np.random.Generator, points: np.ndarray, scale: float) -> np.ndarray:
    """Per-point colours (M, 3) in [0, 1]: 2-4 random colours in smooth patches over the object's
    frame (random plane waves), or one flat colour."""
    k = int(rng.integers(1, 5))
    palette = _hsv_colors(rng, k)
    if k == 1:
        return np.broadcast_to(palette[0], points.shape).copy()
    field = np.zeros((len(points), k))
    for j in range(k):
        for _ in range(3):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            freq = rng.uniform(1.0, 8.0) / scale
            field[:, j] += np.sin(points @ d * 2 * np.pi * freq + rng.uniform(0, 2 * np.pi))
    sharp = rng.uniform(2.0, 12.0)
    w = np.exp(sharp * (field - field.max(axis=1, keepdims=True)))
    w /= w.sum(axis=1, keepdims=True)
    return w @ palette


def smooth_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random background (H, W, 3) uint8: upscaled coloured noise at a random scale, with stripes or blobs."""
    import cv2

    cells = int(rng.integers(2, 40))
    small = rng.uniform(0, 255, (cells, max(2, int(cells * w / h)), 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC if rng.uniform() < 0.5 else cv2.INTER_NEAREST)
    if rng.uniform() < 0.5:
        fine = cv2.resize(rng.uniform(-60, 60, (h // 4, w // 4, 3)).astype(np.float32), (w, h))
        img = img + fine
    return np.clip(img, 0, 255).astype(np.uint8)


def sensor_depth(depth: np.ndarray, rng: np.random.Generator, K: CameraIntrinsics) -> np.ndarray:
    """A structured-light camera's view of a perfect depth image (metres, 0 = none)."""
    import cv2

    d = depth.astype(np.float32).copy()
    valid = d > 0
    # lateral jitter: the depth map is a few tenths of a pixel off the colour image
    h, w = d.shape
    if rng.uniform() < 0.7:
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        amp = rng.uniform(0.2, 1.0)
        nx = cv2.resize(rng.normal(0, amp, (h // 16, w // 16)).astype(np.float32), (w, h))
        ny = cv2.resize(rng.normal(0, amp, (h // 16, w // 16)).astype(np.float32), (w, h))
        d = cv2.remap(d, gx + nx, gy + ny, interpolation=cv2.INTER_NEAREST)
        valid = d > 0
    # projector shadow: pixels beside a depth step, on the baseline's side, see no pattern
    step = rng.uniform(0.01, 0.04)
    shift = int(rng.integers(1, 7))
    near_left = np.zeros_like(valid)
    for s in range(1, shift + 1):
        left = np.zeros_like(d)
        left[:, s:] = d[:, :-s]
        near_left |= (left > 0) & (d - left > step)
    d[near_left] = 0
    # edges: invalid on a random-width band around discontinuities
    gy_, gx_ = np.gradient(d)
    edge = (np.abs(gx_) + np.abs(gy_)) > rng.uniform(0.01, 0.05)
    if rng.uniform() < 0.8:
        k = int(rng.integers(1, 4))
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        d[edge & (rng.uniform(size=d.shape) < rng.uniform(0.3, 1.0))] = 0
    # axial noise (Nguyen et al. 2012 for the Kinect: 1.2 mm + 1.9 mm (z - 0.4)^2) and quantisation
    z = d[d > 0]
    sigma = (0.0012 + 0.0019 * (z - 0.4) ** 2) * rng.uniform(0.5, 2.5)
    z = z + rng.normal(size=z.shape).astype(np.float32) * sigma
    q = 2.85e-3 * z**2 * rng.uniform(0.3, 1.0)  # disparity steps grow with z^2
    d[d > 0] = np.round(z / q) * q
    # holes: random blobs of no reading
    for _ in range(int(rng.integers(0, 8))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(2, 30)), int(rng.integers(2, 30)))
        hole = np.zeros((h, w), np.uint8)
        cv2.ellipse(hole, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        d[hole > 0] = 0
    # sparse dropout
    d[rng.uniform(size=d.shape) < rng.uniform(0, 0.02)] = 0
    return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
