"""Back ends stepped side by side over the built-in scene, outside the pipeline (back-end tests)."""

import numpy as np

from workbench.backend.strategies import make_backend
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.frontends.simulated import SimulatedFrontend
from workbench.metrics import trajectory_metrics


def run_backends(frames, seed, names, sim=None, null=None, mutate=None):
    """(dataset, back ends by name, trajectory metrics by name); mutate(frame, hyps) may change
    the hypotheses before every back end sees them."""
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    fe = SimulatedFrontend(ds.models, sim)
    bes = {n: make_backend(n, ds.models, ds.odometry_noise.sigmas(), seed=seed, null=null) for n in names}
    gt, st = [], []
    for f in ds:
        h = fe(f)
        if mutate is not None:
            h = mutate(f, h)
        for b in bes.values():
            b.step(f, h, first_pose=ds.camera_poses[0])
        gt.append(f.gt_camera_pose)
        st.append(f.timestamp)
    for b in bes.values():
        b.finish()
    return ds, bes, {n: trajectory_metrics(np.array(st), b.cameras(), np.stack(gt)) for n, b in bes.items()}
