"""Back ends run side by side over the built-in scene through `run(spec)` without outputs (back-end tests)."""

import numpy as np

from workbench.backend.params import HybridParams, MaxMixtureParams
from workbench.core.records import PoseHypotheses
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec


class Mutated:
    """The simulator's hypotheses, changed by mutate(frame, hyps) before every back end sees them."""

    name = "simulated"

    def __init__(self, inner, mutate):
        self.inner, self.mutate = inner, mutate

    def __call__(self, frame):
        h = self.inner(frame)
        return h if self.mutate is None else self.mutate(frame, h)

    def describe(self):
        return None


def run_backends(frames, seed, names, sim=None, null=None, mutate=None, options=None, isam2=None):
    """(dataset, back ends by name, their summary metrics by name, timings aside); `options`: back
    end -> its own options; `isam2`: the iSAM2 back ends' Isam2Params."""
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    fe = Mutated(SimulatedFrontend(ds.models, sim or SimulatorConfig()), mutate)  # the simulator keeps sim's own seed
    own = {}
    if null is not None:  # the built-in null component, on the back ends that have one
        own = {n: (MaxMixtureParams if n == "max-mixture" else HybridParams)(null_hypothesis=True) for n in names if n in ("max-mixture", "hybrid")}
    own |= options or {}
    extra = {"isam2": isam2} if isam2 is not None else {}
    res = run(RunSpec(ds, fe, backends=tuple(names), backend_options=own, seed=seed, output=OutputSpec.none(), **extra))
    metrics = {n: {k: v for k, v in m.values().items() if k != "seconds_per_frame"} for n, m in res.summary.backends.items()}
    return ds, res.backends, metrics


def late_evidence(early: int = 10):
    """mutate(frame, hyps) for `run_backends`: the box's first `early` views are ambiguous, its
    pose flipped 180 degrees about its x axis (a look-alike: the box's own symmetry) weighted 0.7
    and the true one 0.3 (index 1), so the first views favour the wrong mode; every later view
    holds the truth alone. A back end that revisits old choices ends with index 1 for the early
    views; one that commits each frame's modes by that frame's evidence keeps 0."""
    from workbench.core.geometry import make_pose, rotation_about

    flip = make_pose(rotation_about(np.array([1.0, 0.0, 0.0]), np.pi), np.zeros(3))
    seen: list[int] = []

    def mutate(frame, hyps):
        out = []
        for h in hyps:
            T = frame.gt_object_poses.get(h.object)
            if h.object == "box" and T is not None:
                if frame.index not in seen:
                    seen.append(frame.index)
                if seen.index(frame.index) < early:
                    h = PoseHypotheses("box", np.stack([T @ flip, T]), np.array([0.7, 0.3]))
                else:
                    h = PoseHypotheses("box", T[None], np.array([1.0]))
            out.append(h)
        return out

    return mutate, seen
