"""python -m workbench.batch: the command (see `workbench.batch`)."""

from __future__ import annotations

import sys
import time

from workbench.batch.execute import (
    VideoOutcome,
    _duration,
    _videos,
    ray_session,
    run_videos,
)
from workbench.batch.merge import (
    MERGED,
    SUMMARY_JSON,
    SUMMARY_PARQUET,
    TABLES,
    MergeRefused,
    format_summary,
    incomplete,
    merge,
)
from workbench.batch.plan import BatchError, cores, other_options, plan
from workbench.core import runlock
from workbench.core.errors import WorkbenchError


def main(argv: list[str] | None = None) -> int:
    try:
        batch = plan(argv)
        todo, in_use = to_run(batch)
    except WorkbenchError as exc:  # BatchError, an unreadable lock file
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        outcomes, interrupted = execute(batch, todo)
    except BatchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    failed = [o for o in outcomes if o.status == "failed"]
    in_use |= {o.video: o.error for o in outcomes if o.status == "in use"}
    summary, refused = merge_and_say(batch, failed)
    # in use by another run, and not (yet) in the merged outputs: that run's batch merges them, or this command run again
    missing = [v for v in in_use if summary is None or v not in summary["videos"]]
    if missing or refused is not None:
        which = (
            f"{', '.join(missing)} {'was' if len(missing) == 1 else 'were'} in use by another run, not run by this batch, and not merged"
            if missing
            else "the merged outputs were not written"
        )
        print(f"incomplete: {which}; run the same command again once the other run has finished, to merge everything", file=sys.stderr)
    if failed:
        print(
            f"error: {len(failed)} of {len(batch.videos)} videos failed (the others are written); fix them and run the same command again:",
            file=sys.stderr,
        )
        for o in failed:
            print(f"  {o.video}: {o.error} (log: {o.log})", file=sys.stderr)
    return 130 if interrupted else 1 if failed else 3 if missing or refused is not None else 0


def to_run(batch) -> tuple[list[str], dict[str, str]]:
    """The videos to run (not done, or done with other options), and those another run holds (video -> who)."""
    todo, in_use = [], {}
    for v in batch.videos:
        holder = runlock.running(batch.folder / v)
        if holder is not None:  # its run task checks again, under the lock; this only spares starting it
            in_use[v] = f"in use by {holder.describe()}"
            print(f"{v}: {in_use[v]}: not run by this batch", file=sys.stderr)
            continue
        done, changed = incomplete(batch.folder / v) is None, other_options(batch.folder / v, batch.options)
        if done and changed is None:
            print(f"{v}: already done ({batch.folder / v / 'summary.json'}), skipped; delete {batch.folder / v} to run it again", file=sys.stderr)
        else:
            if done:
                print(f"{v}: done with other options ({changed}); running it again with these", file=sys.stderr)
            todo.append(v)
    return todo, in_use


def execute(batch, todo: list[str]) -> tuple[list[VideoOutcome], bool]:
    """Run `todo` on Ray; the outcomes so far, and whether Ctrl-C stopped it."""
    outcomes: list[VideoOutcome] = []
    if not todo:
        return outcomes, False
    if batch.workers and not batch.address and batch.workers * batch.threads > cores():
        print(f"note: {batch.workers} workers x {batch.threads} threads on {cores()} cores: the videos will slow each other down", file=sys.stderr)
    where = f"the Ray cluster at {batch.address}" if batch.address else f"a local Ray instance, {batch.workers} at a time, {batch.threads} CPU each"
    print(f"[batch] {_videos(len(todo))} of {len(batch.videos)} to run on {where} -> {batch.folder}/<video>/", file=sys.stderr)
    t0 = time.perf_counter()
    interrupted = False
    try:
        with ray_session(batch) as slots:
            if batch.address:
                print(f"[batch] the cluster runs {slots} at a time, {batch.threads} CPU each", file=sys.stderr)
            for out in run_videos(batch, todo, slots):
                outcomes.append(out)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: the unfinished videos are left incomplete; run the same command again to resume", file=sys.stderr)
    print(f"[batch] {_videos(sum(o.status == 'done' for o in outcomes))} run in {_duration(time.perf_counter() - t0)}", file=sys.stderr)
    return outcomes, interrupted


def merge_and_say(batch, failed: list[VideoOutcome]) -> tuple[dict | None, MergeRefused | None]:
    """The merged outputs (None: nothing finished, or refused), printed."""
    try:
        summary = merge(batch.folder)
    except MergeRefused as exc:
        print(str(exc), file=sys.stderr)
        return None, exc
    if summary is None:
        print(f"no finished run in {batch.folder}: nothing merged", file=sys.stderr)
        return None, None
    print(format_summary(summary))
    print(
        f"wrote {batch.folder / MERGED}/<table>/video=<id>/part.parquet ({', '.join(TABLES)}; {_videos(len(summary['videos']))}), "
        f"{batch.folder / SUMMARY_JSON}, {batch.folder / SUMMARY_PARQUET}"
    )
    for v, why in summary["left_out"].items():
        if v not in {o.video for o in failed}:  # those are listed below, with their errors
            print(f"left out of the merged outputs: {v} ({why})", file=sys.stderr)
    return summary, None


if __name__ == "__main__":
    sys.exit(main())
