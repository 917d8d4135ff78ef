"""A BOP results CSV (the bop19 format any BOP method writes, read by workbench.datasets.bop.results)
as a front end: the rows of one object in one image are its hypotheses, the top n by score.

Weights are the scores normalised over the kept rows. A max-mixture needs every weight > 0 (its
-log w), and BOP scores are only a ranking: a score below MIN_WEIGHT (workbench.core.records) x the
best one (0 or negative among positive ones) is raised to that (counted), and a group with no
positive score gets equal weights.
Bad rows (see workbench.datasets.bop.results.read_bop_results), rows of objects outside `obj_names` and
rows of other scenes are dropped and counted in `counts`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from workbench.core.errors import InputError
from workbench.core.records import MIN_WEIGHT, Frame, PoseHypotheses
from workbench.datasets.bop.results import BopResult, BopResultsError, bop_obj_ids, bop_scene_id, read_bop_results

log = logging.getLogger("workbench.frontends.bop")

__all__ = ["BopResultsError", "BopResultsFrontend", "make_bop_frontend"]


class BopResultsFrontend:
    name = "bop"

    def __init__(self, path: Path, obj_names: dict[int, str], scene_id: int, n: int = 5):
        if n < 1:
            raise InputError(f"{path}: the number of hypotheses per object must be >= 1, got {n}")
        self.path, self.scene_id, self.n = Path(path), int(scene_id), int(n)
        rows, self.counts = read_bop_results(self.path)
        self.counts |= {"other_scene": 0, "dropped_unknown_object": 0, "beyond_top_n": 0, "raised_score": 0}
        groups: dict[tuple[int, int], list[BopResult]] = {}
        for r in rows:
            if r.scene_id != self.scene_id:
                self.counts["other_scene"] += 1
            elif r.obj_id not in obj_names:
                self.counts["dropped_unknown_object"] += 1
            else:
                groups.setdefault((r.im_id, r.obj_id), []).append(r)
        self.by_image: dict[int, list[PoseHypotheses]] = {}
        for (im_id, obj_id), group in sorted(groups.items()):
            group.sort(key=lambda r: -r.score)  # stable: ties keep the file's order
            self.counts["beyond_top_n"] += max(0, len(group) - self.n)
            kept = group[: self.n]
            self.by_image.setdefault(im_id, []).append(PoseHypotheses(obj_names[obj_id], np.stack([r.T_co for r in kept]), self._weights(kept)))
        if self.counts["other_scene"] == self.counts["rows"] and self.counts["rows"]:
            log.warning("%s: no row is of scene %d (the run's scene): the front end gives no hypotheses", self.path, self.scene_id)
        elif self.counts["dropped_unknown_object"] or self.counts["raised_score"]:
            log.warning(
                "%s: %d rows of unknown objects dropped, %d scores near or below 0 raised to a small weight",
                self.path,
                self.counts["dropped_unknown_object"],
                self.counts["raised_score"],
            )

    def _weights(self, kept: list[BopResult]) -> np.ndarray | None:
        scores = np.array([r.score for r in kept])
        best = scores.max()
        if best <= 0:
            return None  # no ranking to speak of: equal weights
        rel = scores / best  # relative first: huge scores would overflow the sum
        self.counts["raised_score"] += int((rel < MIN_WEIGHT).sum())
        return np.maximum(rel, MIN_WEIGHT)

    def describe(self) -> dict:
        return {"path": str(self.path), "scene_id": self.scene_id, "n": self.n, "images": len(self.by_image), "counts": dict(self.counts)}

    def __str__(self) -> str:
        return f"BOP results {self.path} (scene {self.scene_id}, top {self.n} per object by score)"

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        return self.by_image.get(frame.image_id, [])


def make_bop_frontend(dataset, options, seed: int = 0) -> BopResultsFrontend:
    """From a run's `BopResultsOptions` (--hypotheses FILE, -n); the scene is `bop_scene_id(dataset)`
    (the BOP dataset's, a YCB-Video video's number, else 0)."""
    from workbench.datasets.base import DatasetError

    if options.hypotheses is None:
        raise DatasetError("--frontend bop needs --hypotheses FILE (a BOP results CSV)")
    scene = bop_scene_id(dataset)
    names = {i: name for name, i in bop_obj_ids(dataset).items() if name in dataset.models}
    try:
        return BopResultsFrontend(options.hypotheses, names, scene, options.n)
    except BopResultsError as exc:
        raise DatasetError(str(exc)) from None
