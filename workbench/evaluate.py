"""python -m workbench.evaluate: the command line of `workbench.analysis.evaluate` (its docstring says what it does)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.analysis import evaluate as lib
from workbench.analysis.evaluate import NO_TRUTH, evaluate, write_evaluation
from workbench.core.errors import WorkbenchError
from workbench.core.layout import RunFolder


def print_table(r: dict) -> None:
    if "absent" in r:
        print(f"no accuracy scores: {NO_TRUTH}; what needs no truth (N = {r['n_hypotheses']}):")
        print(f"{'class':<24}{'observations':>14}{'top weight':>12}{'spread (m)':>12}")
        for c, n in r["observations"].items():
            w, s = r["top_weight_mean"][c], r["spread_m"][c]
            print(f"{c:<24}{n:>14}" + (f"{w:>12.3f}{s:>12.4f}" if n else f"{'-':>12}{'-':>12}"))
        return
    classes = [c for c in r["add_auc"] if c != "All"] + ["All"]
    print(f"{r['objects']} annotated objects, N = {r['n_hypotheses']} (AUC 0-100, threshold {r['threshold_m']:g} m)")
    bop = r["mssd_recall"] is not None
    head = f"{'class':<24}{'ADD best':>10}{'ADD-S best':>12}{'ADD(-S)':>10}{'ADD 1st':>10}{'ADD-S 1st':>11}"
    print(head + (f"{'MSSD best':>11}{'MSPD best':>11}{'MSSD 1st':>10}{'MSPD 1st':>10}" if bop else ""))
    for c in classes:
        f = r["first_branch"]
        line = f"{c:<24}{r['add_auc'][c]:>10.1f}{r['adds_auc'][c]:>12.1f}{r['add_s_auc'][c]:>10.1f}{f['add_auc'][c]:>10.1f}{f['adds_auc'][c]:>11.1f}"
        print(
            line
            + (f"{r['mssd_recall'][c]:>11.3f}{r['mspd_recall'][c]:>11.3f}{f['mssd_recall'][c]:>10.3f}{f['mspd_recall'][c]:>10.3f}" if bop else "")
        )
    if bop:
        print("MSSD / MSPD: BOP 2019 average recall 0-1 (thresholds 0.05-0.5 x diameter, 5-50 px x width / 640)")
    else:
        print(f"MSSD / MSPD not scored: {r['bop']['unavailable']}")
    print("per-branch ADD AUC (All):", ", ".join(f"#{j} {v['add_auc']['All']:.1f}" for j, v in r["per_branch"].items()))
    print("branch closest to the truth:", r["branch_wins"])
    print_calibration(r.get("calibration") or {})
    d = r.get("detection")
    if d and "absent" not in d:
        print(
            f"detection (the run's detector against the dataset's boxes): AP {d['ap']:.1f}, AP50 {d['ap50']:.1f}, AP75 {d['ap75']:.1f}; "
            f"{d['annotated_without_hypotheses']} annotated objects without hypotheses (misses)"
        )


def print_calibration(c: dict) -> None:
    if "absent" in c:
        print(f"calibration: {c['absent']}")
        return
    print(f"weights as a forecast of the best hypothesis ({c['sets']} sets; uniform log loss {c['weights']['uniform_log_loss']:.2f}):")
    for key in ("weights", "network_weights"):
        if key in c:
            r = c[key]
            print(
                f"  {key:<16} log loss {r['log_loss']:.3f}, ECE {r['ece']:.3f}, top = best {100 * r['top_is_best']:.1f} %, mean top weight {r['mean_top_weight']:.2f}"
            )
    t = c["top_weight_auc"]
    print(
        f"  top-weight hypothesis: ADD AUC {t['add']['All']:.1f}, ADD-S {t['adds']['All']:.1f}, ADD(-S) {t['add_s']['All']:.1f} "
        f"(best of N: {t['best_of_n_add']['All']:.1f} / {t['best_of_n_adds']['All']:.1f} / {t['best_of_n_add_s']['All']:.1f})"
    )
    if c.get("by_score"):
        from workbench.analysis.scores import print_by_score

        print("  each score alone and combined:")
        print_by_score(c["by_score"], by_class=True)
    for name, r in c["coverage"].items():
        print(
            f"  {name} covariance: best hypothesis within 1 sigma per axis {100 * r['within_1sigma']:.1f} %, inside chi2(6) 95 % {100 * r['inside_chi2_95']:.1f} %"
        )


EPILOG = """examples:
  python -m workbench.evaluate recordings/synthetic-seed0                 ADD / ADD-S AUC, APE / RPE, landmarks, scores, writes evaluation.json
  python -m workbench.evaluate recordings/synthetic-seed0 --threshold 0.2
  python -m workbench.evaluate recordings/my-models-run --models MODELS_DIR   MSSD / MSPD of a built-in-scene run with your meshes
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workbench.evaluate",
        description=lib.__doc__.split("\n")[0],
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", type=Path, help="a finished run folder (recordings/NAME); one whose run is still going is refused")
    auc = p.add_argument_group("ADD / ADD-S AUC")
    bop = p.add_argument_group("MSSD / MSPD (BOP's errors): where the run's meshes and truth come from")
    auc.add_argument("--threshold", type=float, help="AUC threshold in metres (default: 0.1 m x the run's object scale: 0.5 m on the built-in scene)")
    bop.add_argument(
        "--dataset",
        help="MSSD / MSPD: the run's dataset, 'synthetic' or a YCB-Video or BOP root (default: summary.json's, where it is the built-in scene)",
    )
    bop.add_argument("--models", type=Path, help="MSSD / MSPD: the models the built-in scene ran with (process --models)")
    bop.add_argument("--trajectory", type=Path, help="MSSD / MSPD: the ground-truth trajectory a YCB-Video run used (process --trajectory)")
    a = p.parse_args(argv)
    out = RunFolder(a.run).evaluation
    try:
        r = evaluate(a.run, a.threshold, a.dataset, a.models, a.trajectory)
        print_table(r)
        write_evaluation(out, r)
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
