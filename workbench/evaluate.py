"""python -m workbench.evaluate RUN_FOLDER — ADD / ADD-S AUC of a run's hypotheses (PoseCNN protocol).

Reads hypotheses.parquet and annotations.parquet of the run (the front end's columns; any one back
end's copy). Per class and "All" pooled: the area under the accuracy-vs-threshold curve up to the
threshold, integrated exactly and scaled to 0-100; an error above it and a missed object count as
failures. The threshold is PoseCNN's 0.1 m scaled to the dataset's objects: 0.1 m for YCB-Video,
0.5 m for the built-in scene (its objects are YCB-sized shapes x5); --threshold overrides. Reported for the best hypothesis of each set (the paper's Table I), for every branch,
and for the first branch. ADD(-S) uses ADD-S for the symmetric classes (PoseCNN's five for
YCB-Video; the built-in scene's can, box, bowl and clamp) and ADD for the rest.
Writes RUN_FOLDER/evaluation.json (threshold_m; add_auc, adds_auc, add_s_auc: class -> AUC of the
best hypothesis; per_branch; first_branch).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import polars as pl

from workbench.metrics import auc, scaled_threshold
from workbench.objects import symmetry_for


def error_table(hyp: pl.DataFrame, annotations: pl.DataFrame) -> tuple[pl.DataFrame, int]:
    """One row per annotated (frame, object) and branch j (null error: no hypothesis = miss)."""
    backends = hyp["backend"].unique().drop_nulls().to_list()
    if backends:
        hyp = hyp.filter(pl.col("backend") == sorted(backends)[0])  # the front end's columns are the same in every copy
    n = int(hyp["hypothesis"].max()) + 1 if hyp.height else 1
    grid = annotations.select("frame", "object").unique().join(pl.DataFrame({"hypothesis": list(range(n))}), how="cross")
    return grid.join(hyp.select("frame", "object", "hypothesis", "add_m", "adds_m"), on=["frame", "object", "hypothesis"], how="left"), n


def _auc_by_class(df: pl.DataFrame, col: str, threshold: float) -> dict[str, float]:
    out = {}
    for (obj,), g in sorted(df.group_by("object"), key=lambda x: x[0][0]):
        out[obj] = auc(g[col].fill_null(np.inf).to_numpy(), threshold)
    out["All"] = auc(df[col].fill_null(np.inf).to_numpy(), threshold)
    return out


def default_threshold(folder: Path) -> float:
    """PoseCNN's 0.1 m times the run's object scale (summary.json `object_scale`; 1 where absent)."""
    try:
        scale = float(json.loads((Path(folder) / "summary.json").read_text()).get("object_scale") or 1.0)
    except (OSError, ValueError):
        scale = 1.0
    return scaled_threshold(scale)


def evaluate(folder: Path, threshold: float | None = None) -> dict:
    folder = Path(folder)
    for f in ("hypotheses.parquet", "annotations.parquet"):
        if not (folder / f).is_file():
            raise FileNotFoundError(f"{folder / f} is missing: evaluate a run folder written by python -m workbench.process")
    hyp = pl.read_parquet(folder / "hypotheses.parquet")
    ann = pl.read_parquet(folder / "annotations.parquet")
    if hyp.filter(pl.col("add_m").is_not_null()).height == 0:
        raise ValueError(f"{folder}: no hypothesis has a ground-truth error (a dataset without ground truth cannot be evaluated)")
    threshold = default_threshold(folder) if threshold is None else float(threshold)
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 m, got {threshold}")
    errs, n = error_table(hyp, ann)
    sym = pl.col("object").map_elements(lambda o: symmetry_for(o).adds, return_dtype=pl.Boolean)
    errs = errs.with_columns(pl.when(sym).then(pl.col("adds_m")).otherwise(pl.col("add_m")).alias("add_s_m"))
    best = errs.group_by("frame", "object").agg(pl.col("add_m").min(), pl.col("adds_m").min(), pl.col("add_s_m").min())
    result = {
        "run": str(folder),
        "threshold_m": threshold,
        "objects": ann.select("frame", "object").unique().height,
        "n_hypotheses": n,
        "add_auc": _auc_by_class(best, "add_m", threshold),
        "adds_auc": _auc_by_class(best, "adds_m", threshold),
        "add_s_auc": _auc_by_class(best, "add_s_m", threshold),
        "per_branch": {},
        "symmetric_classes_for_add_s": sorted(o for o in ann["object"].unique().to_list() if symmetry_for(o).adds),
    }
    for j in range(n):
        b = errs.filter(pl.col("hypothesis") == j)
        result["per_branch"][str(j)] = {"add_auc": _auc_by_class(b, "add_m", threshold), "adds_auc": _auc_by_class(b, "adds_m", threshold)}
    result["first_branch"] = result["per_branch"]["0"]
    winners = errs.drop_nulls("add_m").sort("add_m").group_by("frame", "object").first()["hypothesis"].value_counts().sort("hypothesis")
    result["branch_wins"] = {str(int(h)): int(c) for h, c in winners.iter_rows()}
    return result


def print_table(r: dict) -> None:
    classes = [c for c in r["add_auc"] if c != "All"] + ["All"]
    print(f"{r['objects']} annotated objects, N = {r['n_hypotheses']} (AUC 0-100, threshold {r['threshold_m']:g} m)")
    print(f"{'class':<24}{'ADD best':>10}{'ADD-S best':>12}{'ADD(-S)':>10}{'ADD 1st':>10}{'ADD-S 1st':>11}")
    for c in classes:
        f = r["first_branch"]
        print(f"{c:<24}{r['add_auc'][c]:>10.1f}{r['adds_auc'][c]:>12.1f}{r['add_s_auc'][c]:>10.1f}{f['add_auc'][c]:>10.1f}{f['adds_auc'][c]:>11.1f}")
    print("per-branch ADD AUC (All):", ", ".join(f"#{j} {v['add_auc']['All']:.1f}" for j, v in r["per_branch"].items()))
    print("branch closest to the truth:", r["branch_wins"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m workbench.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="a run folder (recordings/NAME)")
    p.add_argument("--threshold", type=float, help="AUC threshold in metres (default: 0.1 m x the run's object scale: 0.5 m on the built-in scene)")
    a = p.parse_args(argv)
    try:
        r = evaluate(a.run, a.threshold)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print_table(r)
    (a.run / "evaluation.json").write_text(json.dumps(r, indent=2))
    print(f"wrote {a.run / 'evaluation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
