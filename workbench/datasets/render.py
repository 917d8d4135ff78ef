"""Headless CPU rendering of RGB, metric depth and instance labels (moderngl, EGL, Mesa llvmpipe).

Chosen over pyrender (~7x slower here) and open3d's renderer (needs Vulkan, slow shader compile).
Needs the Mesa EGL libraries (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri).
"""

from __future__ import annotations

import numpy as np

from workbench.records import CameraIntrinsics

_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
out float v_depth;
void main() {
    vec4 pc = model_view * vec4(in_pos, 1.0);
    v_normal = mat3(model_view) * in_normal;
    v_depth = pc.z;
    v_color = in_color;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
_FS = """
#version 330
uniform vec3 color;
uniform float label;
uniform vec3 light_dir;
uniform float ambient;
in vec3 v_normal;
in vec3 v_color;
in float v_depth;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
layout(location = 2) out float out_label;
void main() {
    vec3 n = normalize(v_normal);
    float lambert = abs(dot(n, light_dir));  // two-sided: open meshes still shade
    out_color = vec4(color * v_color * (ambient + (1.0 - ambient) * lambert), 1.0);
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
        self._meshes: list[tuple[object, np.ndarray, tuple, int, object]] = []

    def add_mesh(self, mesh, pose_w: np.ndarray, color: tuple[int, int, int], label: int, vertex_colors: np.ndarray | None = None) -> None:
        """Add a static mesh (trimesh) at world pose `pose_w` (T_wo); label 0 is background.
        `vertex_colors` (3 per face, in face order, [0, 1]) multiply `color`: a pattern on the mesh."""
        tri = np.asarray(mesh.vertices, dtype=np.float32)[np.asarray(mesh.faces)].reshape(-1, 3)
        nrm = np.repeat(np.asarray(mesh.face_normals, dtype=np.float32), 3, axis=0)
        col = np.ones_like(tri) if vertex_colors is None else np.asarray(vertex_colors, dtype=np.float32).reshape(-1, 3)
        data = np.hstack([tri, nrm, col]).astype("f4")
        vbo = self.ctx.buffer(data.tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f", "in_pos", "in_normal", "in_color")])
        self._meshes.append((vao, np.asarray(pose_w, dtype=np.float64), tuple(c / 255.0 for c in color), int(label), vbo))

    def clear(self) -> None:
        """Drop every mesh (the context and framebuffer stay: cheaper than a new Renderer per scene)."""
        for vao, *_, vbo in self._meshes:
            vao.release()
            vbo.release()
        self._meshes.clear()

    def render(
        self,
        T_wc: np.ndarray,
        background: tuple[int, int, int] = (235, 235, 235),
        light_dir_c: np.ndarray = np.array([0.3, 0.5, 1.0]),
        ambient: float = 0.35,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8, depth (H, W) float32 metres (0 = none), label (H, W) uint16."""
        T_cw = np.linalg.inv(T_wc)
        self.fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        self.fbo.clear(*(c / 255.0 for c in background), 1.0, depth=1.0)
        # clear() fills every attachment with the colour: depth and label are masked by zbuf below.
        ld = np.asarray(light_dir_c, dtype=np.float64)
        self.prog["light_dir"].value = tuple(-(ld / np.linalg.norm(ld)))
        self.prog["ambient"].value = float(ambient)
        for vao, T_wo, color, label, _ in self._meshes:
            mv = T_cw @ T_wo
            self.prog["model_view"].write(mv.T.astype("f4").tobytes())
            self.prog["mvp"].write((self.P @ mv).T.astype("f4").tobytes())
            self.prog["color"].value = color
            self.prog["label"].value = float(label)
            vao.render()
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
