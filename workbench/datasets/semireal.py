"""Semi-real sequences: a real YCB-Video camera trajectory with its real ORB-SLAM3 odometry, and
YCB-Video objects placed where that camera looks.

`../shared` carries trajectories and odometry for many videos but annotations for few; this
reader gives every such video a static scene: the centre is the point closest to all the
cameras' optical axes (the table-top the video circles), "up" is the cameras' mean up vector,
and the objects stand on that plane around the centre. Objects are detected wherever at least
half their model points project into the image (no images: back-end runs only).

With `render=True` every frame is rendered from the meshes (RGB-D at YCB-Video's camera, a table
plane, each object with its print (a textured model) or a fixed random colour pattern, the depth as a structured-light camera
sees it) and an object is detected where at least `min_pixels` of it are visible, with its whole
projected box (as YCB-Video's -box.txt): an image front end such as MHPE then feeds the back ends
along the real camera path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from workbench.core.geometry import inv, make_pose, rotation_about
from workbench.core.objects import load_models
from workbench.core.records import Detection, Frame, SkippedFrame
from workbench.datasets.base import DatasetDefaults, DatasetError, in_view_detection, whole_box
from workbench.datasets.synthetic import YCB_STAND_INS
from workbench.datasets.tum import read_tum
from workbench.datasets.ycbv import ORBSLAM3_NOISE, YCB_INTRINSICS


def scene_centre(poses: np.ndarray) -> np.ndarray:
    """Least-squares point closest to every camera's optical axis."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in poses:
        d = T[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ T[:3, 3]
    return np.linalg.solve(A, b)


class SemiRealDataset(DatasetDefaults):
    has_odometry = True

    def __init__(
        self,
        trajectory: Path,
        odometry: Path,
        models_dir: Path,
        seed: int = 0,
        objects: tuple[str, ...] = tuple(YCB_STAND_INS.values()),
        frames: int | None = None,
        spread: float = 0.18,
        min_in_view: float = 0.5,
        render: bool = False,
        min_pixels: int = 400,
    ):
        self.name = f"semireal/{Path(trajectory).stem}"
        self.stamps, self.poses = read_tum(Path(trajectory))
        _, self.odometry = read_tum(Path(odometry))
        if len(self.odometry) < len(self.poses):
            raise DatasetError(f"{odometry}: has {len(self.odometry)} poses for {len(self.poses)} frames")
        self._all_poses = self.poses  # the scene is placed from the whole video, whatever --frames keeps
        if frames is not None:
            self.stamps, self.poses = self.stamps[:frames], self.poses[:frames]
        self.intrinsics = YCB_INTRINSICS
        self.odometry_noise = ORBSLAM3_NOISE
        self.models = load_models(Path(models_dir), list(objects), load_mesh=render)
        self.classes = list(self.models)
        self.min_in_view = min_in_view
        self.seed, self.render, self.min_pixels = seed, render, min_pixels
        self.gt_landmarks = self._place(np.random.default_rng(seed), spread)
        self._renderer = None

    def __len__(self) -> int:
        return len(self.poses)

    def _place(self, rng: np.random.Generator, spread: float) -> dict[str, np.ndarray]:
        centre = scene_centre(self._all_poses)
        up = -np.mean(self._all_poses[:, :3, 1], axis=0)  # camera y points down
        up /= np.linalg.norm(up)
        # a rotation taking z to "up", so objects (z-up in their frames) stand on the table
        v = np.cross([0, 0, 1.0], up)
        R_up = np.eye(3) if np.linalg.norm(v) < 1e-9 else rotation_about(v, np.arccos(np.clip(up[2], -1, 1)))
        self._table = (centre, R_up)
        out = {}
        n = len(self.models)
        for i, (name, m) in enumerate(self.models.items()):
            a = 2 * np.pi * i / n + rng.uniform(-0.3, 0.3)
            r = spread * rng.uniform(0.5, 1.0)
            R = R_up @ rotation_about([0, 0, 1], rng.uniform(0, 2 * np.pi))
            t = centre + R_up @ np.array([r * np.cos(a), r * np.sin(a), 0.0])
            t = t - R @ np.array([0, 0, m.points[:, 2].min()])  # lowest point on the plane
            out[name] = make_pose(R, t)
        return out

    def _scene(self):
        """The renderer holding the table and the objects, built once (each object's print, or a fixed pattern)."""
        if self._renderer is None:
            import trimesh

            from workbench.datasets.render import Renderer, face_corners, pattern_colors

            rng = np.random.default_rng([self.seed, 5])
            r = Renderer(self.intrinsics, near=0.05, far=20.0)
            centre, R_up = self._table
            table = trimesh.creation.box(extents=(2.0, 2.0, 0.02))
            r.add_mesh(
                table, make_pose(R_up, centre - R_up @ np.array([0, 0, 0.0101])), (255, 255, 255), 0, pattern_colors(rng, face_corners(table), 0.5)
            )
            for label, (name, T_wo) in enumerate(self.gt_landmarks.items(), start=1):
                m = self.models[name]
                pattern = pattern_colors(rng, face_corners(m.mesh), m.diameter)  # drawn for every object: the others' patterns stay as they were
                # its print where the model has one, else a fixed random pattern
                r.add_mesh(m.mesh, T_wo, (255, 255, 255), self.classes.index(name) + 1, None if m.appearance else pattern, appearance=m.appearance)
            self._renderer = r
        return self._renderer

    def _rendered(self, f: Frame, T_wc: np.ndarray) -> None:
        from workbench.datasets.render import sensor_depth

        K = self.intrinsics
        rng = np.random.default_rng([self.seed, f.index, 9])
        rgb, depth, label = self._scene().render(T_wc, background=(90, 90, 100), light_dir_c=np.array([0.2, 0.6, 1.0]), ambient=0.4)
        f.rgb, f.depth, f.label = rgb, sensor_depth(depth, rng, K), label
        for name, T_co in f.gt_object_poses.items():
            if (label == self.classes.index(name) + 1).sum() < self.min_pixels:
                continue
            f.detections.append(Detection(name, whole_box(K, self.models[name].points, T_co)))

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        K = self.intrinsics
        for k, T_wc in enumerate(self.poses):
            f = Frame(index=k, timestamp=float(self.stamps[k]), gt_camera_pose=T_wc, odometry_pose=self.odometry[k], source=f"{self.name} frame {k}")
            T_cw = inv(T_wc)
            for name, T_wo in self.gt_landmarks.items():
                f.gt_object_poses[name] = T_cw @ T_wo
            if self.render:
                self._rendered(f, T_wc)
            else:
                for name, T_co in f.gt_object_poses.items():
                    det = in_view_detection(K, name, self.models[name].points, T_co, self.min_in_view)
                    if det is not None:
                        f.detections.append(det)
            yield f


def open_semireal(spec: str, opts, own) -> SemiRealDataset:
    """`ycbv --render-objects`: the root's object meshes rendered along a real camera path."""
    if own.trajectory is None or own.odometry is None:
        raise DatasetError("--render-objects renders the objects along a real camera path: give its --trajectory and its --odometry (TUM files)")
    return SemiRealDataset(own.trajectory, own.odometry, Path(spec) / "models", seed=opts.seed, frames=opts.frames, render=opts.images)
