"""A bag's own hypotheses as a front end (`bag-hypotheses`): the vision_msgs/Detection3DArray topic
that `workbench.datasets.bag` read, each detection's results one object's hypotheses (T_co, score =
weight), matched to each frame by stamp. Unusable results are dropped and counted (`counts`,
summary.json `hypotheses_file`)."""

from __future__ import annotations

from workbench.core.records import Frame, PoseHypotheses


class BagHypothesesFrontend:
    name = "bag-hypotheses"

    def __init__(self, dataset):
        self.path, self.topic = dataset.path, dataset.sel.hypotheses.name
        self.by_stamp = dataset.hypotheses
        self.counts = dataset.hypothesis_counts

    def __str__(self) -> str:
        return f"the bag's hypotheses ({self.topic}, vision_msgs/Detection3DArray)"

    def __call__(self, frame: Frame) -> list[PoseHypotheses]:
        return list(self.by_stamp.get(frame.image_id, []))

    def describe(self) -> dict:
        return {"bag": str(self.path), "topic": self.topic, "counts": self.counts}


def make_bag_frontend(dataset, options=None, seed: int = 0) -> BagHypothesesFrontend:
    from workbench.datasets.base import DatasetError

    inner = dataset
    while getattr(inner, "hypotheses", None) is None and getattr(inner, "inner", None) is not None:
        inner = inner.inner  # a bag wrapped for RGB-D odometry
    if getattr(inner, "hypothesis_counts", None) is None:
        raise DatasetError(
            f"--frontend bag-hypotheses: {dataset.name} has no vision_msgs/Detection3DArray topic "
            "(it reads a bag's hypotheses; --hypotheses-topic names the topic)"
        )
    return BagHypothesesFrontend(inner)
