"""The detector's keep threshold on annotated real frames, fitted leave-one-video-out (issue 42).

    .venv/bin/python benchmarks/detector_threshold.py RUN [RUN ...] [--beta 2] [--write DETECTOR]

Each RUN is a finished run of one video with `--boxes detector` (every detection is in its
detections.parquet, kept or not, so the threshold it ran at does not matter), e.g.
benchmarks/out/detector/detected/<video>. For each video: the threshold whose one-box-per-class
choice has the best F-beta on the *other* videos (`fit_threshold`; beta 2: a missed object, which
costs its pose altogether, weighs as four false boxes, which max-mixture's components and the
checks can absorb), and that video's precision, recall and F-beta at it and at the detector file's
own (fitted on renders). Then the fit on all of them; `--write` stores it in DETECTOR with where it
came from (`provenance.threshold_fit`; the renders' table stays in `provenance.thresholds`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402
from workbench.frontends.detector.model import load_detector, save_detector  # noqa: E402
from workbench.frontends.detector.stage import SHIPPED_DETECTOR  # noqa: E402
from workbench.frontends.detector.training import fit_threshold, run_predictions  # noqa: E402


def at(table: list[dict], threshold: float) -> dict:
    return next(r for r in table if r["threshold"] == threshold)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--beta", type=float, default=2.0)
    ap.add_argument("--detector", type=Path, default=SHIPPED_DETECTOR, help="the detector the runs used (its own threshold is shown)")
    ap.add_argument("--write", type=Path, help="store the fit on all runs in this detector file")
    a = ap.parse_args()
    print(machine())
    model, cfg, state = load_detector(a.detector)
    own = float(state.get("threshold", 0.3))
    views = {run.name: run_predictions(run) for run in a.runs}
    key = f"f{a.beta:g}"
    folds = {}
    for held in views:
        others = [v for name, vs in views.items() if name != held for v in vs]
        th, _ = fit_threshold(others, a.beta)
        _, table = fit_threshold(views[held], a.beta)
        r, o = at(table, th), min(table, key=lambda r: abs(r["threshold"] - own))
        folds[held] = {"threshold": th, "held_out": r}
        print(
            f"{held}: fitted on the others {th:g} -> precision {r['precision']:.2f} recall {r['recall']:.2f} {key} {r[key]:.2f} "
            f"({r['tp']} right, {r['fp']} false boxes, {r['truth']} objects); at the file's {o['threshold']:g}: "
            f"precision {o['precision']:.2f} recall {o['recall']:.2f} {key} {o[key]:.2f}"
        )
    th, table = fit_threshold([v for vs in views.values() for v in vs], a.beta)
    print(f"all {len(views)} videos: {th:g} (" + ", ".join(f"{r['threshold']:g}: {r[key]:.2f}" for r in table) + ")")
    if a.write:
        fit = {"threshold": th, "beta": a.beta, "videos": sorted(views), "renders_threshold": own, "leave_one_video_out": folds, "table": table}
        provenance = {k: v for k, v in state.get("provenance", {}).items() if k != "thresholds"} | {"threshold_fit": fit}
        save_detector(a.write, model, cfg, provenance, th, state.get("provenance", {}).get("thresholds"))
        print(f"wrote {a.write}: threshold {th:g} (was {own:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
