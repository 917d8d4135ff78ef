"""The verification stage of a run: between the front end and ICP, each hypothesis scored against
its frame. Today the appearance score (`workbench.verify.appearance`), kept apart in each
`PoseHypotheses.appearance_scores` and hypotheses.parquet's `appearance_score`; the weights the
back ends use are not changed by it yet."""

from __future__ import annotations

from workbench.core.records import CameraIntrinsics, Frame, ObjectModel, PoseHypotheses
from workbench.verify.appearance import ColouredSurface, appearance_scores, coloured_surface

SAMPLES = 1000  # surface samples a model: 5 objects x 5 hypotheses in ~12 ms here (benchmarks/textures.py)


class AppearanceStage:
    """Scores every hypothesis of a model with a print against a frame with colour; counts the frames without colour."""

    def __init__(self, models: dict[str, ObjectModel], samples: int = SAMPLES):
        self.models = models
        self.samples = samples
        self._surfaces: dict[str, ColouredSurface | None] = {}
        self.frames_scored = 0
        self.frames_without_colour = 0

    @classmethod
    def for_models(cls, models: dict[str, ObjectModel]) -> AppearanceStage | None:
        """The stage where any model has a print and a mesh to carry it; None otherwise (nothing to score)."""
        return cls(models) if any(m.appearance is not None and m.mesh is not None for m in models.values()) else None

    def surface(self, name: str) -> ColouredSurface | None:
        if name not in self._surfaces:
            m = self.models.get(name)
            self._surfaces[name] = None if m is None else coloured_surface(m, self.samples)
        return self._surfaces[name]

    def __call__(self, frame: Frame, hypotheses: list[PoseHypotheses], K: CameraIntrinsics) -> None:
        if frame.rgb is None:
            self.frames_without_colour += 1
            return
        self.frames_scored += 1
        for h in hypotheses:
            surf = self.surface(h.object)
            if surf is not None and h.n:
                h.appearance_scores = appearance_scores(surf, h.poses, frame.rgb, frame.depth, K)[0]

    def describe(self) -> dict:
        return {
            "models_with_print": sorted(n for n, m in self.models.items() if m.appearance is not None and m.mesh is not None),
            "frames_scored": self.frames_scored,
            "frames_without_colour": self.frames_without_colour,
            "samples_per_model": self.samples,
        }
