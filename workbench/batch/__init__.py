"""python -m workbench.batch DATASET --videos SPEC | --scenes SPEC — every video of a dataset, on Ray.

One Ray task per video (YCB-Video root: --videos 0048-0059, 0048,0050 or all; BOP root: --scenes
48-59 or all), each running exactly what `python -m workbench.process DATASET --video V --out
OUT/NAME --name V [options]` runs, into OUT/NAME/<video>/ (its output in OUT/NAME/<video>/batch.log).
Every option the batch does not know goes to each video's run; `--trajectories DIR` and
`--odometry DIR` hold one <video>.txt per video. A video whose run folder is complete is skipped,
so rerunning the same command resumes a batch; one finished with other options (its batch.json)
runs again. Then the merged outputs:

  OUT/NAME/tables/<table>/video=<id>/part.parquet   hypotheses, choices, frames, annotations of every
                                                     video (hive-partitioned; the files carry `video` too)
  OUT/NAME/dataset_summary.json, .parquet            per video x back end the metrics of
                                                     summary.METRICS, and their median and mean

`merge(OUT/NAME)` rebuilds them from the run folders there.

One run per video folder, even across batches: each video's run holds its folder's lock
(workbench.core.runlock) from before it looks at the folder until its last output, so a video that
another batch (or a `process`) is running is reported as in use, and not run twice; one that
another batch finished meanwhile is not run again. The merge holds OUT/NAME/merge.lock and every
video's lock while it reads, and refuses while any video of the folder is running: of two batches
over the same videos, the one that finishes last merges everything. Exit codes: 0 all done and
merged, 1 a video failed, 2 the batch cannot start, 3 nothing failed but some videos were in use by
another run and the merged outputs do not hold them (not merged, or left out): run the same
command again once that run has finished, 130 interrupted.

Modules: `plan` (the command line, the videos and each one's run spec, checked before any work),
`execute` (one video's run in a Ray task, and scheduling them), `merge` (the merged tables and
dataset summary; no Ray), `__main__` (the command).
"""
