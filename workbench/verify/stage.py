"""The verification stage of a run: after the front end (and after ICP, with --icp: the refined poses
are where a print is told apart), each hypothesis of a model with
a print scored against its frame (`workbench.verify.appearance`), with its look-alike twins:

- where a twin's print agrees with the image by more than the twin margin better than the
  hypothesis's own, the twin takes its place (its covariance carried over to the twin's frame);
- where the front end's weights file has a combination fitted with the appearance score
  (`workbench.frontends.mhpe.calibration`), the weights the back ends use are re-combined from
  the network's weight, the depth check and the appearance score; otherwise they stand.

Everything is kept apart in `PoseHypotheses` and hypotheses.parquet (appearance_score,
appearance_twin, appearance_margin beside network_weight, depth_* and weight)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from workbench.core.options import option
from workbench.core.records import MIN_WEIGHT, CameraIntrinsics, Frame, ObjectModel, PoseHypotheses
from workbench.core.uncertainty import combine_weights
from workbench.verify.appearance import TWIN_MARGIN, ColouredSurface, choose_twins, coloured_surface, twin_transforms

SAMPLES = 1000  # surface samples a model: 5 objects x 5 hypotheses and their twins in ~10 ms here (benchmarks/textures.py)


@dataclass
class VerifyParams:
    appearance_check: bool = option(
        True,
        "--no-appearance-check",
        switch=True,
        help="do not score the hypotheses by their print (models with a texture or vertex colours; frames with colour)",
    )
    twin_margin: float | None = option(
        None,
        "--twin-margin",
        metavar="NCC",
        help="how much better a look-alike twin's print must agree with the image than its hypothesis's to take its place "
        f"(default: the weights file's fitted margin, else {TWIN_MARGIN}; inf keeps the front end's poses)",
    )


class AppearanceStage:
    """Scores every hypothesis of a model with a print against a frame with colour, chooses among
    its twins and (with a fitted combination) re-weights; counts what it did and could not do."""

    def __init__(self, models: dict[str, ObjectModel], calibration: dict | None = None, params: VerifyParams | None = None, samples: int = SAMPLES):
        self.models = models
        self.samples = samples
        self.calibration = calibration if calibration is not None and "twin_margin" in calibration else None
        fitted = TWIN_MARGIN if self.calibration is None else float(self.calibration["twin_margin"])
        self.margin = fitted if params is None or params.twin_margin is None else float(params.twin_margin)
        self._surfaces: dict[str, ColouredSurface | None] = {}
        self._twins: dict[str, np.ndarray] = {}
        self.frames_scored = 0
        self.frames_without_colour = 0
        self.counts = {"hypotheses": 0, "scored": 0, "with_twins": 0, "twin_chosen": 0, "ambiguous": 0, "objects_reweighted": 0}

    @classmethod
    def for_models(
        cls, models: dict[str, ObjectModel], calibration: dict | None = None, params: VerifyParams | None = None
    ) -> AppearanceStage | None:
        """The stage where any model has a print and a mesh to carry it and the check is not turned
        off; None otherwise (nothing to score)."""
        if params is not None and not params.appearance_check:
            return None
        return cls(models, calibration, params) if any(m.appearance is not None and m.mesh is not None for m in models.values()) else None

    def surface(self, name: str) -> ColouredSurface | None:
        if name not in self._surfaces:
            m = self.models.get(name)
            self._surfaces[name] = None if m is None else coloured_surface(m, self.samples)
            self._twins[name] = twin_transforms(m) if m is not None else np.eye(4)[None]
        return self._surfaces[name]

    def __call__(self, frame: Frame, hypotheses: list[PoseHypotheses], K: CameraIntrinsics) -> None:
        if frame.rgb is None:
            self.frames_without_colour += 1
            return
        self.frames_scored += 1
        for h in hypotheses:
            surf = self.surface(h.object)
            if surf is None or not h.n:
                continue
            self._verify(h, surf, self._twins[h.object], frame, K)

    def _verify(self, h: PoseHypotheses, surf: ColouredSurface, twins: np.ndarray, frame: Frame, K: CameraIntrinsics) -> None:
        choice = choose_twins(surf, h.poses, twins, frame.rgb, frame.depth, K, self.margin)
        c = self.counts
        c["hypotheses"] += h.n
        c["scored"] += int(np.isfinite(choice.scores).sum())
        if len(twins) > 1:
            c["with_twins"] += h.n
            c["twin_chosen"] += int((choice.twin > 0).sum())
            c["ambiguous"] += int((np.isfinite(choice.margins) & (choice.margins < self.margin)).sum())
        if h.covariances is not None and (choice.twin > 0).any():  # T' = T S: local coordinates move by Ad(S^-1)
            from gtsam import Pose3

            ad = [Pose3(np.linalg.inv(twins[k])).AdjointMap() for k in choice.twin]
            h.covariances = np.stack([a @ cov @ a.T for a, cov in zip(ad, h.covariances)])
        h.poses, h.appearance_scores, h.twins, h.twin_margins = choice.poses, choice.scores, choice.twin, choice.margins
        cal = self.calibration
        if cal is not None and h.network_weights is not None and h.weights is not None and np.isfinite(choice.scores).any():
            key = "weights_with_appearance" if h.depth_scores is not None else "weights_appearance_without_depth"
            w = combine_weights(h.network_weights, h.depth_scores, cal[key], choice.scores).clip(MIN_WEIGHT, None)
            h.weights = w / w.sum()
            c["objects_reweighted"] += 1

    def describe(self) -> dict:
        return {
            "models_with_print": sorted(n for n, m in self.models.items() if m.appearance is not None and m.mesh is not None),
            "frames_scored": self.frames_scored,
            "frames_without_colour": self.frames_without_colour,
            "samples_per_model": self.samples,
            "twin_margin": self.margin if math.isfinite(self.margin) else None,
            "weights": "re-combined with the appearance score (the weights file's fit)"
            if self.calibration is not None
            else "the front end's, unchanged (its weights file has no combination fitted with the appearance score)",
            **self.counts,
        }
