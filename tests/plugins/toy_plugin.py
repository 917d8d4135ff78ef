"""A toy extension from outside the package (tests/test_extending.py): one module, one registration
line per kind, as README "Extending" says."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.backend import BACKENDS, BackendSpec
from workbench.backend.strategies import GaussianStrategy, strategy_backend
from workbench.core.options import option
from workbench.core.records import Frame, PoseHypotheses
from workbench.datasets import DATASETS, DatasetFormat
from workbench.frontends import FRONTENDS, FrontendSpec


class HeaviestStrategy(GaussianStrategy):
    """A Gaussian factor on the hypothesis with the largest weight."""

    name = "heaviest"

    def choose(self, hyps: PoseHypotheses, frame: Frame) -> int | None:
        return int(np.argmax(hyps.weights_or_equal()))


class TruthPlusDecoys:
    """The ground-truth pose, weighted 0.6, plus two decoys 0.3 m off (a perfect but ambiguous detector)."""

    name = "truth-plus-decoys"

    def __init__(self, dataset, options: "DecoyOptions"):
        self.models = dataset.models
        self.offset = options.decoy_offset

    def describe(self) -> dict:
        return {"decoy_offset_m": self.offset}

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        out = []
        for name, T in frame.gt_object_poses.items():
            if frame.detection(name) is None or name not in self.models:
                continue
            decoys = [T.copy(), T.copy()]
            decoys[0][:3, 3] += [self.offset, 0, 0]
            decoys[1][:3, 3] += [0, self.offset, 0]
            out.append(PoseHypotheses(name, np.stack([T, *decoys]), np.array([0.6, 0.2, 0.2])))
        return out


BACKENDS.register("heaviest", BackendSpec(strategy_backend(HeaviestStrategy), (10, 200, 200)))


@dataclass
class DecoyOptions:
    """The front end's own option: it appears on the command line as --decoy-offset."""

    decoy_offset: float = option(0.3, "--decoy-offset", low=0.0, help="truth-plus-decoys: how far the decoys are from the truth, metres")


FRONTENDS.register("truth-plus-decoys", FrontendSpec(lambda dataset, options, seed: TruthPlusDecoys(dataset, options), options=DecoyOptions))


@dataclass
class TinyOptions:
    """The dataset format's own option: --tiny-length."""

    length: int = option(20, "--tiny-length", low=2, help="tiny: how many frames of the built-in scene")


def open_tiny(spec: str, opts, own: TinyOptions):
    """A dataset format: `tiny` is the built-in scene's first --tiny-length frames, unrendered."""
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    ds = SyntheticDataset(SyntheticConfig(frames=own.length, seed=opts.seed, render=False))
    ds.name = "tiny"
    return ds


DATASETS.register("tiny", DatasetFormat(lambda spec: spec == "tiny", open_tiny, "the built-in scene's first frames, unrendered", TinyOptions))
