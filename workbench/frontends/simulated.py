"""Ambiguity simulator: N pose hypotheses per detection, made from ground truth the way an MHPE
network errs.

Per detected object: with probability `inclusion_rate` one hypothesis near the truth (noise);
where the object looks ambiguous from this viewpoint, symmetry-equivalent wrong poses (rotations
about a symmetry axis, discrete flips, the clamp's mirror pose; the mug only when its handle is
hidden); the rest spurious (a wrong rotation and a position error mostly along the viewing ray).
The order is shuffled, so no branch index is special. Deterministic for (seed, frame, object).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np

from workbench.core.geometry import exp_so3, make_pose, rotation_about
from workbench.core.options import option
from workbench.core.records import Frame, ObjectModel, PoseHypotheses, Symmetry
from workbench.frontends.mhpe.options import MAX_HYPOTHESES, N_BOUNDS


@dataclass
class SimulatorConfig:
    n: int = option(
        5, "-n", "--num-hypotheses", low=1, high=MAX_HYPOTHESES, bounds_text=N_BOUNDS, help="simulator: N hypotheses per object (default 5)"
    )
    # P(a near-truth hypothesis is among the N): "consistent inclusion"
    inclusion_rate: float = option(
        0.9, "--inclusion-rate", low=0.0, high=1.0, bounds_text="a probability, 0 to 1", help="simulator: P(a near-truth hypothesis is included)"
    )
    rotation_noise_deg: float = 3.0
    translation_noise_rel: float = 0.02  # x object diameter
    spurious_fraction: float = 0.3  # of the wrong hypotheses of an ambiguous view
    spurious_rotation_deg: float = 40.0
    spurious_translation_rel: float = 0.5  # x object diameter, along the viewing ray (x0.4 across): RGB-only depth errs most
    seed: int = 0  # a run sets it to the run's seed


def feature_hidden(sym: Symmetry, T_co: np.ndarray) -> bool:
    """Is the feature (mug handle) turned away from the camera?"""
    if sym.feature is None or sym.axis is None:
        return False
    axis = np.asarray(sym.axis, float)
    to_cam = -T_co[:3, :3].T @ T_co[:3, 3]  # camera centre in the object frame
    f = np.asarray(sym.feature, float)
    to_cam = to_cam - axis * (to_cam @ axis)
    f = f - axis * (f @ axis)
    c = float(to_cam @ f / (np.linalg.norm(to_cam) * np.linalg.norm(f) + 1e-12))
    return c < sym.feature_hidden_cos


def ambiguity_rotations(sym: Symmetry, T_co: np.ndarray, rng: np.random.Generator, k: int) -> list[np.ndarray]:
    """Up to k object-frame rotations S (not the identity) under which the object looks the same
    from this viewpoint; empty where the view is unambiguous."""
    if sym.axis is not None and (sym.feature is None or feature_hidden(sym, T_co)):
        angles = rng.uniform(0.25 * np.pi, 1.75 * np.pi, size=k)  # well away from the truth
        return [rotation_about(sym.axis, a) for a in angles]
    flips = sym.discrete_rotations()
    if flips:
        order = rng.permutation(len(flips))
        return [flips[i] for i in order[:k]]
    return []


class SimulatedFrontend:
    name = "simulated"

    def __init__(self, models: dict[str, ObjectModel], config: SimulatorConfig | None = None):
        self.models = models
        self.cfg = config or SimulatorConfig()

    def __str__(self) -> str:
        return f"ambiguity simulator (from the ground truth; N = {self.cfg.n}, inclusion rate {self.cfg.inclusion_rate:g})"

    def describe(self) -> None:
        return None

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        out = []
        for det in frame.detections:
            gt = frame.gt_object_poses.get(det.object)
            if gt is None or det.object not in self.models:
                continue  # the simulator needs ground truth
            out.append(self.hypotheses(frame.index, det.object, gt))
        return out

    def hypotheses(self, frame_index: int, name: str, T_co: np.ndarray) -> PoseHypotheses:
        cfg = self.cfg
        model = self.models[name]
        d = max(model.diameter, 1e-3)
        rng = np.random.default_rng([cfg.seed, frame_index, zlib.crc32(name.encode())])
        poses = []
        if rng.random() < cfg.inclusion_rate:
            poses.append(self._noisy(T_co, np.eye(3), rng, d))
        n_wrong = cfg.n - len(poses)
        sym_rots = ambiguity_rotations(model.symmetry, T_co, rng, n_wrong)
        n_spurious = n_wrong - len(sym_rots)
        if sym_rots and n_wrong > 1:
            # Keep some spurious hypotheses even in ambiguous views, as a network produces.
            n_spurious = max(n_spurious, int(round(cfg.spurious_fraction * n_wrong)))
            sym_rots = sym_rots[: n_wrong - n_spurious]
        for S in sym_rots:
            poses.append(self._noisy(T_co, S, rng, d))
        for _ in range(cfg.n - len(poses)):
            poses.append(self._spurious(T_co, rng, d))
        poses = np.stack(poses)[rng.permutation(cfg.n)]
        return PoseHypotheses(name, poses)

    def _noisy(self, T_co: np.ndarray, S: np.ndarray, rng: np.random.Generator, d: float) -> np.ndarray:
        cfg = self.cfg
        R = T_co[:3, :3] @ S @ exp_so3(rng.normal(0, np.radians(cfg.rotation_noise_deg), 3))
        t = T_co[:3, 3] + rng.normal(0, cfg.translation_noise_rel * d, 3)
        return make_pose(R, t)

    def _spurious(self, T_co: np.ndarray, rng: np.random.Generator, d: float) -> np.ndarray:
        cfg = self.cfg
        axis = rng.normal(size=3)
        angle = rng.normal(0, np.radians(cfg.spurious_rotation_deg))
        R = T_co[:3, :3] @ rotation_about(axis, angle)
        ray = T_co[:3, 3] / np.linalg.norm(T_co[:3, 3])
        t = T_co[:3, 3] + ray * rng.normal(0, cfg.spurious_translation_rel * d) + rng.normal(0, 0.4 * cfg.spurious_translation_rel * d, 3)
        return make_pose(R, t)


def make_simulated_frontend(dataset, options: SimulatorConfig, seed: int) -> SimulatedFrontend:
    return SimulatedFrontend(dataset.models, replace(options, seed=seed))
