"""The tables off the frame loop (workbench.analysis.tables.TableWorker): the same values as the metrics'
definitions, every frame's part written, and an error in the tables' thread stops the run cleanly."""

import errno
from pathlib import Path

import numpy as np
import polars as pl
from scipy.spatial import cKDTree

from workbench.analysis.tables import GT_POSE_COLUMNS
from workbench.core.geometry import inv, pose_from_quat, transform_points
from workbench.core.records import QUATERNION_COLUMNS, TRANSLATION_COLUMNS
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.run.pipeline import run
from workbench.run.spec import OutputSpec, RunSpec


def _poses(df: pl.DataFrame, q=QUATERNION_COLUMNS, t=TRANSLATION_COLUMNS) -> list[np.ndarray]:
    return [pose_from_quat(np.array(a), np.array(b)) for a, b in zip(df.select(q).rows(), df.select(t).rows())]


def test_the_tables_thread_writes_the_metrics_own_values_for_every_frame(tmp_path):
    ds = SyntheticDataset(SyntheticConfig(frames=20, seed=3, render=False))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture",), output=OutputSpec.quiet(tmp_path, "r")))
    assert res.summary.stage_seconds["tables_thread"] > 0 and res.summary.frames == 20
    hyp = pl.read_parquet(tmp_path / "r" / "hypotheses.parquet")
    ann = pl.read_parquet(tmp_path / "r" / "annotations.parquet")
    assert hyp["frame"].unique().sort().to_list() == list(range(20))  # every frame, in frame order
    rows = hyp.join(ann.select("frame", "object", *GT_POSE_COLUMNS), on=["frame", "object"])
    est = _poses(rows)
    gt = _poses(rows, GT_POSE_COLUMNS[:4], GT_POSE_COLUMNS[4:])
    trees = {n: cKDTree(m.points) for n, m in ds.models.items()}
    add, adds = [], []
    for obj, T, G in zip(rows["object"], est, gt):  # the definitions, brute force and scipy's tree
        P = ds.models[obj].points
        add.append(np.linalg.norm(transform_points(T, P) - transform_points(G, P), axis=1).mean())
        adds.append(trees[obj].query(transform_points(inv(T) @ G, P))[0].mean())
    # the tables' poses went through quaternions (1e-16): the errors agree far inside 1e-9 m
    assert np.abs(np.array(add) - rows["add_m"].to_numpy()).max() < 1e-9
    assert np.abs(np.array(adds) - rows["adds_m"].to_numpy()).max() < 1e-9


def test_an_error_in_the_tables_thread_stops_the_run_with_what_it_wrote(tmp_path, monkeypatch):
    from workbench.analysis import tables

    real = tables.write_part

    def full_at_frame_7(folder: Path, frame_index: int, *rows):
        if frame_index >= 7:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(folder, frame_index, *rows)

    monkeypatch.setattr(tables, "write_part", full_at_frame_7)
    ds = SyntheticDataset(SyntheticConfig(frames=40, seed=3, render=False))
    res = run(RunSpec(ds, "simulated", backends=("max-mixture",), output=OutputSpec.quiet(tmp_path, "r")))
    assert res.stopped == "writing frame 7 failed: No space left on device"
    assert 7 <= res.summary.frames < 40  # the loop ran at most the thread's few frames ahead
    assert pl.read_parquet(tmp_path / "r" / "hypotheses.parquet")["frame"].unique().sort().to_list() == list(range(7))


def test_beside_a_threaded_front_end_the_tables_search_on_one_openmp_thread(tmp_path):
    from threadpoolctl import threadpool_info

    from workbench.analysis.tables import TableWorker

    def pykdtree_threads() -> int:
        return next(i["num_threads"] for i in threadpool_info() if i["user_api"] == "openmp" and "pykdtree" in i["filepath"])

    class Probe:  # in the tables' place: what the thread's OpenMP allows, then stop
        def add(self, res):
            raise RuntimeError(pykdtree_threads())

    class Res:
        class frame:
            index = 0

    seen = {}
    for one in (True, False):
        worker = TableWorker(tmp_path, Probe(), one_thread=one)  # type: ignore[arg-type]
        worker.submit(Res())  # type: ignore[arg-type]
        try:
            worker.close()
        except RuntimeError as exc:
            seen[one] = exc.args[0]
    assert seen[True] == 1 and seen[False] == pykdtree_threads()  # the limit held in that thread only
