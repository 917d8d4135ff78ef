"""Back ends run side by side over the built-in scene through `run(spec)` without outputs (back-end tests)."""

from workbench.backend.params import HybridParams, MaxMixtureParams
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


def run_backends(frames, seed, names, sim=None, null=None, mutate=None):
    """(dataset, back ends by name, their summary metrics by name, timings aside)."""
    ds = SyntheticDataset(SyntheticConfig(frames=frames, seed=seed, render=False))
    fe = Mutated(SimulatedFrontend(ds.models, sim or SimulatorConfig()), mutate)  # the simulator keeps sim's own seed
    own = {}
    if null is not None:  # the built-in null component, on the back ends that have one
        own = {n: (MaxMixtureParams if n == "max-mixture" else HybridParams)(null_hypothesis=True) for n in names if n in ("max-mixture", "hybrid")}
    res = run(RunSpec(ds, fe, backends=tuple(names), backend_options=own, seed=seed, output=OutputSpec.none()))
    metrics = {n: {k: v for k, v in m.values().items() if k != "seconds_per_frame"} for n, m in res.summary.backends.items()}
    return ds, res.backends, metrics
